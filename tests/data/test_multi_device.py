"""Device-parallel generation (vln_jax.data.multi_device) on CPU with forced host devices, each
run in a subprocess (XLA_FLAGS must be set before JAX starts). The shared tiny R2R config of
tests/helpers.py with 10 episodes (16x16 frames stored, 2 envs and 4 attempts per chunk per
device, standing policy, tasks within the success distance). Invariants: valid shards with
global chunk names, the manifest verifies, the episode count is right, the same seed gives the
same dataset twice and after a kill + resume, a chunk gives the same numbers on either device,
and 2 devices give the episodes that plain generate.generate gives on one device (discrete fields
and frames equal, floats within 1e-5)."""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from vln_jax.data import multi_device as MD

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

SETUP = """
import json, os, sys
import jax
jax.config.update("jax_default_matmul_precision", "highest")
if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
import numpy as np
from vln_jax.data import generate as G, multi_device as MD, shards as S
from tests.data.test_multi_device import config
CFG = config()
POLICY = G.standing_policy()
quiet = lambda *_: None
out = sys.argv[1]
res = {"devices": len(jax.local_devices())}
"""

TWO = SETUP + """
pool = G.build_pool(CFG)
a = MD.generate_parallel(CFG, os.path.join(out, "a"), POLICY, devices=2, pool=pool, log=quiet)
b = MD.generate_parallel(CFG, os.path.join(out, "b"), POLICY, devices="all", pool=pool, log=quiet)
c = MD.generate_parallel(CFG, os.path.join(out, "c"), POLICY, devices=2, pool=pool, log=quiet, max_shards=1)
res["killed"] = [len(c.shards), c.complete]
c = MD.generate_parallel(CFG, os.path.join(out, "c"), POLICY, devices=2, pool=pool, log=quiet)
res["hashes"] = [a.dataset_hash(), b.dataset_hash(), c.dataset_hash()]
res["shards"] = [[s.file, s.chunk, s.attempts, s.episodes] for s in a.shards]
res["complete"] = a.complete
# one chunk, either device: chunks (0, 1) and (1, 0)
mg = MD.MultiDeviceGenerator(CFG, POLICY, MD.local_mesh(2), pool)
h01 = jax.device_get(mg.launch(mg.inputs([0, 1])[1]))
h10 = jax.device_get(mg.launch(mg.inputs([1, 0])[1]))
same = jax.tree.map(lambda x, y: bool(np.array_equal(x[0], y[1]) and np.array_equal(x[1], y[0])), h01, h10)
res["device_independent"] = all(jax.tree.leaves(same))
res["sharded"] = list(mg.launch(mg.inputs([0, 1])[1]).outcome.success.sharding.spec)
print("RESULT " + json.dumps(res))
"""


def config():  # noqa: ANN201
    """The shared tiny R2R dataset's config (tests/helpers.py) with 10 episodes: its rollout
    program is the one the shared dataset compiled, so the one-device run in the test process
    can take it from the compilation cache (the two-device run is a different, sharded program).
    It does not always hit: the lowered module of the same rollout differs by what the process
    traced before (JAX dedupes the inner jitted calls such as ``jnp.where`` within a module by
    its trace cache), so a worker that ran other tests first may compile it again (NOTES.md)."""
    import dataclasses

    from tests import helpers

    return dataclasses.replace(helpers.r2r_dataset_config(), episodes=10)


def run(script: str, devices: int, out: str) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", NCCL_NVLS_ENABLE="0",
               XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}")
    p = subprocess.run([sys.executable, "-c", textwrap.dedent(script), out], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=300)
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise AssertionError(f"subprocess failed (exit {p.returncode}): {p.stderr[-2000:]}")


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("md2"))
    return out, run(TWO, 2, out)


def test_two_devices_valid_shards_deterministic_resumable(two):
    out, r = two
    assert r["devices"] == 2 and r["complete"]
    # 10 episodes of 4-attempt chunks (every standing-policy task succeeds): chunks 0, 1, 2 of
    # two groups; the look-ahead chunk 3 of the second group is dropped
    assert r["shards"] == [["shard_00000.npz", 0, 4, 4], ["shard_00001.npz", 1, 4, 4], ["shard_00002.npz", 2, 4, 2]]
    assert r["killed"] == [1, False]
    assert len(set(r["hashes"])) == 1, "same seed, same dataset: twice and after a kill + resume"
    assert r["device_independent"], "a chunk's rollout differs between device 0 and device 1"
    assert r["sharded"] == ["gen"]  # outputs stay sharded along the device axis
    from vln_jax.data import shards as S

    for name in ("a", "b", "c"):
        root = os.path.join(out, name)
        m = S.load_manifest(root)
        eps, errors = S.load_dataset(root, images=False)
        assert not errors and m.complete and m.episodes == 10
        assert [e.index for e in eps] == list(range(10))
        assert len({int(e.fields["attempt"]) for e in eps}) == 10  # no episode twice
        files = sorted(n for n in os.listdir(root) if n.startswith("shard_"))
        assert files == [s.file for s in m.shards] and len(set(files)) == len(files)
        assert all(S.sha256_file(os.path.join(root, s.file)) == s.sha256 for s in m.shards)


def test_one_device_generate_equals_two_devices(two, tmp_path):
    """Plain generate.generate on the one device of this (test) process gives the episodes the
    2-device run gave: every integer, boolean and uint8 field (actions, outcomes, RGB) equal,
    float fields within 1e-5. Not the byte-identical dataset: the two are different XLA
    programs, and on some CPUs (AMD EPYC, 2026-12-17; it was bit-identical on the CPUs before)
    their float rounding differs by ulps (FMA contraction): poses by <= 2.4e-7 m, depth by
    <= 4.7e-6 m over these 100-control-step episodes."""
    import numpy as np

    from vln_jax.data import generate as G
    from vln_jax.data import shards as S

    out, _ = two
    root = str(tmp_path / "single")
    G.generate(config(), root, G.standing_policy(), progress=False, log=lambda *_: None)
    one, e1 = S.load_dataset(root, images=True)
    two_dev, e2 = S.load_dataset(os.path.join(out, "a"), images=True)
    assert not e1 and not e2 and [e.index for e in one] == [e.index for e in two_dev]
    for a, b in zip(one, two_dev):
        assert a.meta == b.meta, f"episode {a.index}: meta differs"
        for part in ("fields", "steps", "images"):
            pa, pb = getattr(a, part), getattr(b, part)
            assert sorted(pa) == sorted(pb), (a.index, part)
            for k in pa:
                x, y = np.asarray(pa[k]), np.asarray(pb[k])
                where = f"episode {a.index} {part}/{k}: 1 device and 2 devices differ"
                assert x.dtype == y.dtype and x.shape == y.shape, where
                if x.dtype.kind == "f":
                    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-5, err_msg=where)
                else:
                    assert np.array_equal(x, y), where


def test_layout_helpers():
    assert [MD.chunk_of(j, 4) for j in range(6)] == list(range(6))  # one process: identity
    # 2 processes x 2 devices: process 0 gets chunks 0, 1, 4, 5, ..., process 1 gets 2, 3, 6, 7, ...
    p0 = [MD.chunk_of(j, 2, 0, 2) for j in range(4)]
    p1 = [MD.chunk_of(j, 2, 1, 2) for j in range(4)]
    assert p0 == [0, 1, 4, 5] and p1 == [2, 3, 6, 7]
    assert MD.shard_file(7) == "shard_00007.npz" and MD.shard_file(7, 1, 2) == "shard_p001_00007.npz"
    assert sum(MD.process_episodes(10, p, 3) for p in range(3)) == 10
    with pytest.raises(ValueError, match="devices=0"):
        MD.local_mesh(0)
    with pytest.raises(ValueError, match="only 1 local cpu"):
        MD.local_mesh(2)
    with pytest.raises(ValueError, match="'all'"):
        MD.local_mesh("x")
