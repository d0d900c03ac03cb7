"""ACT's parts: the ResNet-18 backbone, the model, the normalisation, the dataset reader, checkpoints."""

from __future__ import annotations

import json
import re
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from copilot.errors import CheckpointError, ConfigError, DatasetError, SchemaVersionError
from policy import act as act_module
from policy.act import ActConfig, ActModel, kl_divergence
from policy.checkpoint import load_checkpoint, peek_checkpoint, save_checkpoint
from policy.data import ChunkDataset, find_episode_files, load_episodes, read_episode, split_episodes, write_synthetic_dataset
from policy.normalize import IMAGENET_MEAN, IMAGENET_STD, Normalizer, normalize_images
from policy.resnet import FrozenBatchNorm2d, ResNet18, load_torchvision_weights

TINY = dict(d_model=32, heads=2, ff_dim=64, enc_layers=1, dec_layers=1, cvae_layers=1, latent_dim=4, chunk=5, dropout=0.0)


# ------------------------------------------------------------------------------------ ResNet-18
def torchvision_resnet18_state(gen: torch.Generator) -> dict[str, torch.Tensor]:
    """A state dict laid out as torchvision's resnet18 saves it (names, shapes, BN counters, fc)."""
    sd: dict[str, torch.Tensor] = {}

    def bn(prefix: str, c: int) -> None:
        sd[f"{prefix}.weight"] = torch.rand(c, generator=gen) + 0.5
        sd[f"{prefix}.bias"] = torch.randn(c, generator=gen) * 0.1
        sd[f"{prefix}.running_mean"] = torch.randn(c, generator=gen) * 0.1
        sd[f"{prefix}.running_var"] = torch.rand(c, generator=gen) + 0.5
        sd[f"{prefix}.num_batches_tracked"] = torch.tensor(1234)

    sd["conv1.weight"] = torch.randn(64, 3, 7, 7, generator=gen) * 0.05
    bn("bn1", 64)
    cin = 64
    for layer, cout in enumerate((64, 128, 256, 512), start=1):
        for block in range(2):
            p = f"layer{layer}.{block}"
            stride_in = cin if block == 0 else cout
            sd[f"{p}.conv1.weight"] = torch.randn(cout, stride_in, 3, 3, generator=gen) * (1.0 / (3 * stride_in**0.5))
            bn(f"{p}.bn1", cout)
            sd[f"{p}.conv2.weight"] = torch.randn(cout, cout, 3, 3, generator=gen) * (1.0 / (3 * cout**0.5))
            bn(f"{p}.bn2", cout)
            if block == 0 and layer > 1:
                sd[f"{p}.downsample.0.weight"] = torch.randn(cout, cin, 1, 1, generator=gen) * (1.0 / cin**0.5)
                bn(f"{p}.downsample.1", cout)
        cin = cout
    sd["fc.weight"] = torch.randn(1000, 512, generator=gen) * 0.01
    sd["fc.bias"] = torch.zeros(1000)
    return sd


def reference_forward(sd: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
    """ResNet-18's trunk written out with functional ops from the state dict (eval-mode batch norm)."""

    def bn(p: str, y: torch.Tensor) -> torch.Tensor:
        return F.batch_norm(
            y, sd[f"{p}.running_mean"], sd[f"{p}.running_var"], sd[f"{p}.weight"], sd[f"{p}.bias"], False, 0.0, 1e-5
        )

    y = F.relu(bn("bn1", F.conv2d(x, sd["conv1.weight"], stride=2, padding=3)))
    y = F.max_pool2d(y, 3, 2, 1)
    for layer in range(1, 5):
        for block in range(2):
            p = f"layer{layer}.{block}"
            stride = 2 if (block == 0 and layer > 1) else 1
            out = F.relu(bn(f"{p}.bn1", F.conv2d(y, sd[f"{p}.conv1.weight"], stride=stride, padding=1)))
            out = bn(f"{p}.bn2", F.conv2d(out, sd[f"{p}.conv2.weight"], padding=1))
            idn = (
                bn(f"{p}.downsample.1", F.conv2d(y, sd[f"{p}.downsample.0.weight"], stride=stride))
                if f"{p}.downsample.0.weight" in sd
                else y
            )
            y = F.relu(out + idn)
    return y


def test_resnet_loads_a_torchvision_state_dict_and_matches_a_functional_reference(tmp_path: Path) -> None:
    sd = torchvision_resnet18_state(torch.Generator().manual_seed(0))
    path = tmp_path / "resnet18.pth"
    torch.save(sd, path)
    net = ResNet18()
    load_torchvision_weights(net, path)
    own = net.state_dict()
    for k, v in own.items():
        assert torch.equal(v, sd[k]), k
    x = torch.randn(2, 3, 96, 128, generator=torch.Generator().manual_seed(1))
    net.train()  # frozen batch norm: train mode must behave exactly as eval
    with torch.no_grad():
        got = net(x)
        want = reference_forward(sd, x)
    assert got.shape == (2, 512, 3, 4) == (2, 512, *ResNet18.feature_hw(96, 128))
    assert torch.allclose(got, want, rtol=1e-4, atol=1e-4)


def test_resnet_rejects_a_state_dict_that_is_not_resnet18(tmp_path: Path) -> None:
    sd = torchvision_resnet18_state(torch.Generator().manual_seed(0))
    sd["layer3.1.conv2.weight"] = torch.zeros(256, 256, 1, 1)
    del sd["layer4.0.bn1.running_var"]
    path = tmp_path / "bad.pth"
    torch.save(sd, path)
    with pytest.raises(CheckpointError, match=r"missing: layer4\.0\.bn1\.running_var.*wrong shape: layer3\.1\.conv2\.weight"):
        load_torchvision_weights(ResNet18(), path)
    with pytest.raises(CheckpointError, match="no such backbone weights file"):
        load_torchvision_weights(ResNet18(), tmp_path / "none.pth")


def test_frozen_batch_norm_has_no_parameters_and_never_updates() -> None:
    bn = FrozenBatchNorm2d(4)
    assert list(bn.parameters()) == []
    before = {k: v.clone() for k, v in bn.state_dict().items()}
    bn.train()
    bn(torch.randn(8, 4, 5, 5) * 3 + 2)
    assert all(torch.equal(before[k], v) for k, v in bn.state_dict().items())
    net = ResNet18()
    assert not any("bn" in n or "downsample.1" in n for n, _ in net.named_parameters())
    net(torch.randn(1, 3, 64, 64)).sum().backward()
    assert net.conv1.weight.grad is not None and net.conv1.weight.grad.abs().sum() > 0


def test_act_model_with_a_backbone_loads_the_weights_file(tmp_path: Path) -> None:
    sd = torchvision_resnet18_state(torch.Generator().manual_seed(3))
    path = tmp_path / "r18.pth"
    torch.save(sd, path)
    model = ActModel(ActConfig(joints=2, cameras=("wrist",), image_hw=(64, 64), backbone_weights=str(path), **TINY))
    assert torch.equal(model.backbone.layer2[0].conv1.weight, sd["layer2.0.conv1.weight"])


# ------------------------------------------------------------------------------------ the model
def test_act_shapes_latent_and_inference_determinism() -> None:
    cfg = ActConfig(joints=3, extra_dim=2, **TINY)
    torch.manual_seed(0)
    model = ActModel(cfg)
    state = torch.randn(4, cfg.state_dim)
    actions = torch.randn(4, cfg.chunk, cfg.action_dim)
    out = model(state, actions=actions)
    assert out.actions.shape == (4, 5, 4) and out.mu.shape == (4, 4) and out.logvar.shape == (4, 4)
    assert kl_divergence(out.mu, out.logvar).shape == (4,)
    model.eval()
    a, b = model(state), model(state)
    assert torch.equal(a.actions, b.actions)  # z = 0, no dropout: deterministic
    assert torch.count_nonzero(a.mu) == 0
    # Padded actions must not inform the latent.
    pad = torch.zeros(4, cfg.chunk, dtype=torch.bool)
    pad[:, 3:] = True
    changed = actions.clone()
    changed[:, 3:] += 100.0
    mu1, _ = model.encode_latent(state, actions, pad)
    mu2, _ = model.encode_latent(state, changed, pad)
    mu3, _ = model.encode_latent(state, changed, None)
    assert torch.allclose(mu1, mu2, atol=1e-5) and not torch.allclose(mu1, mu3, atol=1e-3)


def test_image_model_uses_the_images() -> None:
    cfg = ActConfig(joints=2, cameras=("front", "wrist"), image_hw=(64, 96), **TINY)
    torch.manual_seed(0)
    model = ActModel(cfg).eval()
    state = torch.zeros(1, cfg.state_dim)
    im1 = torch.randn(1, 2, 3, 64, 96)
    out1 = model(state, im1).actions
    out2 = model(state, im1 * 2).actions
    assert out1.shape == (1, 5, 3) and not torch.allclose(out1, out2)
    with pytest.raises(ValueError, match="needs 2 camera"):
        model(state, im1[:, :1])


def test_act_config_is_validated_and_round_trips() -> None:
    with pytest.raises(ConfigError, match="heads: must divide d_model"):
        ActConfig(joints=7, d_model=30, heads=4)
    with pytest.raises(ConfigError, match="joints"):
        ActConfig(joints=0)
    with pytest.raises(ConfigError, match="cameras"):
        ActConfig(joints=7, cameras=("a", "a"))
    with pytest.raises(ConfigError, match="dropout"):
        ActConfig(joints=7, dropout=1.0)
    cfg = ActConfig(joints=6, extra_dim=1, cameras=("wrist",), image_hw=(48, 64), chunk=7)
    assert ActConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ConfigError, match="unknown ACT config keys: colour"):
        ActConfig.from_dict({**cfg.to_dict(), "colour": 1})


def test_documented_parameter_counts_are_the_real_ones() -> None:
    doc = act_module.__doc__ or ""
    state = int(re.search(r"state only\s+([\d,]+)", doc).group(1).replace(",", ""))
    image = int(re.search(r"one camera \(ResNet-18 backbone\)\s+([\d,]+)", doc).group(1).replace(",", ""))
    assert ActConfig(joints=7, extra_dim=3).parameter_count() == state
    assert ActConfig(joints=7, extra_dim=3, cameras=("agentview",)).parameter_count() == image


# ------------------------------------------------------------------------------------ normalisation
def test_normalizer_floors_the_std_and_round_trips() -> None:
    rng = np.random.default_rng(0)
    states = np.c_[rng.normal(1.0, 2.0, 500), np.full(500, 0.3)]
    actions = rng.normal(-1.0, 0.5, (500, 3))
    n = Normalizer.fit(states, actions, std_floor=0.05)
    assert n.state_std[1] == pytest.approx(0.05) and n.state_std[0] == pytest.approx(states[:, 0].std(), rel=1e-5)
    x = torch.tensor(actions[:5], dtype=torch.float32)
    assert torch.allclose(n.unaction(n.action(x)), x, atol=1e-5)
    assert torch.allclose(n.state(torch.tensor(states[:, :], dtype=torch.float32)).mean(0)[0], torch.tensor(0.0), atol=1e-5)
    back = Normalizer.from_tensors(n.tensors())
    assert np.array_equal(back.action_std, n.action_std)
    with pytest.raises(CheckpointError, match="normalisation missing: action_std"):
        Normalizer.from_tensors({k: v for k, v in n.tensors().items() if k != "norm.action_std"})


def test_images_are_scaled_and_imagenet_normalised() -> None:
    im = torch.zeros(2, 4, 5, 3, dtype=torch.uint8)
    im[..., 0] = 255
    out = normalize_images(im)
    assert out.shape == (2, 3, 4, 5)
    assert torch.allclose(out[:, 0], torch.tensor((1.0 - IMAGENET_MEAN[0]) / IMAGENET_STD[0]))
    assert torch.allclose(out[:, 2], torch.tensor(-IMAGENET_MEAN[2] / IMAGENET_STD[2]))


@pytest.mark.parametrize("shape", [(6, 7, 3), (2, 6, 7, 3), (4, 2, 6, 7, 3)])
def test_normalized_images_are_contiguous_and_exact(shape: tuple[int, ...]) -> None:
    """Any batch of cameras comes out contiguous (NCHW strides), with the reference values."""
    gen = torch.Generator().manual_seed(0)
    im = torch.randint(0, 256, shape, dtype=torch.uint8, generator=gen)
    out = normalize_images(im)
    assert out.dtype == torch.float32 and out.is_contiguous()
    assert out.shape == (*shape[:-3], 3, shape[-3], shape[-2])
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    ref = (im.movedim(-1, -3).double() / 255.0 - mean.double()) / std.double()
    assert torch.allclose(out.double(), ref, atol=1e-5, rtol=0)
    assert im.dtype == torch.uint8 and im.shape == shape  # the input is left alone


# ------------------------------------------------------------------------------------ data
def test_dataset_reader_samples_chunks_and_padding(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path, demos=3, clips=2, steps=30, clip_steps=12, pre_steps=4, joints=4, extra_dim=2)
    eps = load_episodes([tmp_path])
    assert [e.kind for e in eps].count("clip") == 2 and len(eps) == 5
    clip = next(e for e in eps if e.kind == "clip")
    assert clip.steps == 16 and not clip.sample[:4].any() and clip.sample[4:].all()  # pre-steps are not targets
    assert clip.state.shape == (16, 4 + 1 + 2) and clip.action.shape == (16, 5)
    ds = ChunkDataset(eps, chunk=6)
    assert len(ds) == 3 * 30 + 2 * 12 and int(ds.is_clip.sum()) == 24
    k = next(i for i, e in enumerate(eps) if e.kind == "demo")
    demo, offset = eps[k], sum(e.steps for e in eps[:k])
    last = int(np.flatnonzero(ds.starts.numpy() == offset + 29)[0])  # the demo's last step
    first = int(np.flatnonzero(ds.starts.numpy() == offset)[0])
    b = ds.batch(torch.tensor([last, first]))
    assert b.actions.shape == (2, 6, 5) and b.pad[0, 1:].all() and not b.pad[0, 0] and not b.pad[1].any()
    assert torch.equal(b.actions[0, 5], b.actions[0, 0])  # padding repeats the last action
    assert torch.equal(b.actions[0, 0], torch.from_numpy(demo.action[29]))
    assert torch.equal(b.actions[1], torch.from_numpy(demo.action[:6]))
    assert torch.equal(b.state[1], torch.from_numpy(demo.state[0]))
    assert b.images is None and not b.clip.any()
    c = ds.batch(ds.clip_indices[:1])
    assert c.clip.all() and torch.equal(c.state[0], torch.from_numpy(clip.state[4]))  # first intervention step


def test_split_is_by_episode_and_stable_when_clips_are_added(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path / "a", demos=10, clips=0, steps=10)
    train1, val1 = split_episodes(load_episodes([tmp_path / "a"]), 0.2, seed=3)
    write_synthetic_dataset(tmp_path / "a", demos=0, clips=6, steps=10, task="synthetic")
    train2, val2 = split_episodes(load_episodes([tmp_path / "a"]), 0.2, seed=3)
    assert val1 and {e.name for e in val1} <= {e.name for e in val2}
    assert {e.name for e in train1} <= {e.name for e in train2}
    assert any(e.kind == "clip" for e in val2) and any(e.kind == "clip" for e in train2)
    assert not {e.name for e in train2} & {e.name for e in val2}


def test_images_are_read_and_resized(tmp_path: Path) -> None:
    write_synthetic_dataset(tmp_path, demos=1, clips=0, steps=5, cameras=("front",), image_hw=(64, 80))
    ep = load_episodes([tmp_path], cameras=("front",), image_hw=(32, 40))[0]
    assert ep.images["front"].shape == (5, 32, 40, 3) and ep.images["front"].dtype == np.uint8
    assert ep.images["front"].max() > 150  # the bright square survived the resize
    with pytest.raises(DatasetError, match="camera 'wrist' not recorded; cameras in the file: front"):
        load_episodes([tmp_path], cameras=("wrist",))


def test_a_step_whose_frame_never_came_shows_the_last_frame_as_the_exports_do(tmp_path: Path) -> None:
    """The recorder leaves a black image where a camera's frame never came (frame_seq -1); the
    exports repeat the last frame that came (before the first one: the first), and so must training."""
    (f,) = write_synthetic_dataset(tmp_path, demos=1, clips=0, steps=6, cameras=("front",), image_hw=(64, 80))
    seq = np.array([-1, 1, -1, -1, 4, 5])
    # A frame of its own at each step (the synthetic ones repeat), black where none came, as the
    # recorder writes it.
    frames = np.stack([np.full((64, 80, 3), 40 * (i + 1), np.uint8) for i in range(6)])
    with h5py.File(f, "a") as h:
        for step in range(6):
            h["images/front"][step] = frames[step] if seq[step] >= 0 else 0
        if "frame_seq/front" in h:
            del h["frame_seq/front"]
        h.create_dataset("frame_seq/front", data=seq)
    got = read_episode(f, cameras=("front",), image_hw=(64, 80)).images["front"]
    for step, shown in enumerate([1, 1, 1, 1, 4, 5]):
        np.testing.assert_array_equal(got[step], frames[shown], err_msg=f"step {step}")


def test_bad_datasets_give_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such file or directory"):
        find_episode_files([tmp_path / "nothing"])
    with pytest.raises(DatasetError, match=r"no \*\.hdf5 episodes"):
        find_episode_files([tmp_path])
    (f,) = write_synthetic_dataset(tmp_path, demos=1, clips=0, steps=5)
    with h5py.File(f, "a") as h:
        h.attrs["schema_version"] = 2
    with pytest.raises(SchemaVersionError, match="schema version 2 is newer than this copilot reads"):
        read_episode(f)
    with h5py.File(f, "a") as h:
        h.attrs["schema_version"] = 1
        del h["action/gripper"]
    with pytest.raises(DatasetError, match="dataset 'action/gripper' missing"):
        read_episode(f)
    junk = tmp_path / "junk.hdf5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(DatasetError, match="not a readable HDF5 file"):
        read_episode(junk)


# ------------------------------------------------------------------------------------ checkpoints
def _tiny_checkpoint(path: Path, **over: object) -> tuple[ActModel, Normalizer]:
    cfg = ActConfig(joints=3, extra_dim=1, **{**TINY, **over})
    torch.manual_seed(0)
    model = ActModel(cfg)
    rng = np.random.default_rng(0)
    norm = Normalizer.fit(rng.normal(size=(50, cfg.state_dim)), rng.normal(size=(50, cfg.action_dim)))
    save_checkpoint(
        path,
        model=model,
        config=cfg,
        normalizer=norm,
        joint_names=("a", "b", "c"),
        rate_hz=30.0,
        step=7,
        data_fingerprint="f" * 64,
    )
    return model, norm


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    path = tmp_path / "p.safetensors"
    model, norm = _tiny_checkpoint(path)
    ck = load_checkpoint(path)
    assert ck.step == 7 and ck.joint_names == ("a", "b", "c") and ck.rate_hz == 30.0 and ck.data_fingerprint == "f" * 64
    assert ck.meta["software_version"] and ck.meta["torch_version"] == torch.__version__
    assert np.array_equal(ck.normalizer.state_mean, norm.state_mean)
    x = torch.randn(3, ck.config.state_dim)
    model.eval()
    assert torch.equal(ck.build_model()(x).actions, model(x).actions)
    assert len(ck.version) == 12


def test_bad_checkpoints_give_clear_errors(tmp_path: Path) -> None:
    path = tmp_path / "p.safetensors"
    _tiny_checkpoint(path)
    raw = path.read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_checkpoint(tmp_path / "cut.safetensors")
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        peek_checkpoint(tmp_path / "cut.safetensors")
    (tmp_path / "tiny.safetensors").write_bytes(raw[:5])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        peek_checkpoint(tmp_path / "tiny.safetensors")
    assert peek_checkpoint(path)["step"] == 7
    with pytest.raises(CheckpointError, match="cannot read checkpoint"):
        load_checkpoint(tmp_path / "missing.safetensors")
    # Weights of one size under the config of another.
    from safetensors.torch import load_file, save_file

    meta = json.loads(__import__("safetensors").safe_open(str(path), "pt").metadata()["copilot"])
    meta["config"]["d_model"] = 64
    save_file(load_file(str(path)), str(tmp_path / "shapes.safetensors"), metadata={"copilot": json.dumps(meta)})
    with pytest.raises(CheckpointError, match=r"wrong shapes: .*\(config wants"):
        load_checkpoint(tmp_path / "shapes.safetensors")
    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
    with pytest.raises(CheckpointError, match="not a copilot ACT checkpoint"):
        load_checkpoint(tmp_path / "other.safetensors")


class _Trap:
    """Unpickling this object would create a file: a checkpoint loader must never do it."""

    marker = ""

    def __reduce__(self):  # noqa: D105
        return (Path.touch, (Path(self.marker),))


def test_a_pickle_is_never_unpickled(tmp_path: Path) -> None:
    trap = _Trap()
    trap.marker = str(tmp_path / "pwned")
    torch.save({"model": trap}, tmp_path / "evil.safetensors")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "evil.safetensors")
    torch.save({"conv1.weight": trap}, tmp_path / "evil.pth")
    with pytest.raises(CheckpointError):
        load_torchvision_weights(ResNet18(), tmp_path / "evil.pth")
    assert not (tmp_path / "pwned").exists()


def test_two_folders_with_the_same_file_names_lose_no_episode(tmp_path: Path) -> None:
    """Two recorders number from 1: a session's folder and the policy's D0 both hold demo_000001.
    Both are episodes; the same file reached twice (a folder and its subfolder) still counts once."""
    a, b = tmp_path / "session", tmp_path / "d0"
    write_synthetic_dataset(a, demos=2, clips=0, steps=5)
    write_synthetic_dataset(b, demos=2, clips=0, steps=5, seed=1)
    names_a = [n for _, n in find_episode_files([a])]
    found = find_episode_files([a, b])
    assert len(found) == 4 and len({f.resolve() for f, _ in found}) == 4
    assert set(names_a) <= {n for _, n in found}  # the first folder's names (and split) unchanged
    assert len(find_episode_files([a, a, *sorted(a.rglob("*.hdf5"))])) == 2
