"""Which memory layout XLA gives the navigator's convolutions, and how many layout copies it adds.

    python -m bench.conv_layout_probe [--batch 4] [--steps 2] [--precision tf32]

Compiles the vision part's forward + backward (``bench.navigator_parts``'s ``vision`` program,
paper preset) at a small batch and counts, in the optimised HLO: the cuDNN convolution calls
with their ``dim_labels`` and output layouts, and the ``transpose`` / ``copy`` ops (layout
changes XLA inserted), at the top level (own kernels) and in all (fused ones included).
Run it with and without ``XLA_FLAGS=--xla_gpu_force_conv_nhwc`` to see whether the default
picks NCHW for float32 (TF32) convolutions (PyTorch's baseline runs channels_last). Prints one
JSON line. Session 24 (H100): the flag changed nothing (the same 701,213-character HLO, 67
convs with output layout {3,2,1,0}); the dim_labels count says which layout that is. Its
transpose / copy counts (660 / 71) also counted JAX's ``metadata={op_name=".../transpose(jvp())
..."}`` strings; only opcodes are counted now.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import re


def entry_computation(hlo: str) -> str:
    """The ENTRY computation's text: its top-level ops (fusions' bodies are other computations)."""
    m = re.search(r"^ENTRY ", hlo, re.M)
    if m is None:
        return ""
    start = m.start()
    end = hlo.find("\n}", start)
    return hlo[start:end if end >= 0 else len(hlo)]


def summarise(hlo: str) -> dict:
    """Counts in optimised HLO text: cuDNN conv calls by target and by ``dim_labels`` (``b01f``
    = NHWC activations, ``bf01`` = NCHW), their output layouts, and the transposes / copies
    that run as their own kernels (top level of ENTRY) against all of them (fused included)."""
    conv_lines = [ln for ln in hlo.splitlines() if "__cudnn$conv" in ln and "custom_call_target" in ln]
    top = entry_computation(hlo)

    def ops(text: str, op: str) -> int:  # instructions whose opcode is op (not metadata op_names)
        return len(re.findall(rf"^\s*(?:ROOT\s+)?%\S+\s*=\s*[^=]*?\s{op}\(", text, re.M))
    return {
        "cudnn_convs": dict(collections.Counter(
            m for ln in conv_lines for m in re.findall(r'custom_call_target="(__cudnn\$conv[A-Za-z]*)"', ln))),
        "conv_dim_labels": dict(collections.Counter(
            m for ln in conv_lines for m in re.findall(r"dim_labels=([0-9a-z_>-]+)", ln))),
        "conv_output_layouts": dict(collections.Counter(
            m for ln in conv_lines for m in re.findall(r"= \(?f32\[[0-9,]+\]\{([0-9,]+)\}", ln))),
        "transposes_top_level": ops(top, "transpose"),
        "copies_top_level": ops(top, "copy"),
        "transposes": ops(hlo, "transpose"),
        "copies": ops(hlo, "copy"),
        "hlo_chars": len(hlo),
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--precision", default="tf32", choices=("fp32", "tf32", "bf16"))
    a = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp

    from bench.navigator import JAX_PRECISION
    from vln_jax.model import navigator

    cfg = navigator.preset("paper")
    vc = cfg.vision
    n = a.batch * a.steps
    k = jax.random.split(jax.random.key(0), 3)
    params = navigator.init(k[0], cfg)
    rgb = jax.random.normal(k[1], (n, vc.image_height, vc.image_width, 3), jnp.float32)  # [N, h, w, 3]
    depth = jax.random.normal(k[2], (n, vc.depth_height, vc.depth_width, 1), jnp.float32)

    def total(p):
        v = navigator.visual_tokens(navigator.compute_params(p, cfg), rgb, depth, cfg)  # [N, H]
        return jnp.sum(v)

    with jax.default_matmul_precision(JAX_PRECISION[a.precision]):
        hlo = jax.jit(jax.grad(total)).lower(params).compile().as_text()
    out = {"xla_flags": os.environ.get("XLA_FLAGS", ""), "precision": a.precision,
           "device": jax.devices()[0].device_kind, **summarise(hlo)}
    print("CONV_LAYOUT " + json.dumps(out))
    return out


if __name__ == "__main__":
    main()
