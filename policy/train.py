"""Training and fine-tuning of ACT: ``copilot train`` and ``copilot finetune``.

``train`` fits a policy from scratch on demos (Algorithm 1's base training on D0); ``finetune``
starts from a policy and trains on the base demos plus the clips (D0 and C), keeping the base
policy's normalisation. The loss is ACT's: L1 between the predicted and the recorded action chunk
(padding masked) plus ``kl_weight`` times the CVAE's KL divergence, optimised with AdamW.

Intervention weighting (``clip_share_mode``), so that a few clips are not drowned by the demos:

- ``fixed``: every batch is drawn so that clip samples make up ``intervention_share`` of it
  (default 50 %), however few clips there are (HG-DAgger / IWR's balanced batches);
- ``proportional``: the share follows the clips' size: ``clip_share_scale`` times the clips' share
  of all samples, held within [``clip_share_floor``, ``clip_share_cap``];
- ``loss_weight``: batches drawn uniformly, clip samples weighted in the loss so that they carry
  ``intervention_share`` of it in expectation (Sirius's intervention-weighted regression, which
  reweights samples rather than resampling them).

With weighting off, samples are drawn uniformly and weighted alike.

The same code runs under ``torchrun --nproc_per_node N``: each process draws its own batches,
DistributedDataParallel averages the gradients (gloo on CPUs, NCCL on GPUs), and rank 0 alone
validates, shows the progress bar and writes the checkpoint. A resumed single-process run restores
the optimiser and the random generators and continues exactly as if it had never stopped.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn

from copilot.errors import CheckpointError, ConfigError, DatasetError
from policy.act import ActConfig, ActModel, kl_divergence
from policy.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from policy.data import Batch, ChunkDataset, Episode, fingerprint, load_episodes, split_episodes
from policy.normalize import Normalizer, normalize_images

__all__ = [
    "TrainConfig",
    "TrainProgress",
    "TrainResult",
    "train",
    "finetune",
    "evaluate",
    "model_config_for",
    "clip_share",
    "clip_loss_weight",
    "steps_for_epochs",
    "CLIP_SHARE_MODES",
]


CLIP_SHARE_MODES = ("fixed", "proportional", "loss_weight")


def clip_share(cfg: TrainConfig, n_clip: int, n_demo: int) -> float:
    """The share of the loss the clip samples carry under ``cfg``: [0, 1) [-] (0 with no clips,
    no demos or weighting off).

    Args:
        n_clip, n_demo: the training samples of each kind.
    """
    if not cfg.intervention_weighting or n_clip == 0 or n_demo == 0:
        return 0.0
    if cfg.clip_share_mode == "proportional":
        natural = n_clip / (n_clip + n_demo)
        return min(cfg.clip_share_cap, max(cfg.clip_share_floor, cfg.clip_share_scale * natural))
    return cfg.intervention_share


def clip_loss_weight(cfg: TrainConfig, n_clip: int, n_demo: int) -> float:
    """The loss weight of a clip sample against a demo sample's 1 ("loss_weight" mode; else 1):
    chosen so that, drawn uniformly, clips carry ``clip_share`` of the loss in expectation."""
    share = clip_share(cfg, n_clip, n_demo)
    if cfg.clip_share_mode != "loss_weight" or share == 0.0:
        return 1.0
    return max(1.0, share / (1.0 - share) * n_demo / n_clip)


def steps_for_epochs(epochs: float, samples: int, batch: int) -> int:
    """Optimiser steps that make ``epochs`` passes over ``samples`` training samples drawn
    ``batch`` at a time (all processes together): at least 1."""
    return max(1, math.ceil(epochs * samples / batch))


def _check(cond: bool, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """How to train.

    Attributes:
        steps: optimiser steps in all (a resumed run continues up to this count); ignored when
            ``epochs`` is set.
        epochs: when > 0, the budget in passes over the training samples instead: ``steps``
            becomes ``ceil(epochs * samples / (batch_size * processes))``, so twice the demos get
            twice the steps (a fixed step count gives 40 demos half the passes of 20). The steps
            this gives are what the checkpoint records; a resumed run goes by ``steps`` [-].
        batch_size: samples per step and process.
        lr: AdamW learning rate of the transformer and heads.
        lr_backbone: learning rate of the ResNet-18 backbone; None (the default) picks it: ACT's
            1e-5 for a backbone that starts from pretrained weights (``backbone_weights``, or a
            fine-tune of a policy that did), the head's ``lr`` for one that starts random. The
            value used is stored in the checkpoint.
        weight_decay: AdamW weight decay.
        kl_weight: weight of the KL term (ACT's beta).
        grad_clip: largest gradient norm (0: no clipping).
        val_fraction: share of the episodes held out for validation, per kind [-].
        val_every: validate every this many steps (0: only at the end).
        val_max_samples: validation uses at most this many samples, evenly spread.
        intervention_weighting: draw clip samples at a fixed share of each batch; the validation
            loss then weighs held-out clips and demos by the same shares.
        intervention_share: that share (0, 1) [-].
        clip_share_mode: how clips are weighted: "fixed", "proportional" or "loss_weight" (see
            the module's docstring).
        clip_share_floor: the least share of a batch for clips in "proportional" mode (0, 1) [-].
        clip_share_cap: the largest share in "proportional" mode (0, 1) [-].
        clip_share_scale: the clips' share of all samples is multiplied by this in
            "proportional" mode [-].
        hold_end_reasons: episodes whose recording ended for one of these reasons (``end_reason``,
            e.g. "goal reached") hold their last action past their end as a target instead of
            padding it (``policy.data.ChunkDataset``'s ``hold_end``; empty: ACT's padding) [-].
        keep_best: write the weights of the best validation (checked every ``val_every`` steps
            and at the end) rather than the last; for deployment, not for resuming exactly.
        std_floor: floor of the normalisation's std (a from-scratch run).
        seed: seed of the weights' initialisation, the dropout and the batch draws.
        threads: torch threads per process (0: the machine's cores shared among the processes).
        checkpoint_every: also write the checkpoint every this many steps, for resuming (0: only
            at the end).
        log_every: progress is reported every this many steps.
        device: "auto" (CUDA when there is one), "cpu" or "cuda".
    """

    steps: int = 3000
    epochs: float = 0.0
    batch_size: int = 64
    lr: float = 3e-4
    lr_backbone: float | None = None
    weight_decay: float = 1e-4
    kl_weight: float = 10.0
    grad_clip: float = 10.0
    val_fraction: float = 0.1
    val_every: int = 500
    val_max_samples: int = 4096
    intervention_weighting: bool = True
    intervention_share: float = 0.5
    clip_share_mode: str = "fixed"
    clip_share_floor: float = 0.1
    clip_share_cap: float = 0.5
    clip_share_scale: float = 2.0
    hold_end_reasons: tuple[str, ...] = ()
    keep_best: bool = False
    std_floor: float = 1e-2
    seed: int = 0
    threads: int = 0
    checkpoint_every: int = 0
    log_every: int = 10
    device: str = "auto"

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "val_max_samples", "log_every"):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 1, f"{name}: must be an integer >= 1, got {v!r}")
        for name in ("val_every", "threads", "checkpoint_every", "seed"):
            v = getattr(self, name)
            _check(isinstance(v, int) and v >= 0, f"{name}: must be an integer >= 0, got {v!r}")
        for name in ("lr", "lr_backbone"):
            v = getattr(self, name)
            if v is None and name == "lr_backbone":
                continue
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"{name}: must be a finite number > 0, got {v!r}")
        for name in ("weight_decay", "kl_weight", "grad_clip", "epochs"):
            v = getattr(self, name)
            _check(math.isfinite(v) and v >= 0, f"{name}: must be a finite number >= 0, got {v!r}")
        _check(0.0 <= self.val_fraction < 1.0, f"val_fraction: must be in [0, 1), got {self.val_fraction!r}")
        _check(0.0 < self.intervention_share < 1.0, f"intervention_share: must be in (0, 1), got {self.intervention_share!r}")
        _check(
            self.clip_share_mode in CLIP_SHARE_MODES,
            f"clip_share_mode: must be one of {', '.join(CLIP_SHARE_MODES)}, got {self.clip_share_mode!r}",
        )
        _check(
            0.0 < self.clip_share_floor <= self.clip_share_cap < 1.0,
            f"clip_share_floor, clip_share_cap: need 0 < floor <= cap < 1, got {self.clip_share_floor!r}, {self.clip_share_cap!r}",
        )
        _check(
            math.isfinite(self.clip_share_scale) and self.clip_share_scale > 0,
            f"clip_share_scale: must be a finite number > 0, got {self.clip_share_scale!r}",
        )
        _check(self.std_floor > 0, f"std_floor: must be > 0, got {self.std_floor!r}")
        _check(self.device in ("auto", "cpu", "cuda"), f"device: must be auto, cpu or cuda, got {self.device!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> TrainConfig:
        known = set(TrainConfig.__dataclass_fields__)
        return TrainConfig(**{k: v for k, v in d.items() if k in known})


@dataclass(frozen=True, slots=True)
class TrainProgress:
    """One progress report.

    Attributes:
        step: optimiser steps done.
        total: steps planned.
        loss: training loss, averaged over the steps since the last report.
        samples_per_s: training throughput over all processes [1/s].
        eta_s: estimated time left [s].
    """

    step: int
    total: int
    loss: float
    samples_per_s: float
    eta_s: float


@dataclass(frozen=True, kw_only=True)
class TrainResult:
    """What a training run did.

    Attributes:
        path: the checkpoint written (on rank 0; the same path on the others).
        steps: the step count reached.
        first_loss: mean training loss of the first ``log_every`` steps of this run.
        train_loss: mean training loss of the last ``log_every`` steps.
        val_loss: validation L1 (z = 0, normalised units) at the end, NaN without validation data.
        val_loss_before: for a fine-tune, the starting policy's validation L1 on the same split.
        val_parts, val_parts_before: the same by kind of held-out episode ("demo", "clip"; the
            kinds with held-out episodes), unweighted.
        seconds: wall time of the optimisation [s].
        samples_per_s: training throughput over all processes [1/s].
        world_size: processes that trained.
        demos, clips: training episodes of each kind.
        losses: the training loss of every step of this run.
    """

    path: Path
    steps: int
    first_loss: float
    train_loss: float
    val_loss: float
    val_loss_before: float
    seconds: float
    samples_per_s: float
    world_size: int
    demos: int
    clips: int
    losses: tuple[float, ...] = field(repr=False, default=())
    val_parts: dict[str, float] = field(default_factory=dict)
    val_parts_before: dict[str, float] = field(default_factory=dict)


# --------------------------------------------------------------------------------- processes
@dataclass(frozen=True, slots=True)
class _Dist:
    rank: int
    world: int
    local_world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup(cfg: TrainConfig) -> _Dist:
    """Join the process group when started by torchrun (WORLD_SIZE > 1); pick device and threads."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = cfg.device == "cuda" or (cfg.device == "auto" and torch.cuda.is_available())
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if cuda else "gloo")
    rank = dist.get_rank() if dist.is_initialized() else 0
    local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    device = torch.device("cuda", local) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    # N processes on one machine share its cores: more threads than cores only thrash.
    torch.set_num_threads(cfg.threads or max(1, (os.cpu_count() or 1) // local_world))
    return _Dist(rank, world, local_world, device)


# --------------------------------------------------------------------------------- the loss
def _to(batch: Batch, norm: Normalizer, device: torch.device) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
    state = norm.state(batch.state).to(device)
    actions = norm.action(batch.actions).to(device)
    images = normalize_images(batch.images).to(device) if batch.images is not None else None
    return state, images, actions, batch.pad.to(device)


def _masked_l1(pred: Tensor, target: Tensor, pad: Tensor) -> Tensor:
    """(B,) mean |pred - target| over the unpadded steps and every action dimension."""
    valid = (~pad).to(pred.dtype)[..., None]
    per = (torch.abs(pred - target) * valid).sum(dim=(1, 2))
    return per / (valid.sum(dim=(1, 2)) * pred.shape[-1]).clamp_min(1.0)


def loss_of(
    model: nn.Module, batch: Batch, norm: Normalizer, kl_weight: float, device: torch.device, clip_weight: float = 1.0
) -> tuple[Tensor, Tensor, Tensor]:
    """(loss, l1, kl) of one training batch: L1 plus ``kl_weight`` times the KL divergence; clip
    samples weigh ``clip_weight`` in the L1 mean (1: all alike)."""
    state, images, actions, pad = _to(batch, norm, device)
    out = model(state, images, actions, pad)
    per = _masked_l1(out.actions, actions, pad)
    if clip_weight == 1.0:
        l1 = per.mean()
    else:
        w = torch.where(batch.clip.to(per.device), clip_weight, 1.0).to(per.dtype)
        l1 = (per * w).sum() / w.sum()
    kl = kl_divergence(out.mu, out.logvar).mean()
    return l1 + kl_weight * kl, l1, kl


@torch.no_grad()
def evaluate(
    model: nn.Module, data: ChunkDataset, norm: Normalizer, device: torch.device, max_samples: int = 4096, batch_size: int = 256
) -> float:
    """Validation L1 in normalised units, with z = 0 as at deployment (no CVAE encoder)."""
    n = len(data)
    if n == 0:
        return float("nan")
    index = torch.linspace(0, n - 1, min(n, max_samples)).round().long()
    was_training = model.training
    model.eval()
    total, count = 0.0, 0
    for i in range(0, index.numel(), batch_size):
        b = data.batch(index[i : i + batch_size])
        state, images, actions, pad = _to(b, norm, device)
        l1 = _masked_l1(model(state, images).actions, actions, pad)
        total += float(l1.sum())
        count += l1.numel()
    model.train(was_training)
    return total / count


def _validate(model: nn.Module, run: _Run, device: torch.device) -> float:
    """The validation loss: held-out clips and demos weighed as the training batches weigh them."""
    return _validate_parts(model, run, device)[0]


def _validate_parts(model: nn.Module, run: _Run, device: torch.device) -> tuple[float, dict[str, float]]:
    """(the validation loss, the L1 on each kind of held-out episode: "demo", "clip")."""
    cfg = run.cfg
    parts = {k: evaluate(model, ds, run.norm, device, cfg.val_max_samples) for k, ds in run.val.items()}
    if not parts:
        return float("nan"), {}
    share = clip_share(cfg, run.train.clip_indices.numel(), run.train.demo_indices.numel())
    if share > 0.0 and len(parts) == 2:
        return share * parts["clip"] + (1.0 - share) * parts["demo"], parts
    n = {k: len(ds) for k, ds in run.val.items()}
    return sum(parts[k] * n[k] for k in parts) / sum(n.values()), parts


class _Sampler:
    """Draws batches of sample indices; clip samples at a fixed share when weighting is on."""

    def __init__(self, data: ChunkDataset, cfg: TrainConfig, seed: int) -> None:
        self.gen = torch.Generator().manual_seed(seed)
        self.n = len(data)
        self.clips, self.demos = data.clip_indices, data.demo_indices
        self.batch = cfg.batch_size
        n_clip, n_demo = self.clips.numel(), self.demos.numel()
        share = clip_share(cfg, n_clip, n_demo)
        resample = share > 0.0 and cfg.clip_share_mode != "loss_weight"
        self.n_clip = min(self.batch - 1, max(1, round(share * self.batch))) if resample else 0
        self.clip_weight = clip_loss_weight(cfg, n_clip, n_demo)

    def draw(self) -> Tensor:
        if not self.n_clip:
            return torch.randint(self.n, (self.batch,), generator=self.gen)
        c = self.clips[torch.randint(self.clips.numel(), (self.n_clip,), generator=self.gen)]
        d = self.demos[torch.randint(self.demos.numel(), (self.batch - self.n_clip,), generator=self.gen)]
        return torch.cat([c, d])


# --------------------------------------------------------------------------------- set-up
def model_config_for(episodes: Sequence[Episode], **sizes: Any) -> ActConfig:
    """An ACT config for these episodes: joints and extra state from the data, sizes as given."""
    first = episodes[0]
    return ActConfig(joints=len(first.joint_names), extra_dim=first.extra_dim, **sizes)


def _check_fits(cfg: ActConfig, ck: Checkpoint | None, episodes: Sequence[Episode]) -> None:
    first = episodes[0]
    if len(first.joint_names) != cfg.joints or first.extra_dim != cfg.extra_dim:
        raise DatasetError(
            f"the data has {len(first.joint_names)} joints and {first.extra_dim} extra dims; "
            f"the policy takes {cfg.joints} and {cfg.extra_dim}"
        )
    if ck is not None and tuple(first.joint_names) != ck.joint_names:
        raise DatasetError(f"the data's joints {list(first.joint_names)} are not the policy's {list(ck.joint_names)}")


PRETRAINED_BACKBONE_LR = 1e-5  # ACT's learning rate for an ImageNet-pretrained ResNet-18


def backbone_lr(cfg: TrainConfig, pretrained: bool) -> float:
    """The backbone's learning rate: the one asked for, else 1e-5 when pretrained, else the head's."""
    if cfg.lr_backbone is not None:
        return float(cfg.lr_backbone)
    return PRETRAINED_BACKBONE_LR if pretrained else cfg.lr


def _optimizer(model: ActModel, cfg: TrainConfig) -> torch.optim.AdamW:
    backbone = [p for n, p in model.named_parameters() if n.startswith("backbone.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    groups = [{"params": rest, "lr": cfg.lr}]
    if backbone:
        assert cfg.lr_backbone is not None  # resolved by _prepare
        groups.append({"params": backbone, "lr": cfg.lr_backbone})
    return torch.optim.AdamW(groups, lr=cfg.lr, weight_decay=cfg.weight_decay)


def _progress_bar(enabled: bool) -> Any:
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("loss {task.fields[loss]:.4f}"),
        TextColumn("{task.fields[sps]:,.0f} samples/s"),
        TimeRemainingColumn(),
        console=Console(stderr=True),
        disable=not enabled,
    )


@dataclass
class _Run:
    """Everything one run needs, built by :func:`_prepare`."""

    cfg: TrainConfig
    model_cfg: ActConfig
    norm: Normalizer
    model: ActModel
    train: ChunkDataset
    val: dict[str, ChunkDataset]  # held-out samples by kind ("demo", "clip"), kinds with none left out
    episodes: list[Episode]
    start_step: int
    parent: Checkpoint | None
    resumed: Checkpoint | None
    kind: str
    backbone_pretrained: bool = False
    data: tuple[str, ...] = ()  # the data arguments, absolute: a checkpoint says what it was trained on
    run_file: str = ""  # the resolved file of the run that trains it (TOML), kept in the checkpoint


def _prepare(
    data: Sequence[str | Path],
    cfg: TrainConfig,
    d: _Dist,
    *,
    sizes: Mapping[str, Any],
    init: str | Path | None,
    resume: str | Path | None,
) -> _Run:
    resumed = load_checkpoint(resume) if resume is not None else None
    parent = resumed or (load_checkpoint(init) if init is not None else None)
    if resumed is not None:
        kind = str(resumed.meta.get("kind", "train"))
        cfg = replace(
            TrainConfig.from_dict(resumed.meta.get("train", {})), steps=cfg.steps, threads=cfg.threads, device=cfg.device
        )
    else:
        kind = "finetune" if parent is not None else "train"
    cameras = parent.config.cameras if parent else tuple(sizes.get("cameras", ()))
    hw = parent.config.image_hw if parent else tuple(sizes.get("image_hw", (96, 128)))
    episodes = load_episodes(data, cameras=cameras, image_hw=hw)
    model_cfg = parent.config if parent else model_config_for(episodes, **sizes)
    _check_fits(model_cfg, parent, episodes)
    if resumed is not None and fingerprint(episodes) != resumed.data_fingerprint:
        raise CheckpointError(f"{resume}: resume needs the data the run started on (the data fingerprint differs)")
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    rel = model_cfg.relative_joints
    hold = tuple(cfg.hold_end_reasons)
    train_ds = ChunkDataset(train_eps, model_cfg.chunk, model_cfg.cameras, rel, hold)
    if len(train_ds) == 0:
        raise DatasetError("no training samples: the training episodes have no human-driven steps")
    if cfg.epochs > 0 and resumed is None:
        cfg = replace(cfg, steps=steps_for_epochs(cfg.epochs, len(train_ds), cfg.batch_size * d.world))
    val_ds = {
        kind: ChunkDataset(eps, model_cfg.chunk, model_cfg.cameras, rel, hold)
        for kind in ("demo", "clip")
        if (eps := [e for e in val_eps if e.kind == kind])
    }
    norm = parent.normalizer if parent else Normalizer.fit(*train_ds.sample_arrays(), std_floor=cfg.std_floor)
    torch.manual_seed(cfg.seed)  # the same initial weights in every process
    model = (
        ActModel(model_cfg) if parent is None else ActModel(ActConfig.from_dict({**model_cfg.to_dict(), "backbone_weights": ""}))
    )
    if parent is not None:
        model.load_state_dict(parent.model_state)
    # A backbone from pretrained weights (this run's, or the parent's lineage) learns slowly; a random one
    # at the head's rate. The resolved rate goes into the checkpoint's train config (a resume keeps it).
    pretrained = bool(parent.meta.get("backbone_pretrained", False)) if parent else bool(model_cfg.backbone_weights)
    cfg = replace(cfg, lr_backbone=backbone_lr(cfg, pretrained))
    start = resumed.step if resumed is not None else 0
    if start >= cfg.steps:
        raise ConfigError(f"steps: the checkpoint is at step {start}; ask for more steps than that to resume")
    data_dirs = tuple(str(Path(p).resolve()) for p in data)
    return _Run(
        cfg, model_cfg, norm, model.to(d.device), train_ds, val_ds, episodes, start, parent, resumed, kind, pretrained, data_dirs
    )


# --------------------------------------------------------------------------------- the loop
def train(
    data: Sequence[str | Path],
    out: str | Path,
    *,
    cfg: TrainConfig = TrainConfig(),
    sizes: Mapping[str, Any] | None = None,
    init: str | Path | None = None,
    resume: str | Path | None = None,
    progress: bool = False,
    on_progress: Callable[[TrainProgress], None] | None = None,
    run_file: str = "",
) -> TrainResult:
    """Train ACT and write the checkpoint to ``out``.

    Args:
        data: directories (searched recursively) or files of schema-v1 episodes.
        out: checkpoint to write.
        cfg: the training settings.
        sizes: ACT sizes for a from-scratch run (``ActConfig`` fields but ``joints`` and
            ``extra_dim``, which come from the data), e.g. ``{"cameras": ("agentview",)}``.
        init: start from this checkpoint's weights, config and normalisation (a fine-tune).
        resume: continue this checkpoint's run (same data) up to ``cfg.steps``.
        progress: show a progress bar on stderr (rank 0).
        on_progress: called on rank 0 every ``cfg.log_every`` steps.
        run_file: the resolved file (TOML) of the run this training is part of: an experiment's,
            or ``copilot train --config``'s; the checkpoint's metadata keeps it (``run_file``).

    Raises:
        DatasetError, CheckpointError, ConfigError: bad data, checkpoints or settings.
    """
    d = _setup(cfg)
    try:
        run = _prepare(data, cfg, d, sizes=sizes or {}, init=init, resume=resume)
        run.run_file = run_file
        return _loop(run, Path(out), d, progress, on_progress)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()


def finetune(
    policy: str | Path,
    data: Sequence[str | Path],
    out: str | Path,
    *,
    cfg: TrainConfig = TrainConfig(steps=2000, val_every=250, keep_best=True),
    progress: bool = False,
    on_progress: Callable[[TrainProgress], None] | None = None,
    run_file: str = "",
) -> TrainResult:
    """Fine-tune ``policy`` on the base demos plus the clips under ``data`` (Algorithm 1's Finetune)."""
    return train(data, out, cfg=cfg, init=policy, progress=progress, on_progress=on_progress, run_file=run_file)


def _loop(run: _Run, out: Path, d: _Dist, progress: bool, on_progress: Callable[[TrainProgress], None] | None) -> TrainResult:
    cfg, model = run.cfg, run.model
    opt = _optimizer(model, cfg)
    sampler = _Sampler(run.train, cfg, seed=cfg.seed * 7919 + d.rank + 1)
    if run.resumed is not None:
        state = run.resumed.optimizer_state_dict()
        if state is not None:
            opt.load_state_dict(state)
        rng = run.resumed.rng_state
        if "torch" in rng and "sampler" in rng and d.world == 1:
            torch.set_rng_state(rng["torch"])
            sampler.gen.set_state(rng["sampler"])
    net: nn.Module = model
    if d.world > 1:
        net = nn.parallel.DistributedDataParallel(model, device_ids=[d.device.index] if d.device.type == "cuda" else None)
    val_before, parts_before = float("nan"), dict[str, float]()
    if run.kind == "finetune" and run.resumed is None and d.main:
        val_before, parts_before = _validate_parts(model, run, d.device)
    losses: list[float] = []
    val_loss = float("nan")
    best: tuple[float, int, dict[str, Tensor]] | None = None  # (val loss, step, weights)
    net.train()
    t0 = time.perf_counter()
    with _progress_bar(progress and d.main) as bar:
        task = bar.add_task(run.kind, total=cfg.steps, completed=run.start_step, loss=float("nan"), sps=0.0)
        for step in range(run.start_step + 1, cfg.steps + 1):
            loss, _, _ = loss_of(net, run.train.batch(sampler.draw()), run.norm, cfg.kl_weight, d.device, sampler.clip_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            losses.append(float(loss.detach()))
            if not math.isfinite(losses[-1]):
                raise FloatingPointError(f"training diverged at step {step} (loss {losses[-1]})")
            done = step - run.start_step
            if step % cfg.log_every == 0 or step == cfg.steps:
                elapsed = time.perf_counter() - t0
                sps = done * cfg.batch_size * d.world / max(elapsed, 1e-9)
                recent = sum(losses[-cfg.log_every :]) / len(losses[-cfg.log_every :])
                eta = (cfg.steps - step) * elapsed / done
                bar.update(task, completed=step, loss=recent, sps=sps)
                if on_progress is not None and d.main:
                    on_progress(TrainProgress(step, cfg.steps, recent, sps, eta))
            if d.main and run.val and cfg.val_every and step % cfg.val_every == 0 and step != cfg.steps:
                val_loss = _validate(model, run, d.device)
                if cfg.keep_best and (best is None or val_loss < best[0]):
                    best = (val_loss, step, {k: v.detach().clone() for k, v in model.state_dict().items()})
            if d.main and cfg.checkpoint_every and step % cfg.checkpoint_every == 0 and step != cfg.steps:
                _save(run, out, step, opt, sampler, d, {"val_loss": val_loss})
    seconds = time.perf_counter() - t0
    best_step = cfg.steps
    parts: dict[str, float] = {}
    if d.main and run.val:
        val_loss, parts = _validate_parts(model, run, d.device)
        if best is not None and best[0] < val_loss:
            val_loss, best_step = best[0], best[1]
            model.load_state_dict(best[2])  # an earlier step generalised better: deploy that one
            parts = _validate_parts(model, run, d.device)[1]
    k = min(cfg.log_every, len(losses))
    sps = len(losses) * cfg.batch_size * d.world / max(seconds, 1e-9)
    figures = {
        "val_loss": val_loss,
        "val_loss_before": val_before,
        "train_loss": sum(losses[-k:]) / k,
        "seconds": seconds,
        "samples_per_s": sps,
        "best_step": best_step,
    }
    if d.main:
        _save(run, out, cfg.steps, opt, sampler, d, figures)
    if d.world > 1:
        dist.barrier()  # the others return once the checkpoint exists
    demos = sum(e.kind == "demo" for e in run.train.episodes)
    return TrainResult(
        path=out,
        steps=cfg.steps,
        first_loss=sum(losses[:k]) / k,
        train_loss=figures["train_loss"],
        val_loss=val_loss,
        val_loss_before=val_before,
        seconds=seconds,
        samples_per_s=sps,
        world_size=d.world,
        demos=demos,
        clips=len(run.train.episodes) - demos,
        losses=tuple(losses),
        val_parts=parts,
        val_parts_before=parts_before,
    )


def _save(
    run: _Run, out: Path, step: int, opt: torch.optim.Optimizer, sampler: _Sampler, d: _Dist, figures: dict[str, float]
) -> None:
    first = run.episodes[0]
    demos = sum(e.kind == "demo" for e in run.episodes)
    meta = {
        "kind": run.kind,
        "train": run.cfg.to_dict(),
        "metrics": {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in figures.items()},
        "world_size": d.world,
        "parent": run.parent.version if run.parent is not None and run.resumed is None else None,
        "episodes": {"demos": demos, "clips": len(run.episodes) - demos},
        "backbone_pretrained": run.backbone_pretrained,
        # Where the episodes came from: a live fine-tune of a policy whose session recorded only
        # clips finds its base demos (D0) here (policy.finetune).
        "data": list(run.data),
    }
    if run.run_file:
        meta["run_file"] = run.run_file
    if run.resumed is not None:
        meta["parent"] = run.resumed.meta.get("parent")
    save_checkpoint(
        out,
        model=run.model,
        config=run.model_cfg,
        normalizer=run.norm,
        joint_names=first.joint_names,
        rate_hz=first.rate_hz,
        step=step,
        data_fingerprint=fingerprint(run.episodes),
        extra_meta=meta,
        optimizer=opt,
        rng_state={"torch": torch.get_rng_state(), "sampler": sampler.gen.get_state()},
    )
