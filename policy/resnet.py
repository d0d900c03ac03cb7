"""ResNet-18 in plain torch (no torchvision), with frozen batch norm, as ACT's image backbone.

The module names match torchvision's ``resnet18`` exactly (``conv1``, ``bn1``, ``layer1.0.conv1``,
``layer2.0.downsample.0`` ...), so a torchvision-format state dict saved to a file loads as it is:
:func:`load_torchvision_weights` drops the classifier (``fc.*``) and the batch-norm counters, which
a frozen backbone has no use for, and reports any other difference by name.

Batch norm is frozen (fixed affine and statistics, as DETR and ACT do): batches of a few demos give
poor batch statistics, and a frozen backbone behaves the same in training and at inference.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from copilot.errors import CheckpointError

__all__ = ["FrozenBatchNorm2d", "BasicBlock", "ResNet18", "load_torchvision_weights", "TORCHVISION_WIDTH"]

TORCHVISION_WIDTH = 64  # channels of ResNet-18's first stage: what torchvision's weights have
_STRIDE = 32  # input pixels per feature-map cell


class FrozenBatchNorm2d(nn.Module):
    """Batch norm with fixed statistics and affine parameters (buffers, never trained).

    Args:
        channels: number of channels C of the (B, C, H, W) input.
        eps: added to the variance [-].
    """

    # the buffers registered in __init__
    weight: Tensor
    bias: Tensor
    running_mean: Tensor
    running_var: Tensor

    def __init__(self, channels: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.register_buffer("weight", torch.ones(channels))
        self.register_buffer("bias", torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: Tensor) -> Tensor:
        # Folded into one scale and shift: cheaper than F.batch_norm and exact in eval semantics.
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def _conv3x3(cin: int, cout: int, stride: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """Two 3x3 convolutions with a residual connection (torchvision's ``BasicBlock``)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = _conv3x3(cin, cout, stride)
        self.bn1 = FrozenBatchNorm2d(cout)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = _conv3x3(cout, cout)
        self.bn2 = FrozenBatchNorm2d(cout)
        self.downsample: nn.Module | None = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(nn.Conv2d(cin, cout, 1, stride=stride, bias=False), FrozenBatchNorm2d(cout))

    def forward(self, x: Tensor) -> Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18(nn.Module):
    """The ResNet-18 trunk without its classifier: (B, 3, H, W) -> (B, 8 w, ceil(H/32), ceil(W/32)).

    The input is an ImageNet-normalised RGB image (see ``policy.normalize``).

    Args:
        width: w, channels of the first stage (the stages have w, 2 w, 4 w, 8 w). ResNet-18's is
            64, the only width torchvision's weights fit; a narrower trunk (8) keeps the tests'
            image runs fast with the same structure.

    Attributes:
        feature_channels: 8 w, channels of the last stage's feature map.
    """

    def __init__(self, width: int = TORCHVISION_WIDTH) -> None:
        super().__init__()
        w = width
        self.width, self.feature_channels = w, 8 * w
        self.conv1 = nn.Conv2d(3, w, 7, stride=2, padding=3, bias=False)
        self.bn1 = FrozenBatchNorm2d(w)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.layer1 = nn.Sequential(BasicBlock(w, w), BasicBlock(w, w))
        self.layer2 = nn.Sequential(BasicBlock(w, 2 * w, 2), BasicBlock(2 * w, 2 * w))
        self.layer3 = nn.Sequential(BasicBlock(2 * w, 4 * w, 2), BasicBlock(4 * w, 4 * w))
        self.layer4 = nn.Sequential(BasicBlock(4 * w, 8 * w, 2), BasicBlock(8 * w, 8 * w))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):  # torchvision's initialisation, for training from scratch
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def forward(self, x: Tensor) -> Tensor:
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))

    @staticmethod
    def feature_hw(h: int, w: int) -> tuple[int, int]:
        """The feature map's size for an (h, w) input [cells]."""

        def down(n: int) -> int:
            for k, s, p in ((7, 2, 3), (3, 2, 1), (3, 2, 1), (3, 2, 1), (3, 2, 1)):
                n = (n + 2 * p - k) // s + 1
            return n

        return down(h), down(w)


_IGNORED_SUFFIXES = ("num_batches_tracked",)


def load_torchvision_weights(model: ResNet18, path: str | Path) -> None:
    """Load a torchvision-format ResNet-18 state dict from ``path`` into ``model``.

    The file is read with ``torch.load(weights_only=True)`` (no arbitrary objects are unpickled)
    or, for ``.safetensors``, with safetensors. ``fc.*`` and the batch-norm counters are dropped.

    Raises:
        CheckpointError: the file is missing or unreadable, or its keys or shapes do not match a
            ResNet-18 (the message lists the first differences).
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such backbone weights file")
    try:
        if p.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(p))
        else:
            state = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as err:  # torch and safetensors raise many types for a bad file
        raise CheckpointError(f"{p}: cannot read backbone weights: {err}") from err
    if not isinstance(state, dict) or not all(isinstance(v, Tensor) for v in state.values()):
        raise CheckpointError(f"{p}: not a state dict of tensors")
    state = {k: v for k, v in state.items() if not k.startswith("fc.") and not k.endswith(_IGNORED_SUFFIXES)}
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    wrong = [
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}" for k, v in own.items() if k in state and state[k].shape != v.shape
    ]
    if missing or unexpected or wrong:
        parts = []
        for label, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                parts.append(f"{label}: {', '.join(items[:5])}{' ...' if len(items) > 5 else ''}")
        raise CheckpointError(f"{p}: not a torchvision ResNet-18 state dict ({'; '.join(parts)})")
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()})
