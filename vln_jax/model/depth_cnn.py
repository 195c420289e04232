"""Depth CNN: three stride-2 3x3 convs (16/32/64) + GroupNorm(8) + ReLU, avg pool, linear -> 512.

Write for one depth image, vmap for batches::

    x = depth_cnn.preprocess_depth(depth, cfg.depth_mean, cfg.depth_std, cfg.depth_fill,
                                   (cfg.depth_height, cfg.depth_width))   # [h, w, 1]
    feat = depth_cnn.apply(params, x, cfg)                                 # [512]

Params::

    {"convs": [{"conv": {"kernel": [3,3,Ci,Co], "bias": [Co]}, "norm": {"scale": [Co], "bias": [Co]}}, ...],
     "fc": {"kernel": [C_last, out], "bias": [out]}}

Torch layout for :func:`from_torch_state_dict` (a module with ``convs = ModuleList[Conv2d]``,
``norms = ModuleList[GroupNorm]``, ``fc = Linear``): ``convs.{i}.weight|bias``,
``norms.{i}.weight|bias``, ``fc.weight|bias``.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.model import conv
from vln_jax.model.vision_config import VisionConfig

Params = dict[str, Any]


@functools.partial(jax.jit, static_argnames="cfg")
def init(key: jax.Array, cfg: VisionConfig) -> Params:
    """Kaiming normal (fan_out) conv weights, zero conv bias, GroupNorm 1/0, torch Linear init."""
    k_conv, k_fc = jax.random.split(key)
    cs = (1,) + tuple(cfg.depth_channels)
    ws = conv.conv2d_init_many(k_conv, [(3, 3, cs[i], cs[i + 1]) for i in range(len(cs) - 1)])
    convs = [
        {
            "conv": {"kernel": w, "bias": jnp.zeros((c_out,), jnp.float32)},  # [3,3,Ci,Co], [Co]
            "norm": conv.group_norm_init(c_out),
        }
        for w, c_out in zip(ws, cfg.depth_channels, strict=True)
    ]
    c_in = cs[-1]
    return {"convs": convs, "fc": conv.dense_init(k_fc, c_in, cfg.depth_out)}


def preprocess_depth(
    depth: jax.Array,  # [H, W] float32, metres
    mean: float,  # metres, dataset mean
    std: float,  # metres, dataset std (> 0)
    fill: float,  # metres, replaces non-finite values (NaN, +-inf)
    out_hw: tuple[int, int],  # (h, w) CNN input size
) -> jax.Array:  # [h, w, 1] float32
    """Non-finite -> ``fill``, then (d - mean) / std, then bilinear resize to ``out_hw``.

    The resize is half-pixel (``align_corners=False``) without antialiasing and matches
    ``torch.nn.functional.interpolate(x, size=out_hw, mode="bilinear", align_corners=False)``.
    Normalising before or after the resize is the same (the weights sum to 1).
    """
    depth = jnp.asarray(depth)
    if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
    if depth.ndim != 2 or not jnp.issubdtype(depth.dtype, jnp.floating):
        raise ValueError(
            f"depth_cnn.preprocess_depth: expected depth of shape [H, W] (or [H, W, 1]) and a "
            f"float dtype, got shape {tuple(depth.shape)} dtype {depth.dtype}"
        )
    if isinstance(std, (int, float)) and not std > 0:  # traced stds are the caller's job
        raise ValueError(f"depth_cnn.preprocess_depth: std={std!r}: must be > 0")
    d = depth.astype(jnp.float32)  # [H, W]
    d = jnp.where(jnp.isfinite(d), d, jnp.float32(fill))
    d = (d - mean) / std
    return conv.resize_bilinear(d, out_hw)[..., None]  # [h, w, 1]


def apply(
    params: Params,
    x: jax.Array,  # [h, w, 1] float, preprocessed depth
    cfg: VisionConfig | None = None,
) -> jax.Array:  # [out] (cfg.depth_dim, 512 in the paper)
    """One preprocessed depth image -> its feature. ``cfg`` pins the expected input size and
    the GroupNorm groups / eps (default 8 groups, eps 1e-5, any size)."""
    if cfg is not None:
        expect = f"[{cfg.depth_height}, {cfg.depth_width}, 1]"
        ok = x.ndim == 3 and tuple(x.shape) == (cfg.depth_height, cfg.depth_width, 1)
    else:
        expect = "[h, w, 1]"
        ok = x.ndim == 3 and x.shape[-1] == 1
    if not ok or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(
            f"depth_cnn.apply: expected one preprocessed depth image of shape {expect} and a float "
            f"dtype (vmap for batches; preprocess_depth makes it), got shape {tuple(x.shape)} "
            f"dtype {x.dtype}"
        )
    groups = cfg.depth_groups if cfg is not None else 8
    eps = cfg.gn_eps if cfg is not None else 1e-5
    h = x
    for layer in params["convs"]:
        h = conv.conv2d(layer["conv"], h, stride=2, padding=1)  # [h/2, w/2, Co]
        h = jax.nn.relu(conv.group_norm(layer["norm"], h, groups=groups, eps=eps))
    return conv.dense(params["fc"], conv.global_avg_pool(h))  # [out]


def from_torch_state_dict(sd: Mapping[str, np.ndarray], cfg: VisionConfig | None = None) -> Params:
    """Params from a torch state dict in the layout of this module's docstring."""
    cfg = cfg if cfg is not None else VisionConfig()
    used: set[str] = set()

    def take(key: str, shape: tuple[int, ...]) -> np.ndarray:
        if key not in sd:
            raise ValueError(f"depth_cnn state dict: missing key {key!r} (expected shape {shape})")
        a = np.asarray(sd[key])
        if tuple(a.shape) != shape:
            raise ValueError(
                f"depth_cnn state dict: key {key!r} has shape {tuple(a.shape)}, expected {shape}"
            )
        used.add(key)
        return a.astype(np.float32)

    convs = []
    c_in = 1
    for i, c_out in enumerate(cfg.depth_channels):
        w = take(f"convs.{i}.weight", (c_out, c_in, 3, 3))  # [Co, Ci, 3, 3]
        convs.append(
            {
                "conv": {
                    "kernel": jnp.asarray(w.transpose(2, 3, 1, 0)),  # [3, 3, Ci, Co]
                    "bias": jnp.asarray(take(f"convs.{i}.bias", (c_out,))),
                },
                "norm": {
                    "scale": jnp.asarray(take(f"norms.{i}.weight", (c_out,))),
                    "bias": jnp.asarray(take(f"norms.{i}.bias", (c_out,))),
                },
            }
        )
        c_in = c_out
    fc_w = take("fc.weight", (cfg.depth_out, c_in))  # [out, in]
    fc = {"kernel": jnp.asarray(fc_w.T), "bias": jnp.asarray(take("fc.bias", (cfg.depth_out,)))}
    unexpected = sorted(set(sd) - used)
    if unexpected:
        raise ValueError(f"depth_cnn state dict: unexpected keys {unexpected[:8]}")
    return {"convs": convs, "fc": fc}
