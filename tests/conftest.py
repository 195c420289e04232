"""Shared test setup: CPU, float32 physics precision, a persistent JAX compilation cache, XLA:CPU
without LLVM optimisation passes (compile time dominates the suite)."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
os.environ.setdefault("MUJOCO_GL", "disable")
_cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")
# Most of the suite's time is XLA:CPU compiling MJX / navigator programs that then run briefly:
# skip LLVM's optimisation passes (measured 2026-12-12: tests/nav/test_env.py 87 -> 66 s,
# the locomotion PPO smoke test 260 -> 212 s). VLN_TEST_XLA_OPT=1 compiles as usual.
if os.environ.get("VLN_TEST_XLA_OPT") != "1":
    _fast = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_fast}".strip()

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
