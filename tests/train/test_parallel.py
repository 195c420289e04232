"""Data parallelism: one train step on 4 forced CPU devices == the single-device step (a
navigator with every module of the small preset at reduced widths and depths, as in
tests/train/test_dagger.py: the sharding does not depend on the sizes, XLA:CPU's compile time
of the two steps does); the multi-host environment is parsed strictly."""

import json
import os
import subprocess
import sys

import pytest

from vln_jax.train import parallel

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

# Run in a fresh interpreter: the device count is fixed when XLA starts.
SCRIPT = r"""
import dataclasses
import json
import jax
import numpy as np

from vln_jax.model import navigator
from vln_jax.model.config import replace as lang_replace
from vln_jax.train import optim, parallel
from vln_jax.train.config import OptimConfig
from vln_jax.train.loop import train_step

assert jax.device_count() == 4, jax.devices()
# the small preset made tinier (as in tests/train/test_dagger.py): every module (ResNet, depth
# CNN, BERT, LXRT, action head) is in the step, at widths where XLA:CPU compiles it fast
base = navigator.preset("small")
vision = base.vision.replace(image_height=32, image_width=32, resnet_stem_width=8, resnet_depths=(1, 1),
                             resnet_widths=(8, 16), depth_height=32, depth_width=32, depth_channels=(8, 8),
                             depth_out=16)
cfg = dataclasses.replace(base, lxrt_layers=1, vision=vision, language=lang_replace(base.language, num_layers=1))
ocfg = OptimConfig(lr=1e-3)
B, T = 4, 3
vc, L = cfg.vision, cfg.language.max_len
rng = np.random.default_rng(0)
ids = rng.integers(5, 200, (B, L)).astype(np.int32)
lengths = np.array([12, 30, 7, 80])
mask = np.arange(L)[None] < lengths[:, None]
ids[:, 0] = 2
batch = {
    "ids": np.where(mask, ids, 0).astype(np.int32), "lang_mask": mask,
    "rgb": rng.normal(size=(B, T, vc.image_height, vc.image_width, 3)).astype(np.float32),
    "depth": rng.normal(size=(B, T, vc.depth_height, vc.depth_width, 1)).astype(np.float32),
    "actions": rng.integers(0, 3, (B, T)).astype(np.int32),
    "valid": np.array([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1]], bool),
}
params = navigator.init(jax.random.key(0), cfg)
opt = optim.init(params, ocfg)
key = jax.random.key(7)

p1, o1, s1 = train_step(params, opt, batch, key, cfg, ocfg)  # one device (dropout on)

mesh = parallel.data_mesh()
pr, orr = parallel.replicate((params, opt), mesh)
b4 = parallel.shard_batch(batch, mesh)
shards = b4["rgb"].addressable_shards
assert len(shards) == 4 and all(s.data.shape[0] == 1 for s in shards), [s.data.shape for s in shards]
assert len({s.device for s in shards}) == 4
p4, o4, s4 = train_step(pr, orr, b4, key, cfg, ocfg)

def maxabs(xs):
    return max(float(np.max(np.abs(np.asarray(x)))) for x in xs)


replicated = all(x.sharding.is_fully_replicated for x in jax.tree.leaves(p4))
# mu = (1 - b1) * grad after one step: the gradients of the two runs
g1, g4 = jax.tree.leaves(o1.mu), jax.tree.leaves(o4.mu)
grad_rel = maxabs([a - b for a, b in zip(g1, g4)]) / maxabs(g1)
p_diff = maxabs([np.asarray(a) - np.asarray(b) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(p4))])
p_scale = maxabs(jax.tree.leaves(p1))
delta = maxabs([np.asarray(a) - np.asarray(b) for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(params))])
print("RESULT " + json.dumps({
    "loss1": float(s1["loss"]), "loss4": float(s4["loss"]),
    "gn1": float(s1["grad_norm"]), "gn4": float(s4["grad_norm"]),
    "grad_rel": grad_rel, "param_diff": p_diff, "param_scale": p_scale, "param_delta": delta, "replicated": replicated,
    "n_devices": mesh.size,
}))
"""


def test_four_devices_equal_one_device():
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["JAX_PLATFORMS"] = "cpu"
    env.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(ROOT, ".jax_cache"))
    env.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True,
                         text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-4000:]
    line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    r = json.loads(line[len("RESULT "):])
    assert r["n_devices"] == 4
    assert r["replicated"], "updated params are not replicated over the mesh"
    assert abs(r["loss4"] - r["loss1"]) <= 1e-5 * abs(r["loss1"]), r
    assert abs(r["gn4"] - r["gn1"]) <= 1e-4 * abs(r["gn1"]), r
    # gradients: max |g1 - g4| relative to the largest gradient entry
    assert r["grad_rel"] <= 1e-5, r
    # params, relative to the largest parameter entry
    assert r["param_diff"] <= 1e-5 * r["param_scale"], r
    # and in units of one step: AdamW's first step is lr * g / (|g| + eps), so an entry whose
    # gradient is near eps (1e-8) turns the ~1e-10 gradient difference into ~lr / 200; entries
    # with float-noise gradients (attention key biases have a mathematically zero gradient)
    # move by ~lr * |g| / eps. Bound: 2% of one step (lr = 1e-3); measured ~0.5% on CPU with
    # the small preset, ~0.3% with this model.
    assert r["param_delta"] > 0.5e-3, "the step did not move the params"
    assert r["param_diff"] <= 2e-2 * 1e-3, r


def test_distributed_env_parsing():
    assert parallel.distributed_args({}) is None
    assert parallel.distributed_args({"VLN_DISTRIBUTED": "off", "JAX_COORDINATOR_ADDRESS": "h:1"}) is None
    assert parallel.distributed_args({"VLN_DISTRIBUTED": "auto"}) == {}
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert parallel.distributed_args(env) == {
        "coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1}
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES"):
        parallel.distributed_args({"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_PROCESS_ID": "0"})
    with pytest.raises(ValueError, match="JAX_PROCESS_ID=2: must be in \\[0, 1\\]"):
        parallel.distributed_args({**env, "JAX_PROCESS_ID": "2"})
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES='two'"):
        parallel.distributed_args({**env, "JAX_NUM_PROCESSES": "two"})
    with pytest.raises(ValueError, match="host:port"):
        parallel.distributed_args({**env, "JAX_COORDINATOR_ADDRESS": "localhost"})
    with pytest.raises(ValueError, match="VLN_DISTRIBUTED='yes'"):
        parallel.distributed_args({"VLN_DISTRIBUTED": "yes"})


def test_maybe_init_distributed_calls_jax(monkeypatch):
    calls = []
    monkeypatch.setattr(parallel.jax.distributed, "initialize", lambda **kw: calls.append(kw))
    assert not parallel.maybe_init_distributed({})
    env = {"JAX_COORDINATOR_ADDRESS": "h:9", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert parallel.maybe_init_distributed(env)
    assert calls == [{"coordinator_address": "h:9", "num_processes": 4, "process_id": 3}]


def test_batch_size_must_divide_devices():
    import jax

    mesh = parallel.data_mesh([jax.devices()[0]] * 1)
    parallel.check_batch_size(3, mesh)
    assert parallel.local_slice(6, mesh) == slice(0, 6)

    class FakeMesh:
        size = 4

    with pytest.raises(ValueError, match="batch_size=6: must be divisible by the 4 devices"):
        parallel.check_batch_size(6, FakeMesh())
