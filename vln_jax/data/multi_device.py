"""Dataset generation over every local device: one generator chunk per device, in parallel.

The unit of work stays the chunk of :mod:`vln_jax.data.generate` (``attempts_per_chunk``
attempts stepped by ``slots`` auto-resetting envs; chunk ``k`` holds the global attempts
``k * Q .. (k + 1) * Q - 1``, each a pure function of ``(seed, attempt)``). With ``D`` local
devices a *group* of ``D`` consecutive chunks runs at once: the attempt arrays are stacked
``[D, Q, ...]`` and sharded along that leading axis over a 1-D mesh ``("gen",)`` of
``jax.local_devices()``; the house tables and the policy are replicated; ``jax.shard_map`` runs
the unchanged single-chunk rollout (``generate.make_rollout``) on every device with no
collective inside, so each device loops until its own chunk is done. The host then writes
the group's chunks in chunk order through ``Generator.finish`` (the same instruction writing,
tokens and shard files), so:

- the dataset config does not mention devices: ``batch`` / ``chunk`` are per device, ``D x
  batch`` envs step together in all;
- on one process the shard of chunk ``k`` is ``shard_name(k)`` (a global counter: no two devices
  write the same name), the manifest is ``generate.generate``'s, committed in chunk order after
  every shard, and the dataset is the same for any device count whenever one chunk's rollout
  gives the same numbers on every device (tested on CPU with 1 vs 2 forced host devices: the
  same actions, outcomes and RGB, floats equal to ulps: the sharded rollout is another XLA
  program, whose float rounding can differ from ``generate.generate``'s on some CPUs, so
  ``dataset_hash`` is equal only within one device count); a run killed at any point resumes
  with any device count, or with ``generate.generate``;
- the host work of a group (task sampling of the next group while the devices roll out,
  instruction writing and shard writing of this one) is serial Python: with many fast devices
  it can become the bottleneck (the scaling benchmark reports ``host_s`` beside ``wall_s``).

Multi-host (``jax.process_count() = P > 1``, after ``train.parallel.maybe_init_distributed``):
each process uses its own local devices, no collective is needed, and process ``p`` writes its
own dataset folder ``OUT/process_{p:03d}`` (own manifest, ``multi_device.json`` with the chunk
mapping) with shards ``shard_p{p:03d}_{k:05d}.npz``; its j-th chunk is the global chunk
``(j // D) * P * D + p * D + j % D`` and it keeps ``episodes / P`` episodes (the first
``episodes % P`` processes one more). A per-process folder resumes only with the same ``P`` and
``D`` (checked). Multi-host is not tested here (single host only).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from vln_jax.data import generate as G
from vln_jax.data import shards as S
from vln_jax.locomotion import policy as loco_policy
from vln_jax.nav import instructions as I
from vln_jax.sim_jit import sim_jit

AXIS = "gen"
LAYOUT = "multi_device.json"


def local_mesh(devices: int | str | None = None) -> Mesh:
    """A 1-D mesh ``("gen",)`` over the first ``devices`` local devices (None / "all": every
    local device). Raises ValueError naming the request when fewer devices exist."""
    local = jax.local_devices()
    if devices in (None, "all"):
        n = len(local)
    else:
        try:
            n = int(devices)
        except (TypeError, ValueError):
            raise ValueError(f"devices={devices!r}: an integer >= 1 or 'all'") from None
        if n < 1:
            raise ValueError(f"devices={n}: must be >= 1 (or 'all')")
        if n > len(local):
            hint = (" (on CPU, force host devices with XLA_FLAGS=--xla_force_host_platform_device_count=N "
                    "before JAX starts)" if local[0].platform == "cpu" else "")
            raise ValueError(f"devices={n}: only {len(local)} local {local[0].platform} device(s){hint}")
    return Mesh(np.asarray(local[:n]), (AXIS,))


def chunk_of(j: int, devices: int, process: int = 0, processes: int = 1) -> int:
    """Global chunk id of the ``j``-th chunk of ``process`` (``j`` itself on one process)."""
    return (j // devices) * processes * devices + process * devices + j % devices


def shard_file(k: int, process: int = 0, processes: int = 1) -> str:
    """Shard name of global chunk ``k``: ``generate.shard_name(k)`` on one process, with the
    process index in front otherwise (names never collide: ``k`` is global)."""
    return G.shard_name(k) if processes == 1 else f"shard_p{process:03d}_{k:05d}.npz"


def process_out(out: str) -> str:
    """This process's dataset folder: ``out`` on one process, ``out/process_{p:03d}`` otherwise."""
    return out if jax.process_count() == 1 else os.path.join(out, f"process_{jax.process_index():03d}")


def process_episodes(total: int, process: int, processes: int) -> int:
    return total // processes + (1 if process < total % processes else 0)


_SHARDED: dict[tuple, Callable] = {}


def sharded_rollout_fn(cfg: G.DatasetConfig, mesh: Mesh) -> Callable:
    """Jitted ``rollout(policy, tables, attempts [D, Q, ...], token, need) -> RolloutOut`` with a
    leading device axis on every output leaf: ``generate``'s chunk rollout per device (each
    chunk stops handing out attempts once it alone has ``need`` kept ones)."""
    key = (cfg.physics, cfg.nav, cfg.expert, cfg.slots, cfg.attempts_per_chunk, cfg.store_images, cfg.task.task,
           tuple(d.id for d in mesh.devices.flat))
    if key not in _SHARDED:
        _, roll = G.rollout_fn(cfg, live_progress=False)

        def local(policy, tables, att, token, need):  # noqa: ANN001, ANN202
            out = roll(policy, tables, jax.tree.map(lambda x: x[0], att), token, need)  # this device's chunk
            return jax.tree.map(lambda x: x[None], out)

        f = jax.shard_map(local, mesh=mesh, in_specs=(P(), P(), P(AXIS), P(), P()), out_specs=P(AXIS),
                          check_vma=False)
        _SHARDED[key] = sim_jit(f)
    return _SHARDED[key]


class MultiDeviceGenerator:
    """``Generator`` chunks, ``D`` at a time over the mesh. ``launch(ks)`` -> (attempts per
    chunk, device output); ``finish(atts, host_out, d, ...)`` -> episodes of chunk ``d``."""

    def __init__(self, cfg: G.DatasetConfig, policy: loco_policy.PolicyParams, mesh: Mesh,
                 pool: G.Pool | None = None, writer: I.InstructionWriter | None = None, tokenizer: Any = None,
                 log: Callable[[str], None] | None = None):
        self.cfg, self.mesh = cfg, mesh
        self.gen = G.Generator(cfg, policy, pool, writer, tokenizer, log, live_progress=False)
        rep = NamedSharding(mesh, P())
        self.gen.tables = jax.device_put(self.gen.tables, rep)  # every device holds every house
        self.gen.policy = jax.device_put(self.gen.policy, rep)
        self.att_sharding = NamedSharding(mesh, P(AXIS))
        self.token = jax.device_put(jnp.int32(0), rep)
        self._rollout = sharded_rollout_fn(cfg, mesh)

    @property
    def devices(self) -> int:
        return self.mesh.size

    @property
    def pool(self) -> G.Pool:
        return self.gen.pool

    def inputs(self, ks: Sequence[int]) -> tuple[list[list[G.Attempt]], G.AttemptArrays]:
        """Attempts of chunks ``ks`` (at most D; padded with repeats of the last) stacked [D, ...]."""
        if not 1 <= len(ks) <= self.devices:
            raise ValueError(f"{len(ks)} chunks for {self.devices} devices")
        ks = list(ks) + [ks[-1]] * (self.devices - len(ks))
        per = [self.gen.chunk_inputs(k) for k in ks]
        arr = jax.tree.map(lambda *xs: np.stack(xs), *[a for _, a in per])
        return [a for a, _ in per], arr

    def launch(self, arr: G.AttemptArrays, need: int | None = None) -> G.RolloutOut:
        """Start the group; ``need``: every chunk stops handing out attempts once it has this many
        kept ones (default: whole chunks)."""
        return self._rollout(self.gen.policy, self.gen.tables, jax.device_put(arr, self.att_sharding), self.token,
                             self._need(need))

    def _need(self, need: int | None) -> G.Need:
        return jax.device_put(G.need_arg(self.cfg, need), NamedSharding(self.mesh, P()))

    def lower(self, arr: G.AttemptArrays):  # noqa: ANN201
        """The jitted rollout lowered for these inputs (``.compile()`` for an ahead-of-time compile)."""
        return self._rollout.lower(self.gen.policy, self.gen.tables, jax.device_put(arr, self.att_sharding),
                                   self.token, self._need(None))

    def finish(self, atts: Sequence[G.Attempt], host: G.RolloutOut, d: int, first_index: int,
               limit: int) -> tuple[list[S.Episode], dict]:
        """Episodes of the group's chunk ``d`` from the host copy of the group output."""
        one = jax.tree.map(lambda x: x[d], host)
        return self.gen.finish(atts, one, first_index, limit)


def _check_layout(out: str, layout: dict[str, int]) -> None:
    p = os.path.join(out, LAYOUT)
    if os.path.exists(p):
        with open(p) as f:
            old = json.load(f)
        if old != layout:
            raise S.DatasetError(f"{p}: this folder was generated with {old}, not {layout}: a multi-process "
                                 f"folder resumes only with the same process count and devices per process")
    else:
        S.write_json(p, layout)


def generate_parallel(cfg: G.DatasetConfig, out: str, policy: loco_policy.PolicyParams, *,
                      devices: int | str | None = None, max_shards: int | None = None,
                      writer: I.InstructionWriter | None = None, vocab: str | None = None,
                      log: Callable[[str], None] = print, pool: G.Pool | None = None,
                      progress: bool = False) -> S.Manifest:
    """``generate.generate`` over ``devices`` local devices (default all; see the module doc).
    On one process: the same folder layout, manifest and resume; ``max_shards`` counts shards
    in total as there. Returns this process's manifest."""
    from vln_jax.model.tokenizer import Tokenizer

    mesh = local_mesh(devices)
    d_n = mesh.size
    proc, n_proc = jax.process_index(), jax.process_count()
    target = cfg.episodes if n_proc == 1 else process_episodes(cfg.episodes, proc, n_proc)
    out = process_out(out)
    existing = G.check_out_dir(out, cfg)
    G.check_request(cfg)
    if existing is not None and existing.complete and all(G._shard_ok(out, s) for s in existing.shards):
        log(f"{out}: complete ({existing.episodes} episodes), nothing to do")
        return existing
    pool = pool or G.build_pool(cfg, log)
    os.makedirs(out, exist_ok=True)
    if n_proc > 1:
        _check_layout(out, {"process_index": proc, "process_count": n_proc, "devices_per_process": d_n,
                            "episodes": target})
    m, vocab_path = G.open_manifest(out, cfg, existing, vocab)
    mg = MultiDeviceGenerator(cfg, policy, mesh, pool, writer, Tokenizer.from_vocab(vocab_path), log)
    # committed shards that are now corrupt: regenerated D at a time (chunks are pure functions of k)
    redo = [i for i, s in enumerate(m.shards) if not G._shard_ok(out, s, log)]
    for g in range(0, len(redo), d_n):
        idx = redo[g: g + d_n]
        atts, arr = mg.inputs([m.shards[i].chunk for i in idx])
        host = jax.device_get(mg.launch(arr, max(m.shards[i].episodes for i in idx)))
        for d, i in enumerate(idx):
            info = m.shards[i]
            first = sum(s.episodes for s in m.shards[:i])
            eps, _ = mg.finish(atts[d], host, d, first, info.episodes)
            digest, _ = S.write_shard(os.path.join(out, info.file), eps)
            if digest != info.sha256:
                raise S.DatasetError(f"{info.file}: regenerated shard differs from the manifest's (sha256 "
                                     f"{digest[:12]} != {info.sha256[:12]}): the run is not deterministic here")
            log(f"regenerated {info.file} ({info.episodes} episodes)")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=target, initial=m.episodes, unit="ep", dynamic_ncols=True, smoothing=0.1)
    q = cfg.attempts_per_chunk
    max_att = int(cfg.max_attempt_factor * target) + q
    run_log = os.path.join(out, "run_log.jsonl")

    def room() -> bool:
        return m.episodes < target and (max_shards is None or len(m.shards) < max_shards)

    def group(j: int) -> list[int]:
        n = d_n if max_shards is None else max(1, min(d_n, max_shards - j))
        return [chunk_of(jj, d_n, proc, n_proc) for jj in range(j, j + n)]

    t_start = time.perf_counter()
    pending = None
    try:
        j = len(m.shards)  # next chunk of this process
        while room():
            if pending is None:
                ks = group(j)
                atts, arr = mg.inputs(ks)
                pending = (ks, atts, mg.launch(arr, target - m.episodes))
            ks, atts, dev = pending
            rate = m.successes / m.attempts if m.attempts else 1.0
            expect = len(ks) * q * (1.0 if cfg.keep_failures else rate)
            nj = j + len(ks)
            want_next = (max_shards is None or nj < max_shards) and m.episodes + expect < target
            nxt = None
            if want_next:
                nks = group(nj)
                nxt = (nks, *mg.inputs(nks))  # host sampling overlaps the devices' rollout
            t0 = time.perf_counter()
            host = jax.device_get(dev)
            wait_s = time.perf_counter() - t0
            if nxt is not None:  # each chunk needs at most what this group leaves to find
                left = target - m.episodes
                pending = (nxt[0], nxt[1], mg.launch(nxt[2], left - min(G.kept_count(cfg, host.outcome), left)))
            else:
                pending = None
            for d, k in enumerate(ks):
                if not room():
                    break
                if m.attempts >= max_att:
                    raise RuntimeError(
                        f"expert success rate {m.successes / max(m.attempts, 1):.1%} over {m.attempts} attempts: "
                        f"{m.episodes}/{target} episodes after dataset.max_attempt_factor={cfg.max_attempt_factor} "
                        f"x episodes attempts; is the locomotion policy walking?")
                eps, st = mg.finish(atts[d], host, d, m.episodes, target - m.episodes)
                G.commit_shard(out, m, cfg, shard_file(k, proc, n_proc), k, eps, st)
                with open(run_log, "a") as f:
                    f.write(json.dumps({"chunk": k, "device": d, "devices": d_n, **st, "group_wait_s": wait_s,
                                        "elapsed_s": time.perf_counter() - t_start}) + "\n")
                if bar is not None:
                    bar.update(len(eps))
            j = nj
        if pending is not None:
            jax.block_until_ready(pending[2])  # an uncommitted look-ahead group: dropped
    finally:
        if bar is not None:
            bar.close()
    if m.episodes >= target:
        m.complete = True
        S.save_manifest(out, m)
    return m


def layout_summary(mesh: Mesh, cfg: G.DatasetConfig) -> dict[str, Any]:
    return {"devices": mesh.size, "platform": mesh.devices.flat[0].platform, "slots_per_device": cfg.slots,
            "attempts_per_chunk": cfg.attempts_per_chunk, "envs_total": mesh.size * cfg.slots,
            "process_index": jax.process_index(), "process_count": jax.process_count()}


__all__ = ["AXIS", "MultiDeviceGenerator", "chunk_of", "generate_parallel", "layout_summary", "local_mesh",
           "process_episodes", "process_out", "shard_file", "sharded_rollout_fn"]
