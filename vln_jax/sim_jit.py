"""``sim_jit``: ``jax.jit`` for simulation programs (MJX physics, the ray-cast renderer).

On the CPU backend XLA's fusion emitters (its default) compile these programs 5-30% slower than
its legacy loop emitters, with bit-identical results (measured on nav steps, the renderer and the
generator rollout; NOTES.md, sessions 11-12), while the navigator's dense programs compile
slower with the legacy ones. So the simulation programs ask for the legacy emitters through
per-program compile options, on CPU only; on GPU ``sim_jit`` is plain ``jax.jit``.

The backend is looked up at the first call, not at import (importing vln_jax must not start
JAX's backends). ``VLN_SIM_JIT_LEGACY_EMITTERS=0`` turns the option off (for A/B timing);
``VLN_SIM_JIT_OPT_LEVEL=N`` adds ``xla_backend_optimization_level=N`` (CPU only, for A/B timing).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable
from typing import Any

import jax
from jax._src import core as _core  # trace_state_clean has no public equivalent

CPU_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def compiler_options() -> dict[str, Any] | None:
    """The compile options of a simulation program on the current default backend."""
    if os.environ.get("VLN_SIM_JIT_LEGACY_EMITTERS", "1") == "0" or jax.default_backend() != "cpu":
        return None
    options = dict(CPU_COMPILER_OPTIONS)
    level = os.environ.get("VLN_SIM_JIT_OPT_LEVEL")
    if level is not None:
        if level.strip() not in ("0", "1", "2", "3"):
            raise ValueError(f"VLN_SIM_JIT_OPT_LEVEL={level!r}: expected an XLA optimisation level 0-3")
        options["xla_backend_optimization_level"] = int(level)
    return options


def _under_trace(args: tuple, kwargs: dict) -> bool:
    """True inside a jit / vmap / grad trace (where JAX refuses compile options on a nested jit)."""
    clean = getattr(_core, "trace_state_clean", None)  # private: fall back to the arguments
    if clean is not None:
        return not clean()
    return any(isinstance(x, jax.core.Tracer) for x in jax.tree.leaves((args, kwargs)))


class _SimJit:
    """A ``jax.jit`` made at the first use, with ``compiler_options()`` of that moment; called
    inside another trace it is a plain nested ``jax.jit`` (the outer program's options rule)."""

    def __init__(self, fun: Callable, jit_kwargs: dict[str, Any]) -> None:
        self._fun, self._jit_kwargs, self._jitted, self._nested = fun, jit_kwargs, None, None
        functools.update_wrapper(self, fun)

    def _get(self) -> Callable:
        if self._jitted is None:
            options = compiler_options()
            self._jitted = jax.jit(self._fun, compiler_options=options, **self._jit_kwargs)
            # without options (GPU) one jit serves both, so a nested call shares its trace cache
            self._nested = self._jitted if options is None else jax.jit(self._fun, **self._jit_kwargs)
        return self._jitted

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        top = self._get()
        return self._nested(*args, **kwargs) if _under_trace(args, kwargs) else top(*args, **kwargs)

    def __getattr__(self, name: str) -> Any:  # .lower, .trace, .eval_shape, ...
        if name.startswith("__"):
            raise AttributeError(name)
        return getattr(self._get(), name)


def sim_jit(fun: Callable | None = None, **jit_kwargs: Any) -> Any:
    """``jax.jit(fun, **jit_kwargs)`` with the simulation compile options; also a decorator factory
    (``@sim_jit`` or ``@functools.partial(sim_jit, static_argnames=...)``)."""
    if fun is None:
        return functools.partial(sim_jit, **jit_kwargs)
    return _SimJit(fun, jit_kwargs)
