"""Convolution primitives: conv2d, batch norm, group norm, pooling, dense, bilinear resize.

Layout: activations NHWC, written for one image ``[H, W, C]``; every function also accepts
extra leading batch axes (``[..., H, W, C]``) and works under ``jax.vmap``. Kernels are HWIO
``[kh, kw, C_in, C_out]`` (a torch ``Conv2d`` weight ``[C_out, C_in, kh, kw]`` becomes
``w.transpose(2, 3, 1, 0)``). Params are plain dicts of ``jnp`` arrays, named as in
``vln_jax.model.nn``: conv / dense ``{"kernel", "bias"}``; BatchNorm ``{"scale", "bias", "mean",
"var"}``; GroupNorm ``{"scale", "bias"}``.

Semantics follow PyTorch exactly: symmetric integer padding, ``floor`` output sizes, max pool
padded with ``-inf``, BatchNorm / GroupNorm with biased variance and ``eps`` inside the sqrt,
bilinear resize as ``F.interpolate(mode="bilinear", align_corners=False, antialias=False)``.

Mixed precision (as ``nn``): conv2d and dense cast their operands to the kernel's dtype and
return float32 (bf16 kernels from ``nn.cast_matrices`` -> bf16 convs, float32 norms).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

Params = dict[str, jax.Array]


def _pair(v: int | tuple[int, int], name: str) -> tuple[int, int]:
    if isinstance(v, int) and not isinstance(v, bool):
        return (v, v)
    if isinstance(v, tuple) and len(v) == 2 and all(isinstance(e, int) for e in v):
        return v
    raise ValueError(f"{name}={v!r}: must be an int or a pair of ints")


# ---------------------------------------------------------------------------------------------
# conv2d
# ---------------------------------------------------------------------------------------------


def conv2d_init(
    key: jax.Array, kh: int, kw: int, c_in: int, c_out: int, *, bias: bool = False
) -> Params:
    """Kaiming normal, fan_out, ReLU gain (torchvision's ResNet init); bias zeros."""
    std = math.sqrt(2.0 / (c_out * kh * kw))
    p = {
        "kernel": std * jax.random.normal(key, (kh, kw, c_in, c_out), jnp.float32)
    }  # [kh,kw,Ci,Co]
    if bias:
        p["bias"] = jnp.zeros((c_out,), jnp.float32)  # [Co]
    return p


def conv2d_init_many(key: jax.Array, specs: list[tuple[int, int, int, int]]) -> list[jax.Array]:
    """Kaiming normal (fan_out) kernels for many convs from ONE normal draw.

    ``specs``: (kh, kw, C_in, C_out) per conv; returns the HWIO kernels. Use this instead of
    one :func:`conv2d_init` per layer inside jitted code: XLA:CPU compiles each separate
    ``jax.random.normal`` (threefry) very slowly (40 draws took over a minute to compile).
    """
    sizes = [kh * kw * ci * co for kh, kw, ci, co in specs]
    z = jax.random.normal(key, (sum(sizes),), jnp.float32)  # [sum sizes]
    out, off = [], 0
    for (kh, kw, ci, co), n in zip(specs, sizes, strict=True):
        std = math.sqrt(2.0 / (co * kh * kw))
        out.append(std * z[off : off + n].reshape(kh, kw, ci, co))  # [kh, kw, Ci, Co]
        off += n
    return out


def conv2d(
    params: Params,
    x: jax.Array,  # [..., H, W, C_in]
    *,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    dilation: int | tuple[int, int] = 1,
) -> jax.Array:  # [..., H_out, W_out, C_out]
    """``torch.nn.Conv2d`` with symmetric zero padding; H_out = floor((H+2p-d(k-1)-1)/s)+1."""
    w = params["kernel"]  # [kh, kw, C_in, C_out]
    if x.ndim < 3:
        raise ValueError(f"conv2d: x must be [..., H, W, C_in], got shape {x.shape}")
    if x.shape[-1] != w.shape[2]:
        raise ValueError(
            f"conv2d: x has {x.shape[-1]} channels, kernel {w.shape} expects C_in={w.shape[2]}"
        )
    sh, sw = _pair(stride, "stride")
    ph, pw = _pair(padding, "padding")
    dh, dw = _pair(dilation, "dilation")
    lead = x.shape[:-3]
    x4 = x.reshape((-1,) + x.shape[-3:])  # [N, H, W, C_in]
    y = lax.conv_general_dilated(
        x4.astype(w.dtype),
        w,
        window_strides=(sh, sw),
        padding=((ph, ph), (pw, pw)),
        rhs_dilation=(dh, dw),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
        preferred_element_type=jnp.promote_types(w.dtype, jnp.float32),
    )  # [N, H_out, W_out, C_out] float32 (or wider)
    if "bias" in params:
        y = y + params["bias"].astype(y.dtype)
    return y.reshape(lead + y.shape[1:])


# ---------------------------------------------------------------------------------------------
# Normalisation
# ---------------------------------------------------------------------------------------------


def batch_norm_init(c: int) -> Params:
    return {
        "scale": jnp.ones((c,), jnp.float32),  # [C] gamma
        "bias": jnp.zeros((c,), jnp.float32),  # [C] beta
        "mean": jnp.zeros((c,), jnp.float32),  # [C] running mean
        "var": jnp.ones((c,), jnp.float32),  # [C] running (unbiased) variance
    }


def batch_norm(params: Params, x: jax.Array, *, eps: float = 1e-5) -> jax.Array:
    """Inference-mode BatchNorm with running statistics. x: [..., C] -> [..., C].

    The running ``mean`` / ``var`` are buffers, not trainable: gradients are stopped here, so an
    optimiser leaves them alone (only ``scale`` / ``bias`` train).
    """
    mean = lax.stop_gradient(params["mean"])  # [C]
    var = lax.stop_gradient(params["var"])  # [C]
    inv = params["scale"] * lax.rsqrt(var + eps)  # [C]
    return (x - mean) * inv.astype(x.dtype) + params["bias"].astype(x.dtype)


def conv2d_batch_norm(
    conv_params: Params,
    bn_params: Params,
    x: jax.Array,  # [..., H, W, C_in]
    *,
    stride: int | tuple[int, int] = 1,
    padding: int | tuple[int, int] = 0,
    eps: float = 1e-5,
) -> jax.Array:  # [..., H_out, W_out, C_out] float32
    """``batch_norm(bn, conv2d(conv, x))`` with the inference-mode BatchNorm folded into the conv:
    kernel * s and bias - mean * s, s = scale / sqrt(var + eps) per output channel.

    The same function (up to rounding), but one pass fewer over the activation: the affine rides
    on the conv's bias (which XLA can fuse into the conv, with a following ReLU), and the backward
    takes gamma / beta's gradients from the conv's kernel / bias gradients instead of another
    reduction over the activation. Running statistics get no gradient, as in ``batch_norm``.
    """
    k = conv_params["kernel"]  # [kh, kw, C_in, C_out]
    mean = lax.stop_gradient(bn_params["mean"])  # [C_out]
    inv = bn_params["scale"] * lax.rsqrt(lax.stop_gradient(bn_params["var"]) + eps)  # [C_out]
    bias = bn_params["bias"] - mean * inv  # [C_out]
    if "bias" in conv_params:
        bias = bias + conv_params["bias"] * inv
    folded = {"kernel": (k.astype(jnp.float32) * inv).astype(k.dtype), "bias": bias}
    return conv2d(folded, x, stride=stride, padding=padding)


def batch_norm_train(
    params: Params,
    x: jax.Array,  # [..., H, W, C]
    *,
    eps: float = 1e-5,
    axis_name: str | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:  # y [..., H, W, C], mean [C], var [C]
    """Training-mode BatchNorm: normalise with the batch's statistics (biased variance).

    Statistics are taken over every axis but the last. Written for one image under ``vmap``:
    pass the vmapped axis as ``axis_name`` (``jax.vmap(f, axis_name="batch")``) so the mean and
    variance are averaged over the batch too, as torch does over N, H, W. Returns the batch
    mean and biased variance; feed them to :func:`batch_norm_update` for the running stats.
    """
    axes = tuple(range(x.ndim - 1))
    mean = jnp.mean(x, axis=axes)  # [C]
    mean_sq = jnp.mean(jnp.square(x), axis=axes)  # [C]
    if axis_name is not None:
        mean = lax.pmean(mean, axis_name)
        mean_sq = lax.pmean(mean_sq, axis_name)
    var = jnp.maximum(mean_sq - jnp.square(mean), 0.0)  # [C] biased
    y = (x - mean) * (params["scale"] * lax.rsqrt(var + eps)) + params["bias"]
    return y, mean, var


def batch_norm_update(
    params: Params, mean: jax.Array, var: jax.Array, count: int, *, momentum: float = 0.1
) -> Params:
    """Torch's running-stat update: r = (1-m) r + m * stat, variance unbiased by n/(n-1).

    ``count`` is the number of values each channel's statistics were taken over (N*H*W).
    """
    unbiased = var * (count / max(count - 1, 1))  # [C]
    return {
        **params,
        "mean": (1.0 - momentum) * params["mean"] + momentum * mean,
        "var": (1.0 - momentum) * params["var"] + momentum * unbiased,
    }


def group_norm_init(c: int) -> Params:
    return {"scale": jnp.ones((c,), jnp.float32), "bias": jnp.zeros((c,), jnp.float32)}  # [C]


def group_norm(
    params: Params | None,
    x: jax.Array,  # [..., H, W, C]
    *,
    groups: int,
    eps: float = 1e-5,
) -> jax.Array:  # [..., H, W, C]
    """``torch.nn.GroupNorm(groups, C)``: per image, statistics over (H, W, C/groups).

    ``params`` holds the affine ``scale`` / ``bias`` [C]; ``None`` for no affine.
    """
    c = x.shape[-1]
    if x.ndim < 3 or c % groups:
        raise ValueError(
            f"group_norm: x [..., H, W, C] with C divisible by {groups}, got {x.shape}"
        )
    xg = x.reshape(x.shape[:-1] + (groups, c // groups))  # [..., H, W, G, C/G]
    axes = (-4, -3, -1)
    mean = jnp.mean(xg, axis=axes, keepdims=True)  # [..., 1, 1, G, 1]
    var = jnp.mean(jnp.square(xg - mean), axis=axes, keepdims=True)  # [..., 1, 1, G, 1]
    y = ((xg - mean) * lax.rsqrt(var + eps)).reshape(x.shape)  # [..., H, W, C]
    if params is not None:
        y = y * params["scale"].astype(y.dtype) + params["bias"].astype(y.dtype)
    return y


# ---------------------------------------------------------------------------------------------
# Pooling, dense
# ---------------------------------------------------------------------------------------------


def _max_pool_forward(x: jax.Array, window: int, stride: int, padding: int) -> jax.Array:
    lead = x.ndim - 3
    dims = (1,) * lead + (window, window, 1)
    strides = (1,) * lead + (stride, stride, 1)
    pads = ((0, 0),) * lead + ((padding, padding), (padding, padding), (0, 0))
    return lax.reduce_window(x, -jnp.inf, lax.max, dims, strides, pads)


def _window_taps(
    x: jax.Array, window: int, stride: int, padding: int, out_hw: tuple[int, int]
) -> Iterator[tuple[int, int, jax.Array]]:
    """(i, j, tap): tap [..., H_out, W_out, C] = the -inf padded x at (i + stride*oh, j + stride*ow),
    in torch's scan order (window row, then column)."""
    lead = x.ndim - 3
    xp = jnp.pad(x, ((0, 0),) * lead + ((padding, padding), (padding, padding), (0, 0)),
                 constant_values=-jnp.inf)  # [..., H+2p, W+2p, C]
    ho, wo = out_hw
    for i in range(window):
        for j in range(window):
            start = (0,) * lead + (i, j, 0)
            limit = xp.shape[:lead] + (i + (ho - 1) * stride + 1, j + (wo - 1) * stride + 1, xp.shape[-1])
            yield i, j, lax.slice(xp, start, limit, (1,) * lead + (stride, stride, 1))


@functools.partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def _max_pool(x: jax.Array, window: int, stride: int, padding: int) -> jax.Array:
    return _max_pool_forward(x, window, stride, padding)


def _max_pool_fwd(x, window, stride, padding):  # noqa: ANN001, ANN202
    y = _max_pool_forward(x, window, stride, padding)
    return y, (x, y)


def _max_pool_bwd(window, stride, padding, res, g):  # noqa: ANN001, ANN202
    """The gradient goes to the first maximum of each window in scan order, as torch's
    ``max_pool2d`` backward (its saved indices) does. Written as window*window masked, strided
    pads of ``g`` that XLA fuses into one pass over dx: the default ``reduce_window`` gradient is
    a ``select_and_scatter``, a scatter with atomics on GPU."""
    x, y = res  # x [..., H, W, C], y [..., H_out, W_out, C]
    lead = x.ndim - 3
    ho, wo = y.shape[-3], y.shape[-2]
    hp, wp = x.shape[-3] + 2 * padding, x.shape[-2] + 2 * padding
    taken = jnp.zeros(y.shape, bool)  # [..., H_out, W_out, C] a window's max already credited
    dxp = jnp.zeros(x.shape[:-3] + (hp, wp, x.shape[-1]), g.dtype)  # [..., H+2p, W+2p, C]
    for i, j, tap in _window_taps(x, window, stride, padding, (ho, wo)):
        hit = (tap == y) & ~taken  # [..., H_out, W_out, C]
        taken = taken | hit
        gi = jnp.where(hit, g, jnp.zeros((), g.dtype))
        pad = ((0, 0, 0),) * lead + (
            (i, hp - i - (ho - 1) * stride - 1, stride - 1),
            (j, wp - j - (wo - 1) * stride - 1, stride - 1),
            (0, 0, 0),
        )
        dxp = dxp + lax.pad(gi, jnp.zeros((), g.dtype), pad)
    h, w = x.shape[-3], x.shape[-2]
    return (dxp[..., padding : padding + h, padding : padding + w, :],)


_max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


def max_pool(
    x: jax.Array,  # [..., H, W, C]
    *,
    window: int = 3,
    stride: int = 2,
    padding: int = 1,
) -> jax.Array:  # [..., H_out, W_out, C]
    """``torch.nn.MaxPool2d(window, stride, padding)`` (ceil_mode=False): pads with -inf.

    The forward is a ``reduce_window``; the backward credits the first maximum of each window
    (torch's tie rule) through masked strided pads instead of a scatter (see ``_max_pool_bwd``).
    A ``jax.custom_vjp``: reverse mode (``grad`` / ``vjp``) only, no ``jvp`` through it.
    """
    if x.ndim < 3:
        raise ValueError(f"max_pool: x must be [..., H, W, C], got shape {x.shape}")
    return _max_pool(x, window, stride, padding)


def global_avg_pool(x: jax.Array) -> jax.Array:
    """[..., H, W, C] -> [..., C] (``AdaptiveAvgPool2d(1)`` + flatten)."""
    return jnp.mean(x, axis=(-3, -2))


def dense_init(key: jax.Array, d_in: int, d_out: int) -> Params:
    """``torch.nn.Linear``'s default init: U(-1/sqrt(d_in), 1/sqrt(d_in)) for w and b."""
    kw, kb = jax.random.split(key)
    bound = 1.0 / math.sqrt(d_in)
    return {
        "kernel": jax.random.uniform(kw, (d_in, d_out), jnp.float32, -bound, bound),  # [in, out]
        "bias": jax.random.uniform(kb, (d_out,), jnp.float32, -bound, bound),  # [out]
    }


def dense(params: Params, x: jax.Array) -> jax.Array:
    """[..., in] -> [..., out]; torch ``Linear.weight`` [out, in] is stored transposed."""
    k = params["kernel"]  # [in, out]
    acc = jnp.promote_types(k.dtype, jnp.float32)
    y = jnp.matmul(x.astype(k.dtype), k, preferred_element_type=acc)  # [..., out]
    return y + params["bias"].astype(acc)


# ---------------------------------------------------------------------------------------------
# Bilinear resize
# ---------------------------------------------------------------------------------------------


def bilinear_matrix(n_in: int, n_out: int) -> np.ndarray:
    """[n_out, n_in] interpolation weights of torch's bilinear, align_corners=False.

    Half-pixel centres: src = (dst + 0.5) * n_in / n_out - 0.5, clamped below at 0; the two
    neighbours floor(src) and min(floor(src) + 1, n_in - 1) get weights 1 - frac and frac. No
    antialiasing when downsampling (torch's default ``antialias=False``).
    """
    # float32 arithmetic as torch's CPU kernel (opmath float for float inputs), whose
    # ``scale * (dst + 0.5) - 0.5`` compiles to one fused multiply-add: the float64 product of
    # two float32 values is exact, so rounding once to float32 reproduces the FMA bit for bit.
    f32 = np.float32
    scale = f32(n_in) / f32(n_out)
    dst = np.arange(n_out, dtype=f32) + f32(0.5)  # [n_out]
    src = (np.float64(scale) * dst.astype(np.float64) - 0.5).astype(f32)  # [n_out]
    src = np.maximum(src, f32(0.0))
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)  # [n_out]
    i1 = np.minimum(i0 + 1, n_in - 1)  # [n_out]
    frac = np.clip(src - i0.astype(f32), f32(0.0), f32(1.0)).astype(np.float64)  # [n_out]
    m = np.zeros((n_out, n_in), np.float64)
    rows = np.arange(n_out)
    np.add.at(m, (rows, i0), 1.0 - frac)
    np.add.at(m, (rows, i1), frac)
    return m.astype(np.float32)


def resize_bilinear(x: jax.Array, out_hw: tuple[int, int]) -> jax.Array:
    """[H, W, ...] -> [h, w, ...]; equals ``F.interpolate(mode="bilinear", align_corners=False)``.

    Separable: two small static weight matrices (shapes are static), applied with einsum.
    """
    if x.ndim < 2:
        raise ValueError(f"resize_bilinear: x must be [H, W, ...], got shape {x.shape}")
    h, w = out_hw
    if h < 1 or w < 1:
        raise ValueError(f"resize_bilinear: out_hw={out_hw!r}: must be positive")
    if (h, w) == tuple(x.shape[:2]):
        return x
    ry = jnp.asarray(bilinear_matrix(x.shape[0], h), x.dtype)  # [h, H]
    rx = jnp.asarray(bilinear_matrix(x.shape[1], w), x.dtype)  # [w, W]
    hp = lax.Precision.HIGHEST
    y = jnp.einsum("hH,HW...->hW...", ry, x, precision=hp)  # [h, W, ...]
    return jnp.einsum("wW,hW...->hw...", rx, y, precision=hp)  # [h, w, ...]
