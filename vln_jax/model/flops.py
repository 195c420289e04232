"""Analytic FLOP counts of the navigator (count before you measure, DESIGN.md).

Only matmuls and convolutions are counted, at 2 FLOPs per multiply-add; norms, activations,
softmax and the optimiser are left out (a few percent at the paper sizes). The counts follow
what :mod:`vln_jax.model.navigator` computes: the language keys / values of every LXRT
cross-attention are projected once per episode (``lxrt.language_kv``, counted in ``fusion``),
not at every step.

Per episode of T steps (B episodes per batch multiply everything by B):

- ``language``: BERT once over the L = ``max_len`` padded tokens (padding is computed too).
- ``resnet`` / ``depth``: T frames each.
- ``fusion``: T x (visual projection + LXRT layers + pooler + head).

Training is counted as 3 x forward (the backward pass costs about twice the forward).
"""

from __future__ import annotations

from vln_jax.model.vision_config import VisionConfig


def conv_out(n: int, k: int, stride: int, pad: int) -> int:
    """Output length of a conv / pool along one axis (torch's floor formula)."""
    return (n + 2 * pad - k) // stride + 1


def conv_flops(h_out: int, w_out: int, k: int, c_in: int, c_out: int) -> int:
    return 2 * h_out * w_out * k * k * c_in * c_out


def resnet_flops(vc: VisionConfig) -> int:
    """One image through the ResNet (stem, basic blocks, 1x1 shortcuts)."""
    h = conv_out(vc.image_height, 7, 2, 3)
    w = conv_out(vc.image_width, 7, 2, 3)
    total = conv_flops(h, w, 7, 3, vc.resnet_stem_width)
    h, w = conv_out(h, 3, 2, 1), conv_out(w, 3, 2, 1)  # max pool
    c_in = vc.resnet_stem_width
    for s, (depth, c_out) in enumerate(zip(vc.resnet_depths, vc.resnet_widths, strict=True)):
        for b in range(depth):
            stride = 2 if (b == 0 and s > 0) else 1
            ho, wo = conv_out(h, 3, stride, 1), conv_out(w, 3, stride, 1)
            total += conv_flops(ho, wo, 3, c_in, c_out) + conv_flops(ho, wo, 3, c_out, c_out)
            if stride != 1 or c_in != c_out:
                total += conv_flops(ho, wo, 1, c_in, c_out)
            h, w, c_in = ho, wo, c_out
    return total


def depth_flops(vc: VisionConfig) -> int:
    """One depth image through the stride-2 convs and the final linear layer."""
    h, w, c_in, total = vc.depth_height, vc.depth_width, 1, 0
    for c_out in vc.depth_channels:
        h, w = conv_out(h, 3, 2, 1), conv_out(w, 3, 2, 1)
        total += conv_flops(h, w, 3, c_in, c_out)
        c_in = c_out
    return total + 2 * c_in * vc.depth_out


def attention_flops(lq: int, lk: int, d: int, inner: int | None = None) -> int:
    """Q/K/V/O projections (d -> inner -> d) and the two score / context matmuls."""
    inner = d if inner is None else inner
    proj = 2 * lq * d * inner + 2 * 2 * lk * d * inner + 2 * lq * inner * d
    return proj + 2 * 2 * lq * lk * inner


def bert_flops(length: int, hidden: int, intermediate: int, layers: int) -> int:
    per_layer = attention_flops(length, length, hidden) + 2 * 2 * length * hidden * intermediate
    return layers * per_layer


def lxrt_step_flops(length: int, hidden: int, intermediate: int, layers: int) -> int:
    """One step: [state; visual] (2 tokens) cross-attend to L language tokens (their keys /
    values already projected, :func:`lxrt_language_kv_flops`), self-attend, FFN."""
    per_layer = (
        attention_flops(2, length, hidden) - 2 * 2 * length * hidden * hidden
        + attention_flops(2, 2, hidden)
        + 2 * 2 * 2 * hidden * intermediate
    )
    return layers * per_layer


def lxrt_language_kv_flops(length: int, hidden: int, layers: int) -> int:
    """Once per episode: every LXRT layer's cross-attention key and value projections of the L
    language tokens."""
    return layers * 2 * 2 * length * hidden * hidden


def navigator_flops(cfg, steps: int) -> dict[str, int]:
    """Forward FLOPs of one episode of ``steps`` steps, by component, plus ``forward`` (the sum)
    and ``train`` (3 x forward). ``cfg`` is a :class:`vln_jax.model.navigator.NavigatorConfig`."""
    lc, vc = cfg.language, cfg.vision
    h = lc.hidden_size
    fusion_step = (
        2 * (vc.rgb_dim + vc.depth_dim) * h  # visual projection
        + lxrt_step_flops(lc.max_len, h, lc.intermediate_size, cfg.lxrt_layers)
        + 2 * h * h  # pooler
        + 2 * h * cfg.num_actions  # action head
    )
    out = {
        "language": bert_flops(lc.max_len, h, lc.intermediate_size, lc.num_layers),
        "resnet": steps * resnet_flops(vc),
        "depth": steps * depth_flops(vc),
        "fusion": steps * fusion_step + lxrt_language_kv_flops(lc.max_len, h, cfg.lxrt_layers),
    }
    out["forward"] = sum(out.values())
    out["train"] = 3 * out["forward"]
    return out


def jaxpr_flops(fn, *args) -> int:  # noqa: ANN001
    """Matmul + convolution FLOPs of ``fn(*args)`` counted from its jaxpr, an independent check of
    the analytic counts above: ``dot_general`` 2 x (output size) x (contracted size),
    ``conv_general_dilated`` 2 x (output size) x (kernel window) x (input features per group),
    padded taps included as the analytic counts include them; ``scan`` bodies times their
    length (XLA's own ``cost_analysis`` counts a loop body once), ``cond`` its costliest
    branch; a ``while`` body counted once (its trip count is not static)."""
    import jax
    import numpy as np

    def count(jaxpr) -> int:  # noqa: ANN001
        total = 0
        for eqn in jaxpr.eqns:
            name = eqn.primitive.name
            if name == "dot_general":
                (lhs_contract, _), _ = eqn.params["dimension_numbers"]
                lhs = eqn.invars[0].aval.shape
                k = int(np.prod([lhs[d] for d in lhs_contract], dtype=np.int64))
                total += 2 * int(np.prod(eqn.outvars[0].aval.shape, dtype=np.int64)) * k
            elif name == "conv_general_dilated":
                dn = eqn.params["dimension_numbers"]
                rhs = eqn.invars[1].aval.shape  # kernel
                window = int(np.prod([rhs[d] for d in dn.rhs_spec[2:]], dtype=np.int64))
                cin_per_group = rhs[dn.rhs_spec[1]]
                total += 2 * int(np.prod(eqn.outvars[0].aval.shape, dtype=np.int64)) * window * cin_per_group
            elif name == "scan":
                total += eqn.params["length"] * count(eqn.params["jaxpr"].jaxpr)
            elif name == "cond":
                total += max(count(b.jaxpr) for b in eqn.params["branches"])
            else:
                for v in eqn.params.values():  # pjit, custom_jvp / vjp, remat, while: their sub-jaxprs
                    for sub in (v if isinstance(v, (tuple, list)) else (v,)):
                        inner = getattr(sub, "jaxpr", sub)
                        if hasattr(inner, "eqns"):
                            total += count(inner)
        return total

    return count(jax.make_jaxpr(fn)(*args).jaxpr)
