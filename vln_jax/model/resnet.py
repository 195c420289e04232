"""ResNet-18 (basic blocks) on ImageNet-normalised RGB -> a pooled feature [512].

Architecture (torchvision ``resnet18`` / transformers ``ResNetModel(layer_type="basic")``):
stem 7x7 stride-2 conv (no bias) + BN + ReLU + 3x3 stride-2 max pool; four stages of basic
blocks (two 3x3 convs with BN, ReLU after the residual sum); the first block of stages 2-4 has
stride 2 and a 1x1 stride-2 conv + BN shortcut (any block whose width or stride changes gets
one); global average pool.

Write for one image, vmap for batches::

    params = resnet.init(key, cfg)                       # or from_torchvision_state_dict(...)
    x = resnet.preprocess(rgb_uint8)                     # [H, W, 3] float32
    feat = resnet.apply(params, x)                       # [512]
    feats = jax.vmap(resnet.apply, (None, 0))(params, xs)  # [B, 512]

BatchNorm runs in inference mode (running statistics) unless ``batch_stats=True``.

Params (plain dicts / lists of ``jnp`` arrays)::

    {"stem": {"conv": {"kernel": [7,7,3,C0]}, "bn": {scale, bias, mean, var}},
     "stages": [[block, ...] per stage]}
    block = {"conv1": {"kernel": [3,3,Ci,Co]}, "bn1": ..., "conv2": {"kernel": [3,3,Co,Co]}, "bn2": ...,
             optionally "down_conv": {"kernel": [1,1,Ci,Co]}, "down_bn": ...}

The stages are unrolled in Python: their blocks have different shapes (and ResNet-18 has two
blocks per stage), so there is nothing to scan over.

Importers read torchvision (``conv1.weight``, ``layer1.0.downsample.0.weight``, ...) and
transformers (``embedder.embedder.convolution.weight``, ``encoder.stages.0.layers.0...``) state
dicts, from memory or ``.safetensors``; a missing key, a wrong shape or an unexpected key raises a
``ValueError`` naming it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.model import conv
from vln_jax.model.vision_config import IMAGENET_MEAN, IMAGENET_STD, VisionConfig

Params = dict[str, Any]


# ---------------------------------------------------------------------------------------------
# Architecture
# ---------------------------------------------------------------------------------------------


def _blocks(cfg: VisionConfig) -> Iterator[tuple[int, int, int, int, int, bool]]:
    """(stage, block, c_in, c_out, stride, has_shortcut_conv) for every basic block."""
    c_in = cfg.resnet_stem_width
    for s, (depth, c_out) in enumerate(zip(cfg.resnet_depths, cfg.resnet_widths, strict=True)):
        for b in range(depth):
            stride = _block_stride(s, b)
            yield s, b, c_in, c_out, stride, (stride != 1 or c_in != c_out)
            c_in = c_out


def _block_stride(stage: int, block: int) -> int:
    return 2 if (block == 0 and stage > 0) else 1


@functools.partial(jax.jit, static_argnames="cfg")
def init(key: jax.Array, cfg: VisionConfig) -> Params:
    """Random init as torchvision: Kaiming normal (fan_out) convs, BN gamma 1 / beta 0."""
    c0 = cfg.resnet_stem_width
    blocks = list(_blocks(cfg))
    specs = [(7, 7, 3, c0)]
    for _s, _b, c_in, c_out, _stride, down in blocks:
        specs += [(3, 3, c_in, c_out), (3, 3, c_out, c_out)] + (
            [(1, 1, c_in, c_out)] if down else []
        )
    ws = iter(conv.conv2d_init_many(key, specs))  # one normal draw (fast to compile)
    params: Params = {
        "stem": {"conv": {"kernel": next(ws)}, "bn": conv.batch_norm_init(c0)},
        "stages": [[] for _ in cfg.resnet_depths],
    }
    for s, _b, _c_in, c_out, _stride, down in blocks:
        blk = {
            "conv1": {"kernel": next(ws)},
            "bn1": conv.batch_norm_init(c_out),
            "conv2": {"kernel": next(ws)},
            "bn2": conv.batch_norm_init(c_out),
        }
        if down:
            blk["down_conv"] = {"kernel": next(ws)}
            blk["down_bn"] = conv.batch_norm_init(c_out)
        params["stages"][s].append(blk)
    return params


def preprocess(
    rgb: jax.Array,  # [H, W, 3] uint8
    mean: tuple[float, ...] = IMAGENET_MEAN,
    std: tuple[float, ...] = IMAGENET_STD,
    out_hw: tuple[int, int] | None = None,
) -> jax.Array:  # [H, W, 3] (or [*out_hw, 3]) float32
    """uint8 RGB -> (rgb/255 - mean) / std, optionally bilinearly resized to ``out_hw``
    (torch ``interpolate(..., align_corners=False)`` semantics, no antialias)."""
    rgb = jnp.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb.dtype != jnp.uint8:
        raise ValueError(
            f"resnet.preprocess: expected rgb of shape [H, W, 3] and dtype uint8, "
            f"got shape {tuple(rgb.shape)} dtype {rgb.dtype}"
        )
    x = rgb.astype(jnp.float32) / 255.0  # [H, W, 3]
    x = (x - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)
    if out_hw is not None:
        x = conv.resize_bilinear(x, out_hw)
    return x


def _check_input(params: Params, x: jax.Array, cfg: VisionConfig | None) -> None:
    c_in = params["stem"]["conv"]["kernel"].shape[2]
    if cfg is not None:
        expect = f"[{cfg.image_height}, {cfg.image_width}, {c_in}]"
        ok_hw = x.ndim == 3 and tuple(x.shape[:2]) == (cfg.image_height, cfg.image_width)
    else:
        expect = f"[H, W, {c_in}]"
        ok_hw = x.ndim == 3
    if not ok_hw or x.shape[-1] != c_in or not jnp.issubdtype(x.dtype, jnp.floating):
        raise ValueError(
            f"resnet.apply: expected one preprocessed image of shape {expect} and a float dtype "
            f"(vmap for batches; resnet.preprocess turns uint8 RGB into it), got shape "
            f"{tuple(x.shape)} dtype {x.dtype}"
        )


def apply_feature_map(
    params: Params,
    x: jax.Array,  # [H, W, 3] float, ImageNet-normalised
    cfg: VisionConfig | None = None,
    *,
    batch_stats: bool = False,
    axis_name: str | None = None,
) -> jax.Array:  # [ceil(H/32), ceil(W/32), C] last stage's feature map
    """The last stage's feature map (before pooling); see :func:`apply`."""
    _check_input(params, x, cfg)
    eps = cfg.bn_eps if cfg is not None else 1e-5

    def conv_bn(conv_p: Params, bn_p: Params, h: jax.Array, stride: int, padding: int) -> jax.Array:
        if batch_stats:
            y = conv.conv2d(conv_p, h, stride=stride, padding=padding)
            return conv.batch_norm_train(bn_p, y, eps=eps, axis_name=axis_name)[0]
        # inference-mode BN folded into the conv's kernel and bias (one pass fewer)
        return conv.conv2d_batch_norm(conv_p, bn_p, h, stride=stride, padding=padding, eps=eps)

    relu = jax.nn.relu
    h = relu(conv_bn(params["stem"]["conv"], params["stem"]["bn"], x, 2, 3))  # [H/2, W/2, C0]
    h = conv.max_pool(h, window=3, stride=2, padding=1)  # [H/4, W/4, C0]
    for s, stage in enumerate(params["stages"]):
        for b, blk in enumerate(stage):
            stride = _block_stride(s, b)
            y = relu(conv_bn(blk["conv1"], blk["bn1"], h, stride, 1))  # [h', w', Co]
            y = conv_bn(blk["conv2"], blk["bn2"], y, 1, 1)  # [h', w', Co]
            if "down_conv" in blk:
                h = conv_bn(blk["down_conv"], blk["down_bn"], h, stride, 0)  # [h', w', Co]
            h = relu(y + h)  # [h', w', Co]
    return h


def apply(
    params: Params,
    x: jax.Array,  # [H, W, 3] float, ImageNet-normalised (see preprocess)
    cfg: VisionConfig | None = None,
    *,
    batch_stats: bool = False,
    axis_name: str | None = None,
) -> jax.Array:  # [C] pooled feature, C = cfg.rgb_dim (512 for ResNet-18)
    """One image -> its globally average-pooled last-stage feature.

    ``cfg`` (optional) pins the expected input size and BN eps; without it any [H, W, 3] float
    image is accepted and eps is 1e-5. ``batch_stats=True`` normalises with the batch's own
    statistics (training-mode BN); under ``vmap`` pass ``axis_name`` to pool them over the batch.
    Running statistics are not updated here (see ``conv.batch_norm_update``).
    """
    fmap = apply_feature_map(params, x, cfg, batch_stats=batch_stats, axis_name=axis_name)
    return conv.global_avg_pool(fmap)  # [C]


# ---------------------------------------------------------------------------------------------
# Weight import
# ---------------------------------------------------------------------------------------------

_BN_FIELDS = (
    ("scale", "weight"),
    ("bias", "bias"),
    ("mean", "running_mean"),
    ("var", "running_var"),
)


def _tv_names(s: int, b: int) -> dict[str, str]:
    p = f"layer{s + 1}.{b}."
    return {
        "conv1": p + "conv1.weight",
        "bn1": p + "bn1.",
        "conv2": p + "conv2.weight",
        "bn2": p + "bn2.",
        "down_conv": p + "downsample.0.weight",
        "down_bn": p + "downsample.1.",
    }


def _hf_names(s: int, b: int) -> dict[str, str]:
    p = f"encoder.stages.{s}.layers.{b}."
    return {
        "conv1": p + "layer.0.convolution.weight",
        "bn1": p + "layer.0.normalization.",
        "conv2": p + "layer.1.convolution.weight",
        "bn2": p + "layer.1.normalization.",
        "down_conv": p + "shortcut.convolution.weight",
        "down_bn": p + "shortcut.normalization.",
    }


_LAYOUTS: dict[str, dict[str, Any]] = {
    "torchvision": {
        "stem_conv": "conv1.weight",
        "stem_bn": "bn1.",
        "block": _tv_names,
        "ignore": ("fc.",),
        "strip": ("module.",),
    },
    "hf": {
        "stem_conv": "embedder.embedder.convolution.weight",
        "stem_bn": "embedder.embedder.normalization.",
        "block": _hf_names,
        "ignore": ("classifier.",),
        "strip": ("resnet.",),
    },
}


def _import(sd: Mapping[str, Any], cfg: VisionConfig | None, layout: str) -> Params:
    cfg = cfg if cfg is not None else VisionConfig()
    lay = _LAYOUTS[layout]
    # Strip a known wrapper prefix (``resnet.`` of ResNetForImageClassification, DataParallel's
    # ``module.``) when every key carries it.
    for pre in lay["strip"]:
        if sd and all(k.startswith(pre) or k.startswith(lay["ignore"]) for k in sd):
            sd = {(k[len(pre) :] if k.startswith(pre) else k): v for k, v in sd.items()}
    used: set[str] = set()

    def take(key: str, torch_shape: tuple[int, ...]) -> np.ndarray:
        if key not in sd:
            raise ValueError(
                f"resnet {layout} state dict: missing key {key!r} (expected shape {torch_shape})"
            )
        try:
            a = np.asarray(sd[key])
        except Exception as e:  # e.g. a torch tensor that requires grad
            raise ValueError(f"resnet {layout} state dict: key {key!r}: not an array ({e})") from e
        if tuple(a.shape) != torch_shape:
            raise ValueError(
                f"resnet {layout} state dict: key {key!r} has shape {tuple(a.shape)}, "
                f"expected {torch_shape}"
            )
        used.add(key)
        return a.astype(np.float32)

    def conv_w(key: str, c_out: int, c_in: int, k: int) -> dict[str, jax.Array]:
        w = take(key, (c_out, c_in, k, k))  # [Co, Ci, kh, kw] OIHW
        return {"kernel": jnp.asarray(w.transpose(2, 3, 1, 0))}  # [kh, kw, Ci, Co] HWIO

    def bn_p(prefix: str, c: int) -> dict[str, jax.Array]:
        return {ours: jnp.asarray(take(prefix + theirs, (c,))) for ours, theirs in _BN_FIELDS}

    c0 = cfg.resnet_stem_width
    params: Params = {
        "stem": {"conv": conv_w(lay["stem_conv"], c0, 3, 7), "bn": bn_p(lay["stem_bn"], c0)},
        "stages": [[] for _ in cfg.resnet_depths],
    }
    for s, b, c_in, c_out, _stride, down in _blocks(cfg):
        n: dict[str, str] = lay["block"](s, b)
        blk = {
            "conv1": conv_w(n["conv1"], c_out, c_in, 3),
            "bn1": bn_p(n["bn1"], c_out),
            "conv2": conv_w(n["conv2"], c_out, c_out, 3),
            "bn2": bn_p(n["bn2"], c_out),
        }
        if down:
            blk["down_conv"] = conv_w(n["down_conv"], c_out, c_in, 1)
            blk["down_bn"] = bn_p(n["down_bn"], c_out)
        params["stages"][s].append(blk)
    unexpected = sorted(
        k
        for k in sd
        if k not in used
        and not k.endswith("num_batches_tracked")
        and not k.startswith(lay["ignore"])
    )
    if unexpected:
        more = f" (and {len(unexpected) - 8} more)" if len(unexpected) > 8 else ""
        raise ValueError(
            f"resnet {layout} state dict: unexpected keys {unexpected[:8]}{more}; "
            f"the config expects depths {cfg.resnet_depths} and widths {cfg.resnet_widths}"
        )
    return params


def from_torchvision_state_dict(
    sd: Mapping[str, np.ndarray], cfg: VisionConfig | None = None
) -> Params:
    """Params from a torchvision ``resnet18().state_dict()`` (arrays; ``fc.*`` is ignored)."""
    return _import(sd, cfg, "torchvision")


def from_hf_resnet_state_dict(
    sd: Mapping[str, np.ndarray], cfg: VisionConfig | None = None
) -> Params:
    """Params from a transformers ``ResNetModel`` (or ``ResNetForImageClassification``, whose
    ``resnet.`` prefix is stripped and ``classifier.*`` ignored) state dict."""
    return _import(sd, cfg, "hf")


def detect_layout(keys: Any) -> str:
    """Return "torchvision" or "hf" from a state dict's key names."""
    keys = list(keys)
    if any(k.endswith("embedder.embedder.convolution.weight") for k in keys):
        return "hf"
    if any(k in ("conv1.weight", "module.conv1.weight") for k in keys):
        return "torchvision"
    raise ValueError(
        "resnet state dict: cannot tell the layout: expected a key 'conv1.weight' (torchvision) "
        "or 'embedder.embedder.convolution.weight' (transformers ResNetModel)"
    )


def load_safetensors(path: str, cfg: VisionConfig | None = None, layout: str = "auto") -> Params:
    """Params from a ``.safetensors`` file in torchvision or transformers layout.

    ``layout``: "auto" (from the key names), "torchvision" or "hf".
    """
    from safetensors.numpy import load_file

    if layout not in ("auto", "torchvision", "hf"):
        raise ValueError(f"layout={layout!r}: must be one of ['auto', 'torchvision', 'hf']")
    try:
        sd = load_file(path)
    except Exception as e:
        raise ValueError(f"resnet.load_safetensors: cannot read {path!r}: {e}") from e
    if layout == "auto":
        layout = detect_layout(sd)
    importer: Callable[..., Params] = (
        from_hf_resnet_state_dict if layout == "hf" else from_torchvision_state_dict
    )
    return importer(sd, cfg)
