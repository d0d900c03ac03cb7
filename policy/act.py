"""ACT (Action Chunking with Transformers, Zhao et al. 2023) in PyTorch, reduced for fast iteration.

Three parts, as in the paper:

- a CVAE encoder (training only): a transformer over a [CLS] token, the state and the ground-truth
  action chunk; the [CLS] output gives the mean and log-variance of a latent ``z``. At inference
  ``z = 0`` (the prior's mean);
- a transformer encoder over the latent, the state and the image features (ResNet-18, one token per
  feature-map cell of each camera);
- a transformer decoder whose ``chunk`` learned queries attend to the encoder's output and give a
  chunk of actions: follower joint targets and the gripper.

The model works in normalised units (``policy.normalize``); the policy runner converts. With no
cameras it is the state-only configuration for fast experiments: the state then carries the task's
object state (``obs/extra``) in simulation.

Default sizes (every one is in :class:`ActConfig`) and their parameter counts, for a 7-joint arm
with 3 extra state dimensions (``ActConfig.parameter_count`` computes them for any configuration):

=================================  ==========
configuration                      parameters
=================================  ==========
state only                          1,340,328
one camera (ResNet-18 backbone)    12,574,568
ACT as published                   ~80 M (as reported)
=================================  ==========

The published ACT uses d_model 512, 8 heads, feed-forward 3200, 4 encoder and 7 decoder layers and
a chunk of 100; the defaults here (d_model 128, 4 heads, feed-forward 512, 2 + 2 + 2 layers, chunk
20) train in minutes on a CPU, which is what the paper's fast fine-tuning asks for.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from copilot.errors import ConfigError
from policy.resnet import TORCHVISION_WIDTH, ResNet18, load_torchvision_weights

__all__ = ["ACTION_FRAMES", "MIN_IMAGE_PX", "ActConfig", "ActModel", "ActOutput", "kl_divergence", "count"]

ACTION_FRAMES = ("absolute", "relative")
MIN_IMAGE_PX = 32  # the backbone's stride: a smaller side leaves no feature map


def _posint(name: str, value: int, minimum: int = 1) -> None:
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{name}: must be an integer >= {minimum}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class ActConfig:
    """Every size of the ACT model.

    Attributes:
        joints: n, follower arm joints (the action is n joint targets [rad] plus the gripper [-]).
        extra_dim: k, task-state dimensions in the state (``obs/extra``; 0 on hardware).
        cameras: camera names, in the order their images are stacked; empty for state only.
        image_hw: (H, W) image size the backbone sees [px]; larger images are resized to it.
        chunk: actions predicted per query [steps of the recording rate].
        d_model: transformer width.
        heads: attention heads (must divide d_model).
        ff_dim: feed-forward width.
        enc_layers: transformer encoder layers.
        dec_layers: transformer decoder layers.
        cvae_layers: layers of the CVAE encoder.
        latent_dim: size of the latent z.
        dropout: dropout in the transformer layers [-].
        backbone_weights: a torchvision-format ResNet-18 state dict to start the backbone from
            (empty: random initialisation). Read when the model is built for training; a checkpoint
            carries the trained backbone itself.
        backbone_width: channels of the backbone's first stage: 64 is ResNet-18 (the only width
            pretrained weights fit); the tests' tiny image runs use a narrower one.
        action_frame: what the joint part of a predicted chunk is: "absolute" (joint targets
            [rad], ACT's) or "relative" (joint targets minus the joints observed when the chunk
            was predicted [rad], so that small motions are not lost under the arm's pose); the
            gripper command is absolute in both.
    """

    joints: int
    extra_dim: int = 0
    cameras: tuple[str, ...] = ()
    image_hw: tuple[int, int] = (96, 128)
    chunk: int = 20
    d_model: int = 128
    heads: int = 4
    ff_dim: int = 512
    enc_layers: int = 2
    dec_layers: int = 2
    cvae_layers: int = 2
    latent_dim: int = 16
    dropout: float = 0.1
    backbone_weights: str = ""
    backbone_width: int = TORCHVISION_WIDTH
    action_frame: str = "absolute"

    def __post_init__(self) -> None:
        _posint("joints", self.joints)
        _posint("extra_dim", self.extra_dim, 0)
        for name in ("chunk", "d_model", "heads", "ff_dim", "enc_layers", "dec_layers", "cvae_layers", "latent_dim"):
            _posint(name, getattr(self, name))
        if self.d_model % self.heads:
            raise ConfigError(f"heads: must divide d_model ({self.d_model}), got {self.heads}")
        if not (isinstance(self.dropout, (int, float)) and 0.0 <= self.dropout < 1.0):
            raise ConfigError(f"dropout: must be in [0, 1), got {self.dropout!r}")
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "image_hw", tuple(self.image_hw))
        if len(set(self.cameras)) != len(self.cameras) or not all(isinstance(c, str) and c for c in self.cameras):
            raise ConfigError(f"cameras: must be distinct non-empty names, got {self.cameras!r}")
        if len(self.image_hw) != 2 or any(not isinstance(v, int) or v < MIN_IMAGE_PX for v in self.image_hw):
            raise ConfigError(f"image_hw: must be two integers >= {MIN_IMAGE_PX} [px], got {self.image_hw!r}")
        _posint("backbone_width", self.backbone_width, 4)
        if self.backbone_weights and self.backbone_width != TORCHVISION_WIDTH:
            raise ConfigError(f"backbone_width: pretrained ResNet-18 weights need {TORCHVISION_WIDTH}, got {self.backbone_width}")
        if self.action_frame not in ACTION_FRAMES:
            raise ConfigError(f"action_frame: must be one of {', '.join(ACTION_FRAMES)}, got {self.action_frame!r}")

    @property
    def state_dim(self) -> int:
        """S: joints, gripper, extra."""
        return self.joints + 1 + self.extra_dim

    @property
    def relative_joints(self) -> int:
        """Leading action dimensions predicted relative to the observed joints (0: none)."""
        return self.joints if self.action_frame == "relative" else 0

    @property
    def action_dim(self) -> int:
        """A: joint targets and gripper."""
        return self.joints + 1

    def to_dict(self) -> dict[str, Any]:
        """Plain data (JSON) for a checkpoint."""
        d = asdict(self)
        d["cameras"], d["image_hw"] = list(self.cameras), list(self.image_hw)
        return d

    @staticmethod
    def from_dict(d: dict[str, Any]) -> ActConfig:
        """The inverse of :meth:`to_dict` (raises ConfigError on unknown or bad values)."""
        names = set(ActConfig.__dataclass_fields__)
        unknown = sorted(set(d) - names)
        if unknown:
            raise ConfigError(f"unknown ACT config keys: {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
        d = dict(d)
        d["cameras"] = tuple(d.get("cameras", ()))
        d["image_hw"] = tuple(d.get("image_hw", (96, 128)))
        try:
            return ActConfig(**d)
        except TypeError as err:
            raise ConfigError(f"bad ACT config: {err}") from err

    def parameter_count(self) -> int:
        """Trainable parameters of a model of this configuration (builds one, without weights files)."""
        cfg = ActConfig(**{**asdict(self), "backbone_weights": ""})
        return sum(p.numel() for p in ActModel(cfg).parameters())


@dataclass(frozen=True, slots=True)
class ActOutput:
    """What the model returns.

    Attributes:
        actions: (B, chunk, A) normalised actions.
        mu: (B, latent) posterior mean (zeros at inference).
        logvar: (B, latent) posterior log-variance (zeros at inference).
    """

    actions: Tensor
    mu: Tensor
    logvar: Tensor


def _encoder(cfg: ActConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(cfg.d_model, cfg.heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True)
    # Pre-norm layers train stably at a high learning rate; nested tensors do not apply to them.
    return nn.TransformerEncoder(layer, layers, norm=nn.LayerNorm(cfg.d_model), enable_nested_tensor=False)


class ActModel(nn.Module):
    """The ACT network.

    Args:
        cfg: the sizes.
    """

    def __init__(self, cfg: ActConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        # CVAE encoder: [CLS], state, actions.
        self.cvae_cls = nn.Parameter(torch.zeros(1, 1, d))
        self.cvae_state = nn.Linear(cfg.state_dim, d)
        self.cvae_action = nn.Linear(cfg.action_dim, d)
        self.cvae_pos = nn.Parameter(torch.randn(1, 2 + cfg.chunk, d) * 0.02)
        self.cvae = _encoder(cfg, cfg.cvae_layers)
        self.cvae_out = nn.Linear(d, 2 * cfg.latent_dim)
        # Main encoder: latent, state, image tokens.
        self.latent_in = nn.Linear(cfg.latent_dim, d)
        self.state_in = nn.Linear(cfg.state_dim, d)
        self.token_pos = nn.Parameter(torch.randn(1, 2, d) * 0.02)
        self.backbone: ResNet18 | None = None
        if cfg.cameras:
            self.backbone = ResNet18(cfg.backbone_width)
            if cfg.backbone_weights:
                load_torchvision_weights(self.backbone, cfg.backbone_weights)
            self.feature_proj = nn.Conv2d(self.backbone.feature_channels, d, 1)
            fh, fw = ResNet18.feature_hw(*cfg.image_hw)
            self.image_pos = nn.Parameter(torch.randn(1, fh * fw, d) * 0.02)
            self.camera_embed = nn.Parameter(torch.randn(len(cfg.cameras), 1, d) * 0.02)
        self.encoder = _encoder(cfg, cfg.enc_layers)
        # Decoder: learned queries, one per action of the chunk.
        self.queries = nn.Parameter(torch.randn(1, cfg.chunk, d) * 0.02)
        dec_layer = nn.TransformerDecoderLayer(d, cfg.heads, cfg.ff_dim, cfg.dropout, batch_first=True, norm_first=True)
        self.decoder = nn.TransformerDecoder(dec_layer, cfg.dec_layers, norm=nn.LayerNorm(d))
        self.action_out = nn.Linear(d, cfg.action_dim)

    def encode_latent(self, state: Tensor, actions: Tensor, pad: Tensor | None) -> tuple[Tensor, Tensor]:
        """Posterior mean and log-variance, each (B, latent), of (B, S) states and (B, chunk, A) actions."""
        b = state.shape[0]
        tokens = torch.cat([self.cvae_cls.expand(b, -1, -1), self.cvae_state(state)[:, None], self.cvae_action(actions)], dim=1)
        mask = None
        if pad is not None:  # padded steps past an episode's end must not inform the latent
            mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=pad.device), pad], dim=1)
        h = self.cvae(tokens + self.cvae_pos, src_key_padding_mask=mask)
        mu, logvar = self.cvae_out(h[:, 0]).chunk(2, dim=-1)
        return mu, logvar

    def image_tokens(self, images: Tensor) -> Tensor:
        """(B, C, 3, H, W) normalised images -> (B, C * h * w, d) feature tokens with positions."""
        assert self.backbone is not None
        b, c = images.shape[:2]
        f = self.feature_proj(self.backbone(images.flatten(0, 1)))  # (B*C, d, h, w)
        f = f.flatten(2).transpose(1, 2) + self.image_pos  # (B*C, h*w, d)
        f = f.view(b, c, -1, f.shape[-1]) + self.camera_embed
        return f.flatten(1, 2)

    def forward(
        self,
        state: Tensor,
        images: Tensor | None = None,
        actions: Tensor | None = None,
        pad: Tensor | None = None,
    ) -> ActOutput:
        """Predict a chunk of actions.

        Args:
            state: (B, S) normalised state.
            images: (B, C, 3, H, W) normalised images, one per configured camera (None for state only).
            actions: (B, chunk, A) normalised ground-truth actions (training: the CVAE encodes them);
                None at inference, where z = 0.
            pad: (B, chunk) True where ``actions`` is padding past the episode's end.
        """
        b = state.shape[0]
        lat = self.cfg.latent_dim
        if actions is not None:
            mu, logvar = self.encode_latent(state, actions, pad)
            z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)  # the reparametrisation trick
        else:
            mu = logvar = z = state.new_zeros(b, lat)
        tokens = torch.stack([self.latent_in(z), self.state_in(state)], dim=1) + self.token_pos
        if self.backbone is not None:
            if images is None or images.shape[1] != len(self.cfg.cameras):
                got = "none" if images is None else str(images.shape[1])
                raise ValueError(f"the model needs {len(self.cfg.cameras)} camera image(s), got {got}")
            tokens = torch.cat([tokens, self.image_tokens(images)], dim=1)
        memory = self.encoder(tokens)
        h = self.decoder(self.queries.expand(b, -1, -1), memory)
        return ActOutput(self.action_out(h), mu, logvar)


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(q(z | s, a) || N(0, I)) per sample, summed over the latent dimensions: (B,)."""
    return -0.5 * torch.sum(1.0 + logvar - mu.pow(2) - logvar.exp(), dim=-1)


def count(module: nn.Module) -> int:
    """Trainable parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
