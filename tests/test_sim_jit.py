"""``sim_jit``: jax.jit with the legacy-emitter compile option on CPU, decided at first call."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vln_jax import sim_jit as S


def _double(x):  # [N] -> [N]
    return 2.0 * jnp.sin(x)


def test_options_on_cpu_and_switch(monkeypatch):
    assert jax.default_backend() == "cpu"
    monkeypatch.delenv("VLN_SIM_JIT_LEGACY_EMITTERS", raising=False)  # the default is on
    monkeypatch.delenv("VLN_SIM_JIT_OPT_LEVEL", raising=False)
    assert S.compiler_options() == {"xla_cpu_use_fusion_emitters": False}
    monkeypatch.setenv("VLN_SIM_JIT_OPT_LEVEL", "0")  # A/B timing only (NOTES.md, session 17)
    assert S.compiler_options() == {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 0}
    monkeypatch.setenv("VLN_SIM_JIT_OPT_LEVEL", "fast")
    with pytest.raises(ValueError, match="VLN_SIM_JIT_OPT_LEVEL='fast'.*0-3"):
        S.compiler_options()
    monkeypatch.delenv("VLN_SIM_JIT_OPT_LEVEL")
    monkeypatch.setenv("VLN_SIM_JIT_LEGACY_EMITTERS", "0")
    assert S.compiler_options() is None


def test_jit_gets_options_at_first_call_not_at_creation(monkeypatch):
    monkeypatch.delenv("VLN_SIM_JIT_LEGACY_EMITTERS", raising=False)
    monkeypatch.delenv("VLN_SIM_JIT_OPT_LEVEL", raising=False)
    seen = []
    real = jax.jit

    def spy(fun, **kw):  # noqa: ANN001, ANN003, ANN202
        seen.append(kw)
        return real(fun, **kw)

    monkeypatch.setattr(S.jax, "jit", spy)
    f = S.sim_jit(_double, static_argnames=())
    assert seen == [] and f.__name__ == "_double"
    x = jnp.linspace(0.0, 1.0, 7)
    np.testing.assert_array_equal(f(x), real(_double)(x))
    f(x)
    # the top-level jit with the options, and the plain one for calls inside another trace
    assert seen == [{"compiler_options": {"xla_cpu_use_fusion_emitters": False}, "static_argnames": ()},
                    {"static_argnames": ()}]


def test_decorator_forms_and_lower():
    @S.sim_jit
    def a(x):  # noqa: ANN001, ANN202
        return x + 1

    @functools.partial(S.sim_jit, static_argnames="k")
    def b(x, k):  # noqa: ANN001, ANN202
        return x * k

    x = jnp.arange(3.0)
    np.testing.assert_array_equal(a(x), x + 1)
    np.testing.assert_array_equal(b(x, k=3), 3 * x)
    np.testing.assert_array_equal(a.lower(x).compile()(x), x + 1)


def test_nested_in_another_trace_is_a_plain_jit():
    inner = S.sim_jit(_double)
    outer = S.sim_jit(lambda x: inner(x) + 1.0)  # JAX refuses compile options on a nested jit
    x = jnp.linspace(0.0, 1.0, 5)
    np.testing.assert_array_equal(outer(x), _double(x) + 1.0)
    np.testing.assert_array_equal(jax.vmap(inner)(x), inner(x))
    np.testing.assert_array_equal(jax.jit(inner)(x), inner(x))


def test_without_options_one_jit_serves_top_level_and_nested(monkeypatch):
    monkeypatch.setenv("VLN_SIM_JIT_LEGACY_EMITTERS", "0")
    f = S.sim_jit(_double)
    x = jnp.arange(4.0)
    np.testing.assert_array_equal(jax.jit(lambda y: f(y))(x), f(x))
    assert f._nested is f._jitted
