"""On-policy imitation for the navigator: DAgger, LH-VLN's alternating and two-stage schedules.

Teacher forcing trains the navigator only on the states the expert visits, so at test time its
own mistakes lead it to states it never saw (compounding errors). Here the PD expert
(:func:`vln_jax.nav.expert.expert_action`, re-planning on the geodesic field from the current
pose) labels the states the *student* visits, and the navigator is trained on those labels.
Everything runs on the device: rollouts, labelling, aggregation and the gradient steps are
jitted; the host only dispatches one call per phase and reads back a few scalars for the log.

Mixture rollout (:func:`make_mixture_rollout`)
----------------------------------------------
``jit(vmap(lax.scan over decisions))`` like :func:`vln_jax.eval.closed_loop.make_rollout`. At
each decision of each episode, from the nav env state ``s`` (its frame is the observation at
the current pose):

1. ``rgb, depth = navigator_frame_inputs(s.frame)`` (the navigator's resolution, preprocessed as
   in training), one visual token, one :func:`navigator.memory_step` (any memory variant, no
   dropout) -> logits; the student's action is their argmax (``student="greedy"``) or a sample
   of ``softmax(logits / temperature)`` (``"sample"``);
2. the expert's label: ``expert_action`` on the current subtask's field from the current trunk
   pose, mapped to the navigator index (:data:`ENV_TO_NAVIGATOR`);
3. the executed action is the expert's with probability ``beta`` (a fresh coin per decision:
   DAgger's mixture policy ``beta * expert + (1 - beta) * student``), else the student's;
4. ``nav.step`` with it. A finished episode is frozen by the env; its later steps are invalid.

The recorded batch is in exactly the layout the teacher-forced train step consumes
(``vln_jax.train.loop.train_step``): ``ids [B, L]``, ``lang_mask [B, L]``,
``rgb [B, T, h, w, 3]``, ``depth [B, T, dh, dw, 1]``, ``actions [B, T]`` (the expert labels,
navigator indices) and ``valid [B, T]`` (the episode had not ended before decision t). As the
navigator is recurrent, training teacher-forced on the student's own trajectory reproduces the
recurrent state it had in the rollout (``navigator.apply`` scans the same ``memory_step``).
Also recorded: the executed / student actions, whether the expert's was executed, and the
trunk pose and subtask at each labelled observation (so labels can be re-checked). A
``prev_action`` navigator (``NavigatorConfig.prev_action``) is fed the *executed* previous action
in the rollout, and its train steps on rollout rows feed the same (``executed``, shifted:
:func:`train_view`, ``loop.batch_prev_actions``), so teacher forcing replays the rollout.

Aggregation buffer (:class:`Buffer`)
------------------------------------
A fixed-capacity table of ``C`` episodes (device arrays, leading axis ``C``; one compile),
filled by :func:`buffer_add` in one of two modes:

- ``"reservoir"`` (default): Vitter's Algorithm R over episodes. The n-th episode offered
  (0-based) goes to slot n while ``n < C``, else to a uniform slot ``r in [0, n]`` if ``r < C``
  (else it is dropped). After ``N >= C`` episodes every one of them is held with probability
  ``C / N``: a uniform sample of *all* data aggregated so far, i.e. DAgger's "aggregate
  everything" in fixed memory.
- ``"ring"``: FIFO, the newest ``C`` episodes (slot ``n mod C``): a bias towards the recent
  policies' state distribution.

A batch is inserted as if its episodes were offered one after another (a later one wins a slot
two of them drew). :func:`buffer_sample` draws episodes uniformly with replacement from the
filled rows. Frames may be stored as bfloat16 (``DaggerConfig.frame_dtype``; half the memory,
cast back to float32 when sampled). Memory: ``C * T * (h*w*3 + dh*dw) * 4`` bytes of float32
frames (:func:`buffer_bytes`): the paper preset (224x224, 160 decisions) needs ~128 MB per
episode.

Train step
----------
:func:`train_on_batch`: ``vmap(navigator.apply)`` over the batch (``loop._batch_logits``, with
dropout), :func:`masked_cross_entropy` on ``actions`` / ``valid``, ``optim.update`` with
``nn.decay_mask`` -- the teacher-forced loop's step. :func:`train_from_buffer` runs ``steps``
of them (:func:`buffer_step`), each on a fresh uniform minibatch of the buffer;
:func:`buffer_eval` is the deterministic loss / accuracy / logits over a buffer's rows.

Schedules (:func:`plan`, ``beta_i = beta0 * beta_decay ** i``, :func:`betas`)
--------------------------------------------------------------------------
- ``"dagger"``: iteration i: a mixture rollout of ``rollout_batch`` episodes with ``beta_i``,
  aggregate it into the buffer, ``train_steps`` steps on buffer minibatches. With ``beta0 = 1``
  iteration 0 is the expert's own data (DAgger's D_0).
- ``"alternating"`` (LH-VLN): round i: one supervised step on a minibatch of the stored expert
  data, then one imitation step on a fresh mixture rollout (``beta_i``) -- a gradient step on
  that rollout's batch itself (the buffer is not used).
- ``"two_stage"`` (LH-VLN): ``pretrain_steps`` supervised steps on the stored expert data, then
  the DAgger iterations.

:func:`train` runs a plan (JSON-lines log, loss plot, checkpoints with
``vln_jax.train.checkpoint`` readable by ``loop.load_navigator``); ``experiments.train_dagger``
is its command line on a native dataset.

Checkpoints and resume
----------------------
A checkpoint (every ``ckpt_every`` phases, at the end, and on SIGTERM at the next phase
boundary: ``interrupt.StopOnSignal`` / ``TrainingStopped``, as in ``vln_jax.train.loop``) holds
everything the loop carries (:class:`RunState`): params and optimiser state
(``checkpoint.save``), the run key and the phase number in the manifest's ``extra`` (phase
n's key is ``fold_in(rng, n)``, so nothing else of the RNG is carried), and two attachments
written into the checkpoint's temporary folder before it is renamed into place:

- :data:`BUFFER_FILE` (``buffer.npz``, uncompressed, no pickle; written one array at a time):
  ``data/<key>`` ``[C, ...]`` for every buffer key (bfloat16 frames as their uint16 bits) and
  the fill counters ``size`` / ``seen`` ``[]`` int32; absent before the first DAgger phase
  (two-stage pre-training). Its size is :func:`buffer_file_bytes`:
  ``C * (T * ((h*w*3 + dh*dw) * s + 46) + 5 * L + 8) + 8`` bytes (``s``: the frame dtype's
  bytes, ``L``: the language length) plus under 1 KiB of zip / npy headers per array;
- :data:`LOG_FILE` (``log.jsonl``): the log records of phases ``1..n``.

Rerunning :func:`train` with the same ``out_dir`` and config resumes from
``checkpoint.latest``: the saved run config must equal the current one except
:data:`RESUMABLE_FIELDS` (the first phases of a plan do not depend on them), else a
``CheckpointError`` names every differing field; ``out_dir/log.jsonl`` is rewritten from the
checkpoint's copy (no phase lost or logged twice), and the run continues as the uninterrupted
one would: the same programs on inputs restored bit for bit, so on the CPU the same losses and
params bit for bit (tests/train/test_dagger.py); on a GPU as far as its order-dependent
reductions (MJX's scatter-adds) let two uninterrupted runs agree. A truncated or corrupt attachment fails with an
error naming the file (``checkpoint.attachment``). The newest :data:`CKPT_KEEP` checkpoints
are kept (each with its buffer).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import signal
import time
import typing
import zipfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax import precision
from vln_jax.config import ConfigError, _check_choice, _check_float, _check_int
from vln_jax.data import shards
from vln_jax.eval import closed_loop as cl
from vln_jax.eval.closed_loop import EpisodeInputs
from vln_jax.model import navigator
from vln_jax.model.navigator import NavigatorConfig
from vln_jax.model.nn import decay_mask
from vln_jax.model.tokenizer import Tokenizer
from vln_jax.nav import env as nav
from vln_jax.nav import expert
from vln_jax.sim_jit import sim_jit
from vln_jax.train import checkpoint, mirror, optim
from vln_jax.train import data as data_mod
from vln_jax.train.checkpoint import CheckpointError
from vln_jax.train.config import OptimConfig, check_class_weights
from vln_jax.train.interrupt import StopOnSignal, TrainingStopped
from vln_jax.train.loop import _batch_logits
from vln_jax.train.losses import class_weight_array, masked_cross_entropy
from vln_jax.train.shard_data import ENV_TO_NAVIGATOR  # the one env id -> navigator index map
from vln_jax.world import geodesic

SCHEDULES: tuple[str, ...] = ("dagger", "alternating", "two_stage")
BUFFER_MODES: tuple[str, ...] = ("reservoir", "ring")
STUDENT_POLICIES: tuple[str, ...] = ("greedy", "sample")
FRAME_DTYPES: tuple[str, ...] = ("float32", "bfloat16")
TRAIN_KEYS: tuple[str, ...] = ("ids", "lang_mask", "rgb", "depth", "actions", "valid")
FRAME_KEYS: tuple[str, ...] = ("rgb", "depth")
# env action id (expert.STOP / FORWARD / LEFT / RIGHT) -> navigator index (inverse of
# closed_loop.NAVIGATOR_TO_ENV): stop -> 3, forward -> 0, left -> 1, right -> 2
LOG_FILE = "log.jsonl"  # the run's log, and its copy in every checkpoint
BUFFER_FILE = "buffer.npz"  # the aggregation buffer in a checkpoint
CKPT_KEEP = 2  # step checkpoints kept (each holds a buffer: C * T frames)
# DaggerConfig fields a resumed run may change: a plan's first phases do not depend on them
RESUMABLE_FIELDS: tuple[str, ...] = ("iterations", "ckpt_every")


def train_view(b: Mapping[str, Any], ncfg: NavigatorConfig) -> dict[str, Any]:
    """The :data:`TRAIN_KEYS` of batch / buffer rows ``b``, plus ``executed`` [B, T] for a
    ``prev_action`` navigator when ``b`` has it (rollout rows: the previous action it is fed is
    the executed one, not the expert label; stored expert episodes have none and use the labels,
    ``loop.batch_prev_actions``)."""
    keys = TRAIN_KEYS + (("executed",) if ncfg.prev_action and "executed" in b else ())
    return {k: b[k] for k in keys}


# ---------------------------------------------------------------------------------------------
# Config and schedules
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class DaggerConfig:
    """On-policy imitation run (see the module docstring). Frozen, validated: a bad value
    raises :class:`ConfigError` naming ``dagger.<field>`` and the accepted range."""

    SECTION: typing.ClassVar[str] = "dagger"
    schedule: str = "dagger"  # one of SCHEDULES
    iterations: int = 10  # DAgger iterations / alternating rounds / on-policy iterations (two_stage)
    beta0: float = 1.0  # probability of executing the expert's action at iteration 0
    beta_decay: float = 0.5  # beta_i = beta0 * beta_decay ** i
    rollout_batch: int = 8  # episodes per mixture rollout
    decisions: int | None = None  # decisions per rollout (None: the env's control-step budget)
    student: str = "greedy"  # the student's action in rollouts: greedy (argmax) or sample
    temperature: float = 1.0  # of student="sample"
    buffer_capacity: int = 64  # episodes held by the aggregation buffer
    buffer_mode: str = "reservoir"  # one of BUFFER_MODES
    frame_dtype: str = "float32"  # storage dtype of the buffers' rgb / depth (bfloat16 halves it)
    train_steps: int = 8  # gradient steps per DAgger iteration
    batch_size: int = 4  # episodes per gradient step (buffer / stored-data minibatches)
    pretrain_steps: int = 100  # two_stage: supervised steps before the on-policy stage
    ckpt_every: int = 0  # checkpoint every this many phases (0: only at the end)
    seed: int = 0
    # the navigator's matmul / conv precision (vln_jax.precision) in its training steps and in
    # the student's forward inside rollouts; None: the process default. MJX and the expert keep it
    matmul_precision: str | None = None

    def __post_init__(self) -> None:
        _check_choice(self, "schedule", SCHEDULES)
        _check_int(self, "iterations", 1, 10**7)
        _check_float(self, "beta0", 0.0, 1.0)
        _check_float(self, "beta_decay", 0.0, 1.0)
        _check_int(self, "rollout_batch", 1, 1 << 16)
        if self.decisions is not None:
            _check_int(self, "decisions", 1, 10**6)
        _check_choice(self, "student", STUDENT_POLICIES)
        _check_float(self, "temperature", 0.0, 100.0, lo_open=True)
        _check_int(self, "buffer_capacity", 1, 1 << 24)
        _check_choice(self, "buffer_mode", BUFFER_MODES)
        _check_choice(self, "frame_dtype", FRAME_DTYPES)
        _check_int(self, "train_steps", 1, 10**6)
        _check_int(self, "batch_size", 1, 1 << 16)
        _check_int(self, "pretrain_steps", 0, 10**9)
        if self.schedule == "two_stage" and self.pretrain_steps < 1:
            raise ConfigError(f"dagger.pretrain_steps={self.pretrain_steps}: schedule='two_stage' "
                              f"needs an integer >= 1 (the supervised pre-training steps)")
        _check_int(self, "ckpt_every", 0, 10**9)
        _check_int(self, "seed", 0, 2**31 - 1)
        precision.check_matmul_precision(self.matmul_precision, "dagger.matmul_precision")

    @property
    def needs_supervised(self) -> bool:
        """The schedule takes steps on stored expert data."""
        return self.schedule in ("alternating", "two_stage")


def betas(cfg: DaggerConfig) -> np.ndarray:
    """``[iterations]`` float64: ``beta_i = beta0 * beta_decay ** i`` (``0 ** 0 = 1``)."""
    i = np.arange(cfg.iterations, dtype=np.float64)
    return cfg.beta0 * np.power(float(cfg.beta_decay), i)


class Phase(NamedTuple):
    """One step of a schedule: ``kind`` "supervised" (one step on stored expert data),
    "dagger" (rollout + aggregate + ``train_steps`` buffer steps) or "imitation" (rollout + one
    step on it); ``index`` its number within its kind; ``beta`` (None for supervised)."""

    kind: str
    index: int
    beta: float | None


def plan(cfg: DaggerConfig) -> list[Phase]:
    """The phases of ``cfg.schedule`` in order (see the module docstring)."""
    b = betas(cfg)
    if cfg.schedule == "dagger":
        return [Phase("dagger", i, float(b[i])) for i in range(cfg.iterations)]
    if cfg.schedule == "alternating":
        out: list[Phase] = []
        for i in range(cfg.iterations):
            out += [Phase("supervised", i, None), Phase("imitation", i, float(b[i]))]
        return out
    return ([Phase("supervised", j, None) for j in range(cfg.pretrain_steps)]
            + [Phase("dagger", i, float(b[i])) for i in range(cfg.iterations)])


def default_decisions(cfg: nav.NavConfig) -> int:
    """Decisions per rollout: the control-step budget (+ one stop per subtask, long-horizon),
    as the closed-loop evaluation uses."""
    return cl.num_decisions(cfg) + (nav.MAX_SUBTASKS if cfg.long_horizon else 0)


# ---------------------------------------------------------------------------------------------
# Mixture rollout
# ---------------------------------------------------------------------------------------------


class Rollout(NamedTuple):
    """A batch of mixture-rollout episodes ([B, T] unless noted)."""

    batch: dict[str, jax.Array]  # TRAIN_KEYS: the teacher-forced train step's layout
    executed: jax.Array  # [B, T] int32 navigator index executed
    student: jax.Array  # [B, T] int32 navigator index the student chose
    from_expert: jax.Array  # [B, T] bool: the executed action was the expert's (coin < beta)
    pos: jax.Array  # [B, T, 3] float32 trunk position at observation t (before action t), world
    quat: jax.Array  # [B, T, 4] float32 trunk orientation at observation t, wxyz
    subtask: jax.Array  # [B, T] int32 current subtask at observation t (the labelling field)
    success: jax.Array  # [B] bool at the end of the rollout
    distance: jax.Array  # [B] float32 final geodesic distance to the current goal


class _Step(NamedTuple):
    rgb: jax.Array  # [h, w, 3]
    depth: jax.Array  # [dh, dw, 1]
    label: jax.Array  # [] int32
    valid: jax.Array  # [] bool
    executed: jax.Array  # [] int32
    student: jax.Array  # [] int32
    from_expert: jax.Array  # [] bool
    pos: jax.Array  # [3]
    quat: jax.Array  # [4]
    subtask: jax.Array  # [] int32


def _check_action_space(ncfg: NavigatorConfig, long_horizon: bool) -> None:
    if long_horizon and ncfg.num_actions != 4:
        raise ValueError(f"dagger: long-horizon tasks need a 4-action navigator (with stop); "
                         f"navigator.num_actions={ncfg.num_actions}")
    if not long_horizon and ncfg.num_actions != 3:
        raise ValueError(f"dagger: R2R-style (3-action) episodes need navigator.num_actions=3; "
                         f"got num_actions={ncfg.num_actions}")


def make_mixture_rollout(env: nav.NavEnv, ncfg: NavigatorConfig, ecfg: expert.ExpertConfig | None = None,
                         decisions: int | None = None, student: str = "greedy",
                         temperature: float = 1.0, matmul_precision: str | None = None) -> Callable:
    """``jit((params, episodes [B], beta [] float, key) -> Rollout)``; see the module docstring.

    ``beta`` is traced (one compile for every beta). ``ecfg``: the expert that labels (default
    ``ExpertConfig()``, the dataset generator's). ``matmul_precision``: the student's forward
    (language, visual token, LXRT step) is traced at it; physics, rendering and the expert at
    the process default."""
    _check_action_space(ncfg, env.cfg.long_horizon)
    if student not in STUDENT_POLICIES:
        raise ValueError(f"student={student!r}: must be one of {list(STUDENT_POLICIES)}")
    ecfg = ecfg or expert.ExpertConfig()
    t_max = default_decisions(env.cfg) if decisions is None else int(decisions)
    to_env = jnp.asarray(cl.NAVIGATOR_TO_ENV, jnp.int32)  # [4] navigator index -> env id
    to_nav = jnp.asarray(ENV_TO_NAVIGATOR, jnp.int32)  # [4] env id -> navigator index
    geo, lh = env.cfg.geodesic, env.cfg.long_horizon
    student_scope = precision.matmul_precision_scope(matmul_precision)

    def one(params, ep: EpisodeInputs, beta: jax.Array, key: jax.Array):  # noqa: ANN001, ANN202
        s0 = nav.reset(env, ep.scene, ep.fields, ep.n_subtasks, ep.start)
        with student_scope():
            p = navigator.compute_params(params, ncfg)
            lang = navigator.encode_language(p, ep.ids, ep.lang_mask, ncfg)  # [L, H]
            c0 = navigator.init_carry(lang, ncfg)

        def body(carry, k):  # noqa: ANN001, ANN202
            s, c, prev = carry  # prev [] int32: the action executed before this decision
            k_mix, k_stu = jax.random.split(k)
            rgb, depth = cl.navigator_frame_inputs(s.frame, ncfg)  # [1, h, w, 3], [1, dh, dw, 1]
            with student_scope():
                vis = navigator.visual_tokens(p, rgb, depth, ncfg)[0]  # [H]
                c, logits, _ = navigator.memory_step(p, c, vis, lang, ep.lang_mask, ncfg,
                                                     prev_action=prev if ncfg.prev_action else None)
            logits = logits.astype(jnp.float32)  # [A]
            if student == "greedy":
                a_stu = jnp.argmax(logits).astype(jnp.int32)
            else:
                a_stu = jax.random.categorical(k_stu, logits / temperature).astype(jnp.int32)
            grid = geodesic.Grid(free=ep.free, origin=s.grid_origin)
            pos, quat = s.data.qpos[:3], s.data.qpos[3:7]
            a_exp = expert.expert_action(s.fields[s.subtask], grid, pos, quat, ecfg, geo, with_stop=lh)
            label = to_nav[a_exp]
            use_expert = jax.random.uniform(k_mix) < beta
            executed = jnp.where(use_expert, label, a_stu)
            s2 = nav.step(env, s, to_env[executed])
            rec = _Step(rgb[0], depth[0], label, ~s.done, executed, a_stu, use_expert, pos, quat, s.subtask)
            return (s2, c, executed), rec

        none = jnp.int32(ncfg.num_actions)  # "no previous action" before the first decision
        (s_t, _, _), rec = jax.lax.scan(body, (s0, c0, none), jax.random.split(key, t_max))
        return s_t.success, s_t.distance, rec

    batched = jax.vmap(one, in_axes=(None, 0, None, 0))

    @sim_jit  # physics + rendering: the simulation programs' CPU options (as closed_loop.make_rollout)
    def run(params, episodes: EpisodeInputs, beta, key: jax.Array) -> Rollout:  # noqa: ANN001
        b = episodes.start.shape[0]
        success, distance, rec = batched(params, episodes, jnp.asarray(beta, jnp.float32), jax.random.split(key, b))
        batch = {"ids": episodes.ids.astype(jnp.int32), "lang_mask": episodes.lang_mask.astype(bool),
                 "rgb": rec.rgb, "depth": rec.depth, "actions": rec.label, "valid": rec.valid}
        return Rollout(batch, rec.executed, rec.student, rec.from_expert, rec.pos, rec.quat, rec.subtask,
                       success, distance)

    return run


def rollout_stats(r: Rollout, num_actions: int) -> dict[str, jax.Array]:
    """Scalars of a rollout over its valid steps (jittable): ``n_valid``, ``expert_fraction``
    (executed actions that were the expert's), ``agreement`` (student == expert label),
    ``success`` (fraction of episodes), ``final_distance`` (mean, metres), ``label_counts``
    [A] (expert labels per navigator action)."""
    v = r.batch["valid"]
    n = jnp.sum(v.astype(jnp.int32))
    den = jnp.maximum(n, 1).astype(jnp.float32)

    def frac(m: jax.Array) -> jax.Array:
        return jnp.sum((m & v).astype(jnp.float32)) / den

    counts = jnp.sum(jax.nn.one_hot(r.batch["actions"], num_actions, dtype=jnp.int32) * v[..., None], axis=(0, 1))
    return {"n_valid": n, "expert_fraction": frac(r.from_expert), "agreement": frac(r.student == r.batch["actions"]),
            "success": jnp.mean(r.success.astype(jnp.float32)), "final_distance": jnp.mean(r.distance),
            "label_counts": counts}


def rollout_rows(r: Rollout, iteration: jax.Array | int, episode: jax.Array | None = None) -> dict[str, jax.Array]:
    """A rollout as buffer rows: :data:`TRAIN_KEYS` plus ``executed``, ``student``, ``from_expert``, ``pos``,
    ``quat``, ``subtask`` ([B, T, ...]), ``iteration`` [B] (the DAgger iteration that produced
    the episode) and ``episode`` [B] (its index in the episode pool, -1 if unknown)."""
    b = r.executed.shape[0]
    ep = jnp.full((b,), -1, jnp.int32) if episode is None else jnp.asarray(episode, jnp.int32)
    return {**r.batch, "executed": r.executed, "student": r.student, "from_expert": r.from_expert,
            "pos": r.pos, "quat": r.quat,
            "subtask": r.subtask, "iteration": jnp.full((b,), iteration, jnp.int32), "episode": ep}


# ---------------------------------------------------------------------------------------------
# Aggregation buffer
# ---------------------------------------------------------------------------------------------


class Buffer(NamedTuple):
    """Fixed-capacity episode table (see the module docstring)."""

    data: dict[str, jax.Array]  # leaves [C, ...] (rgb / depth in the frame dtype)
    size: jax.Array  # [] int32 rows holding an episode (min(seen, C)); rows >= size are zeros
    seen: jax.Array  # [] int32 episodes ever offered to the buffer

    @property
    def capacity(self) -> int:
        return int(next(iter(self.data.values())).shape[0])


def _store_dtype(key: str, dtype: Any, frame_dtype: str) -> Any:
    return jnp.dtype(frame_dtype) if key in FRAME_KEYS else dtype


def buffer_init(example: Mapping[str, Any], capacity: int, frame_dtype: str = "float32") -> Buffer:
    """An empty buffer of ``capacity`` rows shaped like ``example`` (a dict of arrays or
    ``ShapeDtypeStruct`` with a leading batch axis, e.g. :func:`rollout_rows` or a stored-data
    batch); rgb / depth are stored as ``frame_dtype``."""
    if frame_dtype not in FRAME_DTYPES:
        raise ValueError(f"frame_dtype={frame_dtype!r}: must be one of {list(FRAME_DTYPES)}")
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 1:
        raise ValueError(f"capacity={capacity!r}: must be an integer >= 1")
    data = {k: jnp.zeros((capacity, *v.shape[1:]), _store_dtype(k, v.dtype, frame_dtype))
            for k, v in example.items()}
    return Buffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def buffer_slots(seen: jax.Array, n: int, capacity: int, mode: str, key: jax.Array) -> jax.Array:
    """``[n]`` int32 slot of each of ``n`` episodes offered after ``seen`` (``capacity`` means
    dropped), inserted as if one after another: of several episodes drawing one slot only the
    last keeps it (jittable; ``n``, ``capacity``, ``mode`` static)."""
    order = seen + jnp.arange(n, dtype=jnp.int32)  # [n] 0-based offer number of each episode
    if mode == "ring":
        slots = order % capacity
    elif mode == "reservoir":
        r = jax.random.randint(key, (n,), 0, order + 1)  # uniform in [0, order]
        slots = jnp.where(order < capacity, order, jnp.where(r < capacity, r, capacity))
    else:
        raise ValueError(f"mode={mode!r}: must be one of {list(BUFFER_MODES)}")
    i = jnp.arange(n)
    overwritten = jnp.any((slots[None, :] == slots[:, None]) & (i[None, :] > i[:, None]), axis=1)  # [n]
    return jnp.where(overwritten, capacity, slots).astype(jnp.int32)


def _buffer_add(buf: Buffer, rows: Mapping[str, jax.Array], key: jax.Array, mode: str) -> Buffer:
    """``(buffer, rows [n, ...], key, mode) -> buffer`` with the ``n`` episodes inserted
    (reservoir or ring, see the module docstring; ``key`` draws the reservoir slots)."""
    if set(rows) != set(buf.data):
        raise ValueError(f"buffer_add: rows have keys {sorted(rows)}, the buffer {sorted(buf.data)}")
    n = int(next(iter(rows.values())).shape[0])
    c = buf.capacity
    slots = buffer_slots(buf.seen, n, c, mode, key)
    data = {k: v.at[slots].set(rows[k].astype(v.dtype), mode="drop") for k, v in buf.data.items()}
    seen = buf.seen + n
    return Buffer(data, jnp.minimum(seen, c).astype(jnp.int32), seen)


# the buffer is donated: updated in place on accelerators (do not reuse the argument)
buffer_add = jax.jit(_buffer_add, static_argnames=("mode",), donate_argnums=(0,))


def buffer_sample(buf: Buffer, key: jax.Array, n: int) -> dict[str, jax.Array]:
    """``n`` episodes drawn uniformly with replacement from the filled rows (jittable); frames
    back in float32. From an empty buffer every step is invalid (zero loss)."""
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(buf.size, 1))
    out = {k: (v[idx].astype(jnp.float32) if k in FRAME_KEYS else v[idx]) for k, v in buf.data.items()}
    if "valid" in out:
        out["valid"] = out["valid"] & (buf.size > 0)
    return out


def buffer_from_arrays(arrays: Any, frame_dtype: str = "float32", chunk: int = 64) -> Buffer:
    """A full buffer holding stored expert episodes: ``arrays`` is a
    ``vln_jax.train.data.EpisodeArrays`` (preprocessed ``chunk`` episodes at a time straight
    into the buffer's ``frame_dtype``, so no float32 copy of the whole set is held) or a dict
    with :data:`TRAIN_KEYS` ([N, ...] numpy)."""
    if isinstance(arrays, Mapping):
        src = arrays
        missing = [k for k in TRAIN_KEYS if k not in src]
        if missing:
            raise ValueError(f"buffer_from_arrays: missing {missing} (need {list(TRAIN_KEYS)})")
        n = int(np.shape(src["ids"])[0])
    else:
        n = len(arrays)
        src = None
    if n < 1:
        raise ValueError("buffer_from_arrays: no episodes")
    if src is None:
        host: dict[str, np.ndarray] = {}
        for a in range(0, n, chunk):
            b = arrays.batch(np.arange(a, min(a + chunk, n)))
            for k in TRAIN_KEYS:
                if k not in host:
                    host[k] = np.empty((n,) + b[k].shape[1:], _store_dtype(k, b[k].dtype, frame_dtype))
                host[k][a:a + len(b[k])] = b[k]
        src = host
    data = {k: jnp.asarray(np.asarray(src[k])).astype(_store_dtype(k, np.asarray(src[k]).dtype, frame_dtype))
            for k in TRAIN_KEYS}
    data["valid"] = data["valid"].astype(bool)
    data["lang_mask"] = data["lang_mask"].astype(bool)
    return Buffer(data, jnp.asarray(n, jnp.int32), jnp.asarray(n, jnp.int32))


def buffer_bytes(capacity: int, t: int, ncfg: NavigatorConfig, frame_dtype: str = "float32") -> int:
    """Bytes of a buffer's frames: ``capacity * t * (h*w*3 + dh*dw) * itemsize``."""
    vc = ncfg.vision
    px = vc.image_height * vc.image_width * 3 + vc.depth_height * vc.depth_width
    return int(capacity) * int(t) * px * jnp.dtype(frame_dtype).itemsize


def buffer_file_bytes(capacity: int, t: int, ncfg: NavigatorConfig, frame_dtype: str = "float32") -> int:
    """Array bytes of a DAgger buffer's :data:`BUFFER_FILE` (the zip / npy headers add under
    1 KiB per array): the frames (:func:`buffer_bytes`) plus per episode ``46 * t`` (actions,
    valid, executed, student, from_expert, subtask, pos [t, 3], quat [t, 4]), ``5 * L`` (ids,
    lang_mask) and 8 (iteration, episode), plus the two int32 counters."""
    per_episode = 46 * int(t) + 5 * ncfg.language.max_len + 8
    return buffer_bytes(capacity, t, ncfg, frame_dtype) + int(capacity) * per_episode + 8


def _buffer_entries(buf: Buffer) -> list[tuple[str, jax.Array]]:
    """``(name in the .npz, array)`` of every buffer array, the data keys sorted."""
    return [(f"data/{k}", buf.data[k]) for k in sorted(buf.data)] + [("size", buf.size), ("seen", buf.seen)]


def _stored_dtype(dtype: Any) -> np.dtype:
    """The dtype an array is written with: bfloat16 as its uint16 bits (no pickle needed)."""
    return np.dtype(np.uint16) if np.dtype(dtype) == jnp.bfloat16 else np.dtype(dtype)


def buffer_layout(buf: Buffer) -> dict[str, dict[str, Any]]:
    """``{name: {"shape", "dtype"}}`` of every array of ``buf`` as :func:`write_buffer` names them
    (the dtype in memory; recorded in the checkpoint's manifest)."""
    return {n: {"shape": [int(d) for d in a.shape], "dtype": np.dtype(a.dtype).name} for n, a in _buffer_entries(buf)}


def write_buffer(buf: Buffer, path: str) -> None:
    """Write ``buf`` to ``path`` as an uncompressed ``.npz`` (see the module docstring), one
    array copied to the host at a time. Not atomic by itself: ``checkpoint.save`` calls it in
    the checkpoint's temporary folder."""
    with open(path, "wb") as f, zipfile.ZipFile(f, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, leaf in _buffer_entries(buf):
            a = np.asarray(jax.device_get(leaf), order="C")  # [C, ...] or []
            a = a.view(_stored_dtype(a.dtype))
            with zf.open(f"{name}.npy", "w", force_zip64=True) as entry:
                np.lib.format.write_array(entry, a, allow_pickle=False)


def read_buffer(path: str, template: Buffer) -> Buffer:
    """The buffer :func:`write_buffer` wrote to ``path``, on the device; every array's name,
    shape and dtype checked against ``template`` (a :class:`Buffer` of arrays or
    ``ShapeDtypeStruct``) and the counters for consistency. Raises :class:`CheckpointError`
    naming the file and what is wrong (never unpickles)."""
    where = f"{os.path.basename(path)} in {os.path.dirname(path)}"
    want = dict(_buffer_entries(template))
    out: dict[str, jax.Array] = {}
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{where}: not a .npz (zip) file (truncated or corrupt)")
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            missing, unexpected = sorted(set(want) - names), sorted(names - set(want))
            if missing or unexpected:
                raise CheckpointError(f"{where}: arrays differ from this run's buffer: missing {missing}, "
                                      f"unexpected {unexpected}")
            for name, t in want.items():
                a = z[name]
                shape, dtype = tuple(int(d) for d in t.shape), _stored_dtype(t.dtype)
                if a.shape != shape or a.dtype != dtype:
                    raise CheckpointError(f"{where}: {name} is {a.dtype}{list(a.shape)}, this run's buffer "
                                          f"needs {dtype}{list(shape)}")
                out[name] = jnp.asarray(a.view(t.dtype))
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise CheckpointError(f"{where}: cannot be read ({type(e).__name__}: {e})") from e
    size, seen, c = int(out["size"]), int(out["seen"]), template.capacity
    if not (0 <= size <= c and size == min(seen, c)):
        raise CheckpointError(f"{where}: inconsistent counters size={size}, seen={seen} for capacity {c}")
    data = {k[len("data/"):]: v for k, v in out.items() if k.startswith("data/")}
    return Buffer(data, out["size"], out["seen"])


# ---------------------------------------------------------------------------------------------
# Training steps
# ---------------------------------------------------------------------------------------------

_STAT_KEYS = ("loss", "accuracy", "n_valid", "grad_norm", "clip_scale", "lr", "update_norm", "param_norm")


def train_on_batch(params, opt_state: optim.OptState, b: Mapping[str, jax.Array], key: jax.Array,
                   ncfg: NavigatorConfig, ocfg: OptimConfig):  # noqa: ANN001, ANN201
    """One teacher-forced step on a batch in :data:`TRAIN_KEYS` layout (jittable):
    ``(params, opt_state, stats)``; the loop's step (dropout keys from ``key``; episodes mirrored
    with probability ``ocfg.mirror``, ``vln_jax.train.mirror``)."""
    b = mirror.augment(b, jax.random.fold_in(key, mirror.KEY_STREAM), ocfg.mirror, ocfg.mirror_token_pairs)

    def loss_fn(p):  # noqa: ANN001, ANN202
        logits = _batch_logits(p, b, ncfg, key, deterministic=False)  # [B, T, A]
        out = masked_cross_entropy(logits, b["actions"], b["valid"], class_weight_array(ocfg.class_weights))
        return out["loss"], out

    (_, out), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
    params, opt_state, st = optim.update(grads, opt_state, params, ocfg, decay_mask(params))
    return params, opt_state, {"loss": out["loss"], "accuracy": out["accuracy"], "n_valid": out["n_valid"], **st}


batch_step = jax.jit(train_on_batch, static_argnames=("ncfg", "ocfg"))


@functools.partial(jax.jit, static_argnames=("ncfg", "ocfg", "batch_size"))
def buffer_step(params, opt_state: optim.OptState, buf: Buffer, key: jax.Array, ncfg: NavigatorConfig,
                ocfg: OptimConfig, batch_size: int):  # noqa: ANN001, ANN201
    """One train step on ``batch_size`` episodes sampled from ``buf``: ``(params, opt_state, stats)``."""
    k_s, k_d = jax.random.split(key)
    b = buffer_sample(buf, k_s, batch_size)
    return train_on_batch(params, opt_state, train_view(b, ncfg), k_d, ncfg, ocfg)


def train_from_buffer(params, opt_state: optim.OptState, buf: Buffer, key: jax.Array, ncfg: NavigatorConfig,
                      ocfg: OptimConfig, steps: int, batch_size: int):  # noqa: ANN001, ANN201
    """``steps`` :func:`buffer_step` calls, each on a fresh minibatch (keys ``split(key, steps)``):
    ``(params, opt_state, stats)`` with every stat ``[steps]``, all on the device.

    The steps are dispatched one by one from Python (asynchronously: no host round trip), not
    scanned: a ``lax.scan`` over steps puts the navigator's time scan and its gradient inside a
    second loop, and on the CPU that ran each step 10x slower at T = 40 and 15x at T = 160
    decisions than the same step alone (NOTES.md, session 18)."""
    stats = []
    for k in jax.random.split(key, steps):
        params, opt_state, st = buffer_step(params, opt_state, buf, k, ncfg, ocfg, batch_size)
        stats.append(st)
    return params, opt_state, jax.tree.map(lambda *xs: jnp.stack(xs), *stats)


_sample_jit = jax.jit(buffer_sample, static_argnames=("n",))


def supervised_batch(source: Any, key: jax.Array, batch_size: int,
                     vision: Any) -> tuple[dict[str, jax.Array], jax.Array]:
    """A minibatch of stored expert episodes for a supervised step, and its dropout key:
    ``(batch in TRAIN_KEYS layout, key)``. ``source``: a :class:`Buffer`
    (:func:`buffer_from_arrays`, every episode on the device) or a
    ``vln_jax.train.data.EpisodeArrays`` (raw frames on the host or re-rendered per batch,
    preprocessed on the device per batch: no device memory for the stored set). Both draw the
    same ``batch_size`` indices uniformly with replacement from ``key``, so they give the same
    batch for the same episodes."""
    k_s, k_d = jax.random.split(key)
    if isinstance(source, Buffer):
        b = _sample_jit(source, k_s, batch_size)
        return {k: b[k] for k in TRAIN_KEYS}, k_d
    idx = np.asarray(jax.random.randint(k_s, (batch_size,), 0, max(len(source), 1)))
    return data_mod.prepare_batch(source.raw_batch(idx), vision), k_d


@functools.partial(jax.jit, static_argnames=("ncfg", "rows"))
def buffer_eval(params, buf: Buffer, ncfg: NavigatorConfig, rows: int) -> dict[str, jax.Array]:  # noqa: ANN001
    """Deterministic teacher-forced pass over the first ``rows`` rows of ``buf``: masked CE /
    accuracy over their valid steps below ``buf.size`` (``loss``, ``accuracy``, ``n_valid``)
    and the ``logits [rows, T, A]``."""
    b = {k: (v[:rows].astype(jnp.float32) if k in FRAME_KEYS else v[:rows]) for k, v in train_view(buf.data, ncfg).items()}
    valid = b["valid"] & (jnp.arange(rows) < buf.size)[:, None]
    logits = _batch_logits(params, b, ncfg, jax.random.key(0), deterministic=True)
    out = masked_cross_entropy(logits, b["actions"], valid)
    return {"loss": out["loss"], "accuracy": out["accuracy"], "n_valid": out["n_valid"], "logits": logits}


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------


def pick_from_inputs(batch: int) -> Callable[[EpisodeInputs, jax.Array], tuple[EpisodeInputs, jax.Array]]:
    """A ``pick`` for :func:`train` when the pool is an :class:`EpisodeInputs` with a leading
    episode axis N: ``batch`` distinct episodes (with replacement if N < batch), uniformly."""

    def pick(pool: EpisodeInputs, key: jax.Array) -> tuple[EpisodeInputs, jax.Array]:
        n = int(pool.start.shape[0])
        idx = jax.random.choice(key, n, (batch,), replace=n < batch).astype(jnp.int32)
        return jax.tree.map(lambda x: x[idx], pool), idx

    return pick


def _to_host(tree: Any) -> dict[str, Any]:
    out = {}
    for k, v in jax.device_get(tree).items():
        v = np.asarray(v)
        out[k] = v.tolist() if v.ndim else (int(v) if np.issubdtype(v.dtype, np.integer) else float(v))
    return out


def _train_record(st: dict[str, Any]) -> dict[str, Any]:
    """Per-phase training scalars from stats of one step or ``[K]`` steps: means, but ``n_valid``
    summed over the steps, and the first / last step's loss."""
    rec = {}
    for k in _STAT_KEYS:
        v = np.asarray(st[k], np.float64).reshape(-1)
        rec[k] = float(np.mean(v)) if k != "n_valid" else int(np.sum(v))
    loss = np.asarray(st["loss"], np.float64).reshape(-1)
    rec["loss_first"], rec["loss_last"] = float(loss[0]), float(loss[-1])
    return rec


def plot_losses(path: str, recs: list[dict[str, Any]]) -> None:
    """Training loss per phase kind against optimiser updates (and the rollout agreement)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    for kind, style in (("supervised", "-"), ("dagger", "o-"), ("imitation", "s-")):
        rs = [r for r in recs if r["kind"] == kind]
        if rs:
            ax.plot([r["updates"] for r in rs], [r["loss"] for r in rs], style, label=kind, markersize=3)
    ax.set_xlabel("optimiser updates")
    ax.set_ylabel("cross-entropy (expert labels)")
    ax.legend()
    ro = [r for r in recs if r["kind"] in ("dagger", "imitation")]
    if ro:
        ax2.plot([r["updates"] for r in ro], [r["agreement"] for r in ro], "o-", label="student == expert")
        ax2.plot([r["updates"] for r in ro], [r["beta"] for r in ro], "--", label="beta")
        ax2.plot([r["updates"] for r in ro], [r["success"] for r in ro], "s-", label="rollout success")
        ax2.set_ylim(-0.05, 1.05)
        ax2.legend()
    ax2.set_xlabel("optimiser updates")
    ax2.set_title("on-policy rollouts")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


class RunState(NamedTuple):
    """Everything :func:`train`'s loop carries from one phase to the next (a checkpoint)."""

    params: Any  # navigator params
    opt_state: optim.OptState
    buffer: Buffer | None  # the aggregation buffer (None before the first DAgger phase)
    rng: jax.Array  # typed key of the run: phase n's key is fold_in(rng, n)
    phase: int  # phases done
    records: list[dict[str, Any]]  # the log records of phases 1..phase


def _write_records(path: str, recs: list[dict[str, Any]]) -> None:
    """JSON lines, one record each, written atomically (temp file + rename)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in recs)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _read_records(path: str) -> list[dict[str, Any]]:
    try:
        with open(path) as f:
            return [json.loads(ln) for ln in f if ln.strip()]
    except (OSError, ValueError) as e:
        raise CheckpointError(f"{os.path.basename(path)}: cannot be read ({e}) in {os.path.dirname(path)}") from e


def save_state(ckpt_dir: str, state: RunState, run_cfg: dict[str, Any], schedule: str) -> str:
    """Checkpoint ``state`` as step ``state.phase`` (see the module docstring); returns its folder."""
    extra = {"rng": np.asarray(jax.random.key_data(state.rng)), "phase": state.phase,
             "updates": int(jax.device_get(state.opt_state.step)), "schedule": schedule,
             "buffer": None if state.buffer is None else buffer_layout(state.buffer)}
    files: dict[str, Callable[[str], None]] = {LOG_FILE: lambda p: _write_records(p, state.records)}
    if state.buffer is not None:
        files[BUFFER_FILE] = functools.partial(write_buffer, state.buffer)
    return checkpoint.save(ckpt_dir, state.phase, state.params, state.opt_state, run_cfg, extra,
                           keep=CKPT_KEEP, attachments=files)


def _resumable_part(cfg: Mapping[str, Any]) -> dict[str, Any]:
    """A run config without :data:`RESUMABLE_FIELDS` (JSON types, as read back from disk)."""
    d = json.loads(json.dumps(cfg, default=str))
    for f in RESUMABLE_FIELDS:
        d.get("dagger", {}).pop(f, None)
    if "dagger" in d:  # the value in checkpoints written before the field existed
        d["dagger"].setdefault("matmul_precision", None)
    if "optim" in d:  # the same (session 42: unweighted before the field existed)
        d["optim"].setdefault("class_weights", None)
        d["optim"].setdefault("mirror", 0.0)  # session 45: no mirror augmentation before the field
        d["optim"].setdefault("mirror_token_pairs", [])
    if isinstance(d.get("navigator"), dict):  # session 43: no previous-action input before the field
        d["navigator"].setdefault("prev_action", False)
        d["navigator"].setdefault("prev_action_feed", "all")  # session 44: every action before the field
    return d


def check_resume_config(saved: Mapping[str, Any], current: Mapping[str, Any], path: str) -> None:
    """Refuse to resume the checkpoint ``path`` under another run config: a
    :class:`CheckpointError` naming every differing field (all but :data:`RESUMABLE_FIELDS`
    must be equal)."""
    try:
        checkpoint.check_config(_resumable_part(saved), _resumable_part(current), keys=())
    except CheckpointError as e:
        detail = str(e).split(": ", 1)[-1]
        raise CheckpointError(
            f"{path}: cannot resume this DAgger run with another config ({detail}); rerun with the "
            f"checkpoint's settings (only dagger.{' / dagger.'.join(RESUMABLE_FIELDS)} may change) or "
            f"use another out_dir") from None


def load_state(path: str, params_template: Any, opt_template: Any,
               buffer_template: Callable[[], Buffer]) -> RunState:
    """The :class:`RunState` of the checkpoint folder ``path`` (every file verified: a truncated
    or corrupt one raises a :class:`CheckpointError` naming it). ``buffer_template()``: the
    run's buffer as ``ShapeDtypeStruct`` (called only when the checkpoint holds one)."""
    held = checkpoint.attachments(path)
    if LOG_FILE not in held:
        raise CheckpointError(f"{path}: no {LOG_FILE} in it (written before DAgger runs could resume): "
                              f"use another out_dir")
    log_path = checkpoint.attachment(path, LOG_FILE)
    buf_path = checkpoint.attachment(path, BUFFER_FILE) if BUFFER_FILE in held else None
    params, opt_state, _, extra = checkpoint.load(path, params_template, opt_template)
    phase = int(extra["phase"])
    records = _read_records(log_path)
    logged = [r.get("phase") for r in records]
    if logged != list(range(1, phase + 1)):
        raise CheckpointError(f"{LOG_FILE} in {path}: {len(logged)} records of phases {logged[:4]}"
                              f"{' ...' if len(logged) > 4 else ''}, expected phases 1..{phase}")
    if (buf_path is None) != (extra.get("buffer") is None):
        raise CheckpointError(f"{path}: its manifest and its files disagree on whether it holds {BUFFER_FILE}")
    buf = None if buf_path is None else read_buffer(buf_path, buffer_template())
    rng = jax.random.wrap_key_data(jnp.asarray(extra["rng"]))
    return RunState(params, opt_state, buf, rng, phase, records)


# (id(env), settings, pick) -> (env, jitted phase rollout); env held so its id stays its own
_PHASE_ROLLOUTS: dict[tuple[Any, ...], tuple[nav.NavEnv, Callable]] = {}


def phase_rollout(env: nav.NavEnv, ncfg: NavigatorConfig, ecfg: expert.ExpertConfig, decisions: int | None,
                  student: str, temperature: float, pick: Callable,
                  matmul_precision: str | None = None) -> Callable:
    """``jit((params, pool, beta, iteration, key) -> (buffer rows [B, ...], rollout stats))``:
    ``pick`` the episodes, one mixture rollout (:func:`make_mixture_rollout`), its
    :func:`rollout_rows` and :func:`rollout_stats`. One per (env object, settings, ``pick``) in
    a process (the last few kept), so a repeated or resumed :func:`train` in the same process
    compiles no new rollout."""
    key = (id(env), ncfg, ecfg, decisions, student, temperature, pick, matmul_precision)
    hit = _PHASE_ROLLOUTS.get(key)
    if hit is not None and hit[0] is env:
        return hit[1]
    rollout = make_mixture_rollout(env, ncfg, ecfg, decisions, student, temperature, matmul_precision)
    a = ncfg.num_actions

    @sim_jit
    def roll(params, pool, beta, iteration, key):  # noqa: ANN001, ANN202
        k_pick, k_roll = jax.random.split(key)
        eps, idx = pick(pool, k_pick)
        r = rollout(params, eps, beta, k_roll)
        return rollout_rows(r, iteration, idx), rollout_stats(r, a)

    while len(_PHASE_ROLLOUTS) >= 4:
        _PHASE_ROLLOUTS.pop(next(iter(_PHASE_ROLLOUTS)))
    _PHASE_ROLLOUTS[key] = (env, roll)
    return roll


def _run_phase(ph: Phase, n: int, st: RunState, roll: Callable, pool: Any, supervised: Any,
               dcfg: DaggerConfig, ncfg: NavigatorConfig, ocfg: OptimConfig) -> tuple[RunState, dict[str, Any]]:
    """Phase ``n`` (1-based) of the plan: the state after it (its ``records`` not yet holding
    phase n's) and phase n's log record."""
    key = jax.random.fold_in(st.rng, n)
    k_roll, k_add, k_train = jax.random.split(key, 3)
    params, opt_state, buf = st.params, st.opt_state, st.buffer
    rec: dict[str, Any] = {"kind": ph.kind, "phase": n, "index": ph.index, "beta": ph.beta}
    steps_scope = precision.matmul_precision_scope(dcfg.matmul_precision)  # the gradient steps
    if ph.kind == "supervised":
        batch, k_d = supervised_batch(supervised, k_train, dcfg.batch_size, ncfg.vision)
        with steps_scope():
            params, opt_state, stats = batch_step(params, opt_state, batch, k_d, ncfg, ocfg)
        rec.update(_train_record(jax.device_get(stats)))
    else:
        rows, rst = roll(params, pool, ph.beta, ph.index, k_roll)
        if ph.kind == "dagger":
            if buf is None:
                buf = buffer_init(rows, dcfg.buffer_capacity, dcfg.frame_dtype)
            buf = buffer_add(buf, rows, k_add, dcfg.buffer_mode)
            with steps_scope():
                params, opt_state, stats = train_from_buffer(params, opt_state, buf, k_train, ncfg, ocfg,
                                                             dcfg.train_steps, dcfg.batch_size)
            rec["buffer_size"] = int(jax.device_get(buf.size))
        else:  # imitation: one step on the fresh rollout itself
            batch = train_view(rows, ncfg)
            with steps_scope():
                params, opt_state, stats = batch_step(params, opt_state, batch, k_train, ncfg, ocfg)
        rec.update(_train_record(jax.device_get(stats)))
        rec.update({f"rollout_{k}" if k == "n_valid" else k: v for k, v in _to_host(rst).items()})
    rec["updates"] = int(jax.device_get(opt_state.step))
    return RunState(params, opt_state, buf, st.rng, n, st.records), rec


def train(
    dcfg: DaggerConfig,
    ncfg: NavigatorConfig,
    ocfg: OptimConfig,
    env: nav.NavEnv,
    pool: Any,
    pick: Callable[[Any, jax.Array], tuple[EpisodeInputs, jax.Array]],
    out_dir: str,
    *,
    ecfg: expert.ExpertConfig | None = None,
    supervised: Buffer | data_mod.EpisodeArrays | None = None,
    params: Any = None,
    run_config: dict[str, Any] | None = None,
    vocab: str | None = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or resume) ``plan(dcfg)`` and write ``out_dir``: ``config.json``, ``log.jsonl`` (one
    record per phase), ``loss.png``, ``checkpoints/`` (every ``ckpt_every`` phases, at the end
    and on SIGTERM; step = phase number; loadable with ``loop.load_navigator`` when
    ``run_config`` carries the ``vocab`` fingerprint and ``out_dir/vocab.txt`` exists:
    ``vocab``, a vocab file copied there once the resume check passed).

    ``pool``: a pytree of episodes on the device; ``pick(pool, key) -> (EpisodeInputs
    [rollout_batch], pool indices [rollout_batch])`` is traced into the rollout (e.g.
    :func:`pick_from_inputs`, or ``eval.episodes.gather`` on its tables). ``supervised``: the
    stored expert data (an ``EpisodeArrays``, or a device :func:`buffer_from_arrays`; see
    :func:`supervised_batch`), needed by the alternating / two-stage schedules. ``params``:
    initial navigator params (default ``navigator.init``).

    An ``out_dir`` with checkpoints is resumed from the newest (see "Checkpoints and resume" in
    the module docstring; another config raises a ``CheckpointError`` naming the field).
    SIGTERM finishes the current phase, checkpoints it and raises
    ``interrupt.TrainingStopped``; rerunning resumes there.

    Returns ``{"params", "opt_state", "buffer", "history", "resumed_from"}`` (the checkpoint
    folder resumed, or None)."""
    if dcfg.needs_supervised and supervised is None:
        raise ValueError(f"dagger.schedule={dcfg.schedule!r} takes supervised steps: pass the stored "
                         f"expert data as supervised=<EpisodeArrays> (shard_data.encode_native)")
    if ocfg.class_weights is not None:  # one weight per navigator action
        check_class_weights(ocfg.class_weights, "optim.class_weights", ncfg.num_actions)
    if ocfg.mirror > 0 and vocab is not None:  # the instruction words a mirrored episode swaps (as loop.train)
        ocfg = dataclasses.replace(ocfg, mirror_token_pairs=mirror.token_pairs(Tokenizer.from_vocab(vocab).vocab))
    ckpt_dir = os.path.join(out_dir, "checkpoints")
    log_path = os.path.join(out_dir, LOG_FILE)
    ecfg = ecfg or expert.ExpertConfig()
    t_dec = default_decisions(env.cfg) if dcfg.decisions is None else dcfg.decisions
    run_cfg = {"navigator": dataclasses.asdict(ncfg), "optim": dataclasses.asdict(ocfg),
               "dagger": dataclasses.asdict(dcfg), "nav": dataclasses.asdict(env.cfg),
               "expert": dataclasses.asdict(ecfg), "decisions": t_dec, **(run_config or {})}
    phases = plan(dcfg)
    resume = checkpoint.latest(ckpt_dir) if os.path.isdir(ckpt_dir) else None
    if resume is not None:  # the configs first: a differing field is named before any array is read
        with open(os.path.join(resume, checkpoint.CONFIG_FILE)) as f:  # verified by latest
            check_resume_config(json.load(f), run_cfg, resume)
    roll = phase_rollout(env, ncfg, ecfg, dcfg.decisions, dcfg.student, dcfg.temperature, pick,
                         dcfg.matmul_precision)
    os.makedirs(out_dir, exist_ok=True)
    if vocab is not None:
        shards.copy_file(vocab, os.path.join(out_dir, "vocab.txt"))
    with open(os.path.join(out_dir, "config.json"), "w") as f:
        json.dump(run_cfg, f, indent=2, sort_keys=True, default=str)

    init_key, rng = jax.random.split(jax.random.key(dcfg.seed))
    if resume is None:
        if params is None:
            params = navigator.init(init_key, ncfg)
        st = RunState(params, optim.init(params, ocfg), None, rng, 0, [])
    else:
        p_t = jax.eval_shape(lambda k: navigator.init(k, ncfg), init_key) if params is None else params
        o_t = jax.eval_shape(lambda p: optim.init(p, ocfg), p_t)

        def buffer_template() -> Buffer:  # the rollout traced, not compiled
            rows_t, _ = jax.eval_shape(roll, p_t, pool, 1.0, 0, jax.random.key(0))
            return jax.eval_shape(lambda r: buffer_init(r, dcfg.buffer_capacity, dcfg.frame_dtype), rows_t)

        st = load_state(resume, p_t, o_t, buffer_template)
        if st.phase > len(phases):
            raise CheckpointError(f"{resume}: at phase {st.phase}, beyond the {len(phases)} phases of "
                                  f"dagger.iterations={dcfg.iterations}")
        log(f"resumed from {resume} at phase {st.phase} of {len(phases)}")
    _write_records(log_path, st.records)  # a resumed log: exactly the checkpoint's phases
    counts = optim.param_counts(st.params, decay_mask(st.params))
    log(f"params: {counts['decayed']} decayed ({counts['decayed_tensors']} tensors), "
        f"{counts['not_decayed']} not decayed ({counts['not_decayed_tensors']} tensors)")
    if any(p.kind == "dagger" for p in phases):
        log(f"buffer: {dcfg.buffer_capacity} episodes x {t_dec} decisions, "
            f"{buffer_bytes(dcfg.buffer_capacity, t_dec, ncfg, dcfg.frame_dtype) / 2**30:.2f} GiB of frames "
            f"({dcfg.frame_dtype}), mode {dcfg.buffer_mode}")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(phases), initial=st.phase, desc=f"{dcfg.schedule}", dynamic_ncols=True)

    with open(log_path, "a") as logf, StopOnSignal() as stop:
        for n in range(st.phase + 1, len(phases) + 1):
            ph = phases[n - 1]
            t0 = time.perf_counter()
            st, rec = _run_phase(ph, n, st, roll, pool, supervised, dcfg, ncfg, ocfg)
            rec["seconds"] = time.perf_counter() - t0
            st.records.append(rec)
            logf.write(json.dumps(rec) + "\n")
            logf.flush()
            if bar is not None:
                bar.update(1)
                post = {"loss": f"{rec['loss']:.4f}"}
                if ph.beta is not None:
                    post.update(beta=f"{ph.beta:.3f}", agree=f"{rec['agreement']:.3f}")
                bar.set_postfix(post)
            due = (dcfg.ckpt_every and n % dcfg.ckpt_every == 0) or n == len(phases)
            saved = save_state(ckpt_dir, st, run_cfg, dcfg.schedule) if due else None
            if stop.requested and n < len(phases):  # SIGTERM: keep phase n, stop
                if bar is not None:
                    bar.close()
                raise TrainingStopped(n, saved or save_state(ckpt_dir, st, run_cfg, dcfg.schedule),
                                      stop.signum or signal.SIGTERM)
    if bar is not None:
        bar.close()
    plot_losses(os.path.join(out_dir, "loss.png"), st.records)
    return {"params": st.params, "opt_state": st.opt_state, "buffer": st.buffer, "history": st.records,
            "resumed_from": resume}
