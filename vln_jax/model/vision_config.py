"""Config of the navigator's vision: ResNet-18 on RGB and a small CNN on depth.

``VisionConfig`` is frozen and validated in ``__post_init__``; a bad value raises
:class:`vln_jax.config.ConfigError` naming the field (``vision.<name>``) and the accepted range.

Presets (:func:`vision_preset`):

- ``paper``: the source work's sizes. 224x224 RGB into a standard ResNet-18 (stem 64, widths
  64/128/256/512, depths 2/2/2/2) -> 512; 224x224 depth into 3 stride-2 3x3 convs 16/32/64 with
  GroupNorm(8) -> Linear -> 512. This preset loads torchvision / HF ResNet-18 weights.
- ``small``: CPU tests and demos. 64x64 inputs, a narrower ResNet (stem 16, widths 16/32/64/128)
  -> 128 and a depth head -> 128. Pretrained ResNet-18 weights do not fit this preset.

Read the output widths from :attr:`VisionConfig.rgb_dim` / :attr:`VisionConfig.depth_dim`
instead of hard-coding 512.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass
from typing import Any

from vln_jax.config import ConfigError, _check_float, _check_int, _prefix, pick_preset

IMAGENET_MEAN: tuple[float, float, float] = (0.485, 0.456, 0.406)
IMAGENET_STD: tuple[float, float, float] = (0.229, 0.224, 0.225)


def _check_int_tuple(obj: Any, name: str, length: int | None, lo: int, hi: int) -> None:
    v = getattr(obj, name)
    ok = isinstance(v, tuple) and (length is None or len(v) == length) and len(v) > 0
    ok = ok and all(not isinstance(e, bool) and isinstance(e, int) and lo <= e <= hi for e in v)
    if not ok:
        n = f"{length} " if length is not None else "a non-empty tuple of "
        raise ConfigError(f"{_prefix(obj)}{name}={v!r}: must be {n}integers in [{lo}, {hi}]")


def _check_float_tuple(
    obj: Any, name: str, length: int, lo: float, hi: float, lo_open: bool
) -> None:
    v = getattr(obj, name)
    ok = isinstance(v, tuple) and len(v) == length
    ok = ok and all(
        isinstance(e, (int, float))
        and not isinstance(e, bool)
        and math.isfinite(e)
        and (e > lo if lo_open else e >= lo)
        and e <= hi
        for e in v
    )
    if not ok:
        left = "(" if lo_open else "["
        raise ConfigError(
            f"{_prefix(obj)}{name}={v!r}: must be {length} finite numbers in {left}{lo}, {hi}]"
        )


@dataclass(frozen=True)
class VisionConfig:
    """RGB ResNet and depth CNN (``vln_jax.model.resnet``, ``vln_jax.model.depth_cnn``)."""

    SECTION: typing.ClassVar[str] = "vision"
    # --- RGB (ResNet) -------------------------------------------------------------------------
    image_height: int = 224  # pixels, RGB input to the ResNet
    image_width: int = 224  # pixels
    rgb_mean: tuple[float, ...] = IMAGENET_MEAN  # per-channel mean of rgb/255 (ImageNet)
    rgb_std: tuple[float, ...] = IMAGENET_STD  # per-channel std of rgb/255 (ImageNet)
    resnet_depths: tuple[int, ...] = (2, 2, 2, 2)  # basic blocks per stage (ResNet-18)
    resnet_stem_width: int = 64  # channels of the 7x7 stride-2 stem conv
    resnet_widths: tuple[int, ...] = (64, 128, 256, 512)  # channels per stage
    bn_eps: float = 1e-5  # BatchNorm epsilon (torch default)
    # --- depth CNN ----------------------------------------------------------------------------
    depth_height: int = 224  # pixels, depth input to the CNN (after resize)
    depth_width: int = 224  # pixels
    depth_channels: tuple[int, ...] = (16, 32, 64)  # channels of the stride-2 3x3 convs
    depth_groups: int = 8  # GroupNorm groups after every conv
    depth_out: int = 512  # width of the final linear layer
    gn_eps: float = 1e-5  # GroupNorm epsilon (torch default)
    # Depth normalisation with the dataset's statistics (metres): non-finite -> depth_fill,
    # then (d - depth_mean) / depth_std. Set these from the training set.
    depth_mean: float = 0.0  # metres
    depth_std: float = 1.0  # metres
    depth_fill: float = 0.0  # metres, replaces NaN / +-inf before normalisation

    def __post_init__(self) -> None:
        _check_int(self, "image_height", 1, 4096)
        _check_int(self, "image_width", 1, 4096)
        _check_float_tuple(self, "rgb_mean", 3, -10.0, 10.0, lo_open=False)
        _check_float_tuple(self, "rgb_std", 3, 0.0, 10.0, lo_open=True)
        _check_int_tuple(self, "resnet_depths", None, 1, 64)
        _check_int(self, "resnet_stem_width", 1, 4096)
        _check_int_tuple(self, "resnet_widths", len(self.resnet_depths), 1, 8192)
        _check_float(self, "bn_eps", 0.0, 1.0, lo_open=True)
        _check_int(self, "depth_height", 1, 4096)
        _check_int(self, "depth_width", 1, 4096)
        _check_int_tuple(self, "depth_channels", None, 1, 4096)
        _check_int(self, "depth_groups", 1, 4096)
        for c in self.depth_channels:
            if c % self.depth_groups:
                raise ConfigError(
                    f"vision.depth_groups={self.depth_groups}: must divide every entry of "
                    f"vision.depth_channels={self.depth_channels}"
                )
        _check_int(self, "depth_out", 1, 8192)
        _check_float(self, "gn_eps", 0.0, 1.0, lo_open=True)
        _check_float(self, "depth_mean", -1e6, 1e6)
        _check_float(self, "depth_std", 0.0, 1e6, lo_open=True)
        _check_float(self, "depth_fill", -1e6, 1e6)

    def replace(self, **changes: Any) -> VisionConfig:
        return dataclasses.replace(self, **changes)

    @property
    def rgb_dim(self) -> int:
        """Width of the ResNet's pooled feature (512 for ResNet-18)."""
        return self.resnet_widths[-1]

    @property
    def depth_dim(self) -> int:
        """Width of the depth CNN's feature (512 in the paper)."""
        return self.depth_out


VISION_PRESETS: dict[str, VisionConfig] = {
    "paper": VisionConfig(),
    "small": VisionConfig(
        image_height=64,
        image_width=64,
        resnet_stem_width=16,
        resnet_widths=(16, 32, 64, 128),
        depth_height=64,
        depth_width=64,
        depth_out=128,
    ),
}


def vision_preset(name: str) -> VisionConfig:
    return pick_preset(VISION_PRESETS, name, "vision preset")
