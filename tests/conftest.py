"""Shared test setup: CPU, float32 physics precision, a persistent JAX compilation cache."""

import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
os.environ.setdefault("MUJOCO_GL", "disable")
_cache = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), ".jax_cache")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _cache)
# every program goes to the cache, also the many sub-second ones (eager ops, small jits): after
# each file's jax.clear_caches() (below) a file otherwise recompiles the small programs an earlier
# file or the other xdist worker already compiled (~300 s of the suite's compile time is programs
# under 1 s each; 12 small files in one process: 132 -> 124 s CPU with 0 instead of 0.5)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# Not used: XLA_FLAGS="--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
# cut compile time (tests/nav/test_env.py 87 -> 66 s) but changed float results, so the Pallas
# renderer no longer equalled brute force bit for bit (4 tests failed). See NOTES.md.

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update("jax_persistent_cache_min_compile_time_secs",
                  float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))


def pytest_collection_modifyitems(config, items):  # noqa: ANN001, ANN201
    """Longest test files first (seconds from tests/file_durations.json, written by
    ``tools/suite_profile.py --write-durations``; files not listed go last), tests within a file
    in their own order. With ``make test``'s ``-n 2 --dist loadfile --no-loadscope-reorder`` the
    two workers take files in this order, so the suite does not end on one long file running
    alone (longest-first scheduling)."""
    import json

    path = os.path.join(os.path.dirname(os.path.abspath(__file__)), "file_durations.json")
    if not os.path.exists(path):
        return
    try:
        with open(path) as f:
            seconds = {str(k): float(v) for k, v in json.load(f).items()}
    except (ValueError, TypeError, AttributeError) as e:
        raise pytest.UsageError(f"{path}: not a JSON object of file -> seconds ({e}); rewrite it with "
                                "tools/suite_profile.py --write-durations") from e
    items.sort(key=lambda item: -seconds.get(item.nodeid.split("::")[0], 0.0))  # stable


@pytest.fixture(scope="module", autouse=True)
def _fresh_jax_trace_caches():
    """Every test file starts from empty JAX trace caches, so its programs lower as they do in a
    fresh process whatever the xdist worker ran before, and a program two files share hits the
    persistent compilation cache (see ``tests.helpers.generate_fresh`` for why the lowering
    depends on the process's history)."""
    jax.clear_caches()
    yield


# VLN_TEST_PROFILE=<file.jsonl>: one line per test phase with its wall time and the seconds JAX
# spent tracing and compiling in it (to find what makes the suite slow; tools/suite_profile.py
# sums them per file).
_profile = os.environ.get("VLN_TEST_PROFILE")
if _profile:
    import collections
    import json
    import time

    import pytest
    from jax import monitoring

    _jax_s: collections.Counter = collections.Counter()
    _keys: dict = {"miss": [], "hit": []}
    _compiles: list = []  # [fun_name, seconds] of each backend compile >= 1 s (cache misses)

    def _on_duration(event, s, fun_name=None, **_):  # noqa: ANN001, ANN202
        _jax_s.update({event: s})
        if event == "/jax/core/compile/backend_compile_duration" and s >= 1.0:
            _compiles.append([str(fun_name), round(s, 1)])
            if _keys["miss"] and len(_keys["miss"][-1]) == 2:
                _keys["miss"][-1].append(round(s, 1))  # the compile of the last miss

    monitoring.register_event_duration_secs_listener(_on_duration)

    # the persistent-cache key of every miss / hit ([module name, last 16 hex digits(, compile
    # seconds if >= 1)]): one key missed in two files is one program compiled twice (e.g. by the
    # two xdist workers at the same time); one name with several keys, the configurations differ
    from jax._src import compiler as _compiler  # private: log_persistent_cache_{miss,hit}

    def _key_logger(kind, original):  # noqa: ANN001, ANN202
        def log(module_name, cache_key, *a, **k):  # noqa: ANN001, ANN202
            _keys[kind].append([str(module_name), str(cache_key)[-16:]])
            return original(module_name, cache_key, *a, **k)
        return log

    for _kind in ("miss", "hit"):  # private API: without it the rows just lack the keys
        _name = f"log_persistent_cache_{_kind}"
        if callable(getattr(_compiler, _name, None)):
            setattr(_compiler, _name, _key_logger(_kind, getattr(_compiler, _name)))
    monitoring.register_event_listener(
        lambda event, **_: _jax_s.update({"hits": 1}) if event == "/jax/compilation_cache/cache_hits" else None)

    def _phase(item, when):  # noqa: ANN001, ANN202
        before, t0, n0 = dict(_jax_s), time.time(), len(_compiles)
        m0, h0 = len(_keys["miss"]), len(_keys["hit"])
        yield
        row = {"test": item.nodeid, "phase": when, "worker": os.environ.get("PYTEST_XDIST_WORKER"),
               "start": round(t0, 1), "wall_s": round(time.time() - t0, 2),
               "cache_hits": _jax_s["hits"] - before.get("hits", 0), "compiles": _compiles[n0:],
               "miss_keys": [m for m in _keys["miss"][m0:] if len(m) == 3], "hit_keys": _keys["hit"][h0:]}
        for key, name in (("compile_s", "backend_compile"), ("trace_s", "jaxpr_trace"),
                          ("lower_s", "jaxpr_to_mlir_module")):
            row[key] = round(_jax_s[f"/jax/core/compile/{name}_duration"]
                             - before.get(f"/jax/core/compile/{name}_duration", 0.0), 2)
        with open(_profile, "a") as f:
            f.write(json.dumps(row) + "\n")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_setup(item):  # noqa: ANN001, ANN201
        yield from _phase(item, "setup")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_call(item):  # noqa: ANN001, ANN201
        yield from _phase(item, "call")

    @pytest.hookimpl(hookwrapper=True)
    def pytest_runtest_teardown(item):  # noqa: ANN001, ANN201
        yield from _phase(item, "teardown")
