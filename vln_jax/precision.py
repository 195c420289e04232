"""The matmul / conv precision a part of a program runs at, scoped by name.

JAX resolves ``precision=None`` of every ``dot_general`` / ``conv_general_dilated`` to the
current ``jax.default_matmul_precision`` **when the operation is traced**, so a context entered
inside a jitted function (around the navigator's forward in a closed-loop rollout, say) sets the
precision of just that part: the MJX physics and the renderer around it keep the process
default (float32 "highest" in the runners, see ``experiments/*.py``). On an H100,
"tensorfloat32" runs the navigator's convs and matmuls on TF32 tensor cores (~1.7x the float32
training step rate, NOTES.md session 24), as PyTorch's cuDNN convs do by default.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Callable

from vln_jax.config import ConfigError

MATMUL_PRECISIONS = ("highest", "tensorfloat32", "default")


def check_matmul_precision(name: str | None, field: str = "matmul_precision") -> str | None:
    """``name`` if it is one of :data:`MATMUL_PRECISIONS` or None (the process default); a
    :class:`ConfigError` (a ``ValueError``) naming ``field`` and the accepted values otherwise.
    (This module imports jax only when a scope is made, so runners can read the names at
    argument-parsing time.)"""
    if name is not None and name not in MATMUL_PRECISIONS:
        raise ConfigError(f"{field}={name!r}: accepted values are {list(MATMUL_PRECISIONS)} "
                         f"or None (the process default)")
    return name


def matmul_precision_scope(name: str | None) -> Callable[[], contextlib.AbstractContextManager]:
    """A factory of the context a part runs in: ``jax.default_matmul_precision(name)``, or
    nothing (the process default) for None. Enter it around a jitted call (its trace) or around
    the traced code itself."""
    if check_matmul_precision(name) is None:
        return contextlib.nullcontext
    import jax

    return lambda: jax.default_matmul_precision(name)


def scoped(fn: Callable, name: str | None) -> Callable:
    """``fn`` traced under :func:`matmul_precision_scope` (``fn`` itself for None)."""
    scope = matmul_precision_scope(name)
    if name is None:
        return fn

    @functools.wraps(fn)
    def wrapped(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        with scope():
            return fn(*args, **kwargs)

    return wrapped
