"""The closed-loop evaluation run behind ``python -m experiments.evaluate``.

:func:`evaluate` (``EvalConfig``): checks the request (split vs the dataset's task, the
checkpoint's action space vs the task mode, an empty split, evaluation houses that overlap the
checkpoint's training houses for ``unseen``) before any heavy work; then rebuilds the houses
and goal fields (:mod:`vln_jax.eval.episodes`), runs the jitted rollout
(:func:`closed_loop.make_rollout`) in batches of ``batch`` episodes for every camera mount
asked, computes the metrics per episode (:mod:`vln_jax.eval.report`), and writes under ``out``:

    config.json     the full config (eval, dataset, nav env, checkpoint run config, policy)
    results.json    summary + breakdowns, the recorded expert on the same episodes, per-episode
                    rows, house overlap, timing, notes
    results.md      the table
    maps/ep_<index>_<mount>.png     expert (dataset) vs agent paths, first ``maps`` episodes
    videos/ep_<index>_<mount>.mp4   RGB | depth | map | action probabilities, first ``videos``
    attention/ep_<index>_<mount>.png  (navigator) state->instruction / state->visual attention
                    and action probabilities, recorded by the metrics rollout while a batch's
                    attention is <= 64 MB, else from a rerun of those episodes with attention

Training houses of a checkpoint are read from its run config (``TRAIN_HOUSE_KEYS``); a config
that records none makes the overlap unknown (said in the report), never guessed.
"""

from __future__ import annotations

import dataclasses
import glob
import hashlib
import json
import os
import time
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax import config as C
from vln_jax.config import ConfigError, _check_choice, _check_int
from vln_jax.data import shards as S
from vln_jax.eval import closed_loop as cl
from vln_jax.eval import episodes as E
from vln_jax.eval import report as R
from vln_jax.eval.episodes import EvalError
from vln_jax.model import navigator
from vln_jax.nav import env as nav
from vln_jax.precision import check_matmul_precision
from vln_jax.sim_jit import sim_jit
from vln_jax.world import camera
from vln_jax.world.scene_arrays import index as index_scene

AGENTS = ("navigator", "random", "forward", "oracle", "stop")  # stop: long-horizon only (the stand-still floor)
SPLITS = ("seen", "unseen", "long_horizon")
DEFAULT_POLICY = "data/policies/go2_joystick/policy.npz"
# the policies --policy auto chooses among by the dataset's policy_sha256 (the shipped one and the
# earlier ones kept for the datasets they generated, e.g. data/policies/go2_joystick_35.7M)
POLICY_GLOB = "data/policies/*/policy.npz"
# where a run config records the houses of its training split (vln_jax.train.loop, native data)
TRAIN_HOUSE_KEYS = (("train", "train_house_seeds"),)
VAL_HOUSE_KEYS = (("train", "val_house_seeds"),)
POLICY_NOTE = ("Locomotion policy {name} (sha256 {sha}): its tracking error and falls per navigation command "
               "are measured by `python -m experiments.benchmark locomotion` (bench/results/locomotion_quality_*.json).")


@dataclass(frozen=True)
class EvalConfig:
    SECTION = "eval"
    data: str = ""  # native dataset folder of evaluation episodes
    split: str = "unseen"  # one of SPLITS
    agent: str = "navigator"  # one of AGENTS ("navigator" needs checkpoint)
    checkpoint: str = ""  # checkpoint folder, or a run folder (its checkpoints/best, else the latest)
    episodes: int = 1000  # the first N episodes of the dataset
    batch: int = 64  # episodes rolled out together
    out: str = "out/eval"
    videos: int = 2  # episode videos (and attention plots) of the first K episodes per mount
    maps: int = 4  # top-down maps of the first M episodes per mount
    mounts: tuple[str, ...] = ()  # camera mounts to evaluate ("head", "mast"); () = the dataset's
    policy: str = "auto"  # locomotion policy .npz, "standing", or "auto" (the dataset's: standing or the shipped)
    vocab: str = ""  # the checkpoint's vocab.txt (default: found next to the checkpoint / its run)
    seed: int = 0  # rng of the random agent
    bank: str = ""  # native training dataset of a memory navigator's long-term bank ("" = no bank)
    bank_episodes: int = 256  # the bank's episodes (the first N in the checkpoint's training houses)
    bank_capacity: int = 4096  # K bank entries (evenly spaced valid steps)
    # the navigator's matmul / conv precision inside the rollout (vln_jax.precision); None: the
    # process default (the runner's "highest"); physics and rendering always keep the default
    matmul_precision: str | None = None

    def __post_init__(self) -> None:
        _check_choice(self, "split", SPLITS)
        _check_choice(self, "agent", AGENTS)
        _check_int(self, "episodes", 1, 10**8)
        _check_int(self, "batch", 1, 1 << 16)
        _check_int(self, "videos", 0, 1000)
        _check_int(self, "maps", 0, 10000)
        _check_int(self, "seed", 0, 2**31 - 1)
        _check_int(self, "bank_episodes", 1, 10**6)
        _check_int(self, "bank_capacity", 1, 1 << 20)
        check_matmul_precision(self.matmul_precision, "eval.matmul_precision")
        if self.matmul_precision is not None and self.agent != "navigator":
            raise ConfigError(f"eval.matmul_precision={self.matmul_precision!r}: only the navigator agent has "
                              f"matmuls to scope (agent={self.agent!r})")
        if self.bank and self.agent != "navigator":
            raise ConfigError(f"eval.bank={self.bank!r}: only a memory navigator checkpoint uses a long-term "
                              f"bank (agent={self.agent!r})")
        if not isinstance(self.mounts, tuple) or any(m not in C.CAMERA_MOUNTS for m in self.mounts):
            raise ConfigError(f"eval.mounts={self.mounts!r}: must be a tuple of {list(C.CAMERA_MOUNTS)}")
        if len(set(self.mounts)) != len(self.mounts):
            raise ConfigError(f"eval.mounts={self.mounts!r}: a mount is repeated")
        if not self.data:
            raise ConfigError("eval.data: the dataset folder of evaluation episodes is required (--data DIR)")
        if self.agent == "navigator" and not self.checkpoint:
            raise ConfigError("eval.checkpoint: the navigator agent needs --checkpoint PATH "
                              "(or pass --agent random|forward|oracle|stop)")
        if self.agent != "navigator" and self.checkpoint:
            raise ConfigError(f"eval.checkpoint={self.checkpoint!r}: only the navigator agent takes a checkpoint "
                              f"(agent={self.agent!r})")


# ---------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------


def resolve_checkpoint(path: str) -> str:
    """A checkpoint folder, or a run folder's ``checkpoints/best`` (else its latest)."""
    from vln_jax.train import checkpoint as ck

    if not os.path.exists(path):
        raise EvalError(f"--checkpoint {path}: not found")
    if os.path.isfile(os.path.join(path, ck.MANIFEST_FILE)):
        return path
    cdir = os.path.join(path, "checkpoints")
    if os.path.isdir(cdir):
        best = os.path.join(cdir, "best")
        if os.path.isfile(os.path.join(best, ck.MANIFEST_FILE)):
            return best
        latest = ck.latest(cdir)
        if latest:
            return latest
    raise EvalError(f"--checkpoint {path}: neither a checkpoint folder (no {ck.MANIFEST_FILE}) nor a run folder "
                    f"with checkpoints/")


def _run_dirs(ckpt: str) -> list[str]:
    """The checkpoint folder, then the run folder above ``checkpoints/`` (where vocab.txt and the
    run's config.json live)."""
    parent = os.path.dirname(os.path.abspath(ckpt))
    out = [ckpt]
    if os.path.basename(parent) == "checkpoints":
        out.append(os.path.dirname(parent))
    else:
        out.append(parent)
    return out


def read_checkpoint_config(ckpt: str) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """(the checkpoint's config dict, every config dict found: checkpoint then run folder)."""
    from vln_jax.train import checkpoint as ck

    try:
        ck.verify(ckpt, opt_state=False)  # evaluation reads params + config only
        cfg = ck.read_config(ckpt)
    except ck.CheckpointError as e:
        raise EvalError(f"--checkpoint {ckpt}: {e}") from None
    found = [cfg]
    run_cfg = os.path.join(_run_dirs(ckpt)[1], "config.json")
    if os.path.isfile(run_cfg):
        try:
            with open(run_cfg) as f:
                found.append(json.load(f))
        except json.JSONDecodeError:
            pass
    if "navigator" not in cfg:
        raise EvalError(f"--checkpoint {ckpt}: its config.json has no 'navigator' section (not a navigator run?)")
    return cfg, found


def training_houses(configs: list[dict[str, Any]], keys: tuple = TRAIN_HOUSE_KEYS) -> tuple[list[int] | None, str]:
    """(house seeds, the dotted key they came from) of the training episodes, or (None, "")."""
    for d in configs:
        for path in keys:
            v: Any = d
            for k in path:
                v = v.get(k) if isinstance(v, dict) else None
            if isinstance(v, list) and all(isinstance(x, int) and not isinstance(x, bool) for x in v):
                return [int(x) for x in v], ".".join(path)
    return None, ""


def find_vocab(ckpt: str, given: str) -> str:
    if given:
        if not os.path.isfile(given):
            raise EvalError(f"--vocab {given}: file not found")
        return given
    for d in _run_dirs(ckpt):
        p = os.path.join(d, "vocab.txt")
        if os.path.isfile(p):
            return p
    raise EvalError(f"--checkpoint {ckpt}: no vocab.txt in the checkpoint or its run folder; pass --vocab PATH "
                    f"(the vocab the checkpoint was trained with)")


def check_action_space(ncfg, long_horizon: bool, where: str) -> None:  # noqa: ANN001
    if long_horizon and ncfg.num_actions != 4:
        raise EvalError(f"{where}: navigator.num_actions={ncfg.num_actions} (forward / left / right), but long-horizon "
                        f"tasks need a 4-action checkpoint (with stop to end each subtask)")
    if not long_horizon and ncfg.num_actions != 3:
        raise EvalError(f"{where}: navigator.num_actions={ncfg.num_actions} (with stop), but R2R-style episodes "
                        f"(--split seen|unseen) are 3-action (forward / left / right, ending on arrival); use a "
                        f"3-action checkpoint or a long-horizon dataset with --split long_horizon")


# ---------------------------------------------------------------------------------------------
# Policy
# ---------------------------------------------------------------------------------------------


def policy_for_sha(sha: str, pattern: str | None = None) -> str | None:
    """The first policy file under ``pattern`` (:data:`POLICY_GLOB`) whose sha256 is ``sha``, else None."""
    if not sha:
        return None
    return next((p for p in sorted(glob.glob(pattern or POLICY_GLOB)) if S.sha256_file(p) == sha), None)


def load_policy(spec: str, dataset_sha: str) -> tuple[Any, str, str, float | None]:
    """(params, path-or-'standing', sha256, action_scale from the file's meta). ``auto``: the policy
    the dataset was generated with when a file under :data:`POLICY_GLOB` has its sha256 (or
    ``standing``), else the shipped :data:`DEFAULT_POLICY` (the run's notes then name the mismatch)."""
    from vln_jax.data.generate import standing_policy
    from vln_jax.locomotion.env import OBS_SIZE
    from vln_jax.locomotion.policy import PolicyFileError
    from vln_jax.locomotion.policy import load_policy as _load

    if spec == "auto":
        spec = "standing" if dataset_sha == "standing" else (policy_for_sha(dataset_sha) or DEFAULT_POLICY)
    if spec == "standing":
        return standing_policy(), "standing", "standing", None
    if not os.path.isfile(spec):
        raise EvalError(f"--policy {spec}: locomotion policy file not found (train it with `make locomotion`, or pass "
                        f"--policy PATH / --policy standing)")
    try:
        params, meta = _load(spec, obs_size=OBS_SIZE)
    except (PolicyFileError, OSError) as e:
        raise EvalError(f"--policy {spec}: {e}") from None
    scale = meta.get("action_scale")
    return params, spec, S.sha256_file(spec), (None if scale is None else float(scale))


# ---------------------------------------------------------------------------------------------
# The run
# ---------------------------------------------------------------------------------------------


# device bytes of one batch's recorded attention [B, T, ...] below which the metrics rollout
# records it for the figures instead of compiling a second rollout (250 MiB at batch 1000 for
# the small preset with MGDM memory; a 1000-episode eval peaks at ~6 GiB)
ATTENTION_INLINE_BYTES = 1 << 30


class Slim(NamedTuple):
    """What the host needs of a rollout (frames and fields stay on the device)."""

    d0: jax.Array  # [B] geodesic distance at the start
    qpos0: jax.Array  # [B, 7] start trunk pose
    fell: jax.Array  # [B]
    collisions: jax.Array  # [B]
    control_steps: jax.Array  # [B]
    n_subtasks: jax.Array  # [B]
    subtask_success: jax.Array  # [B, MAX_SUBTASKS]
    subtask_ne: jax.Array  # [B, MAX_SUBTASKS]
    recs: cl.StepRecord  # [B, T]


def slim_rollout(rollout: Callable, attention_rows: int | None = None) -> Callable:
    """jit(tables, idx, key) -> Slim: gather the episodes, roll out, keep the host's part.
    ``attention_rows``: keep the recorded attention of the batch's first that many episodes
    only (the figures' episodes; the rest never leaves the device)."""

    @sim_jit
    def run(params, tables: E.Tables, idx: jax.Array, key: jax.Array) -> Slim:  # noqa: ANN001
        s0, s_t, recs = rollout(params, E.gather(tables, idx), key)
        if attention_rows is not None:
            recs = recs._replace(lang_attention=recs.lang_attention[:attention_rows],
                                 visual_attention=recs.visual_attention[:attention_rows])
        return Slim(s0.distance, s0.data.qpos[:, :7], s_t.fell, s_t.collisions, s_t.control_steps, s_t.n_subtasks,
                    s_t.subtask_success, s_t.subtask_ne, recs)

    return run


_RUNS: dict[tuple, tuple[nav.NavEnv, Callable]] = {}  # (env, slim rollout) per static setup, oldest first
_RUNS_KEEP = 4


def cached_slim_rollout(key: tuple, build: Callable[[], tuple[nav.NavEnv, Callable]]) -> tuple[nav.NavEnv, Callable]:
    """(env, slim rollout) for ``key`` (everything the compiled program depends on: physics and
    nav config, the policy's sha256, the agent's static config, decisions, attention recording;
    not the mount, an input), built once per process: a second evaluation with the same setup
    (another baseline, another checkpoint of one config) reuses the compiled program without
    tracing it again. (The persistent cache alone does not: a program lowered a second time in
    one process can number its private functions differently, which changes its cache key.)"""
    if key not in _RUNS:
        _RUNS[key] = build()
        while len(_RUNS) > _RUNS_KEEP:
            _RUNS.pop(next(iter(_RUNS)))
    return _RUNS[key]


def bank_digest(bank) -> str:  # noqa: ANN001
    """sha256 of a long-term memory bank's arrays (features, actions, valid) and shapes."""
    h = hashlib.sha256()
    for x in jax.device_get(tuple(bank)):
        x = np.ascontiguousarray(x)
        h.update(f"{x.dtype}{x.shape}".encode())
        h.update(x.tobytes())
    return h.hexdigest()


def _results(sl: Slim, gt_length: np.ndarray) -> list[dict[str, Any]]:
    """closed_loop.episode_results on the slim outputs (it reads only these fields)."""
    s0 = types.SimpleNamespace(distance=sl.d0, data=types.SimpleNamespace(qpos=sl.qpos0))
    s_t = types.SimpleNamespace(fell=sl.fell, collisions=sl.collisions, control_steps=sl.control_steps,
                                n_subtasks=sl.n_subtasks, subtask_success=sl.subtask_success,
                                subtask_ne=sl.subtask_ne)
    return cl.episode_results(s0, s_t, sl.recs, gt_length)


def expert_row(e: S.Episode, long_horizon: bool, d_s: float) -> dict[str, Any]:
    """The dataset's recorded expert episode through the same metrics."""
    st = e.steps
    t = e.num_actions
    res = {"dist": st["geodesic"], "xy": st["robot_pos"][:, :2], "valid": np.ones(t + 1, bool),
           "actions": e.actions, "fell": bool(e.fields["fell"]), "collisions": int(e.fields["collisions"]),
           "n_subtasks": int(e.fields["n_subtasks"]), "subtask_success": e.fields["subtask_success"],
           "subtask_ne": e.fields["subtask_ne"], "gt_length": float(e.fields["gt_distances"][0])}
    if long_horizon:
        return R.lh_row(res, st["subtask"], E.gt_steps(e), d_s)
    return R.r2r_row(res, d_s)


def evaluate(ecfg: EvalConfig, log: Callable[[str], None] = print, progress: bool = True) -> dict[str, Any]:
    """Run the evaluation ``ecfg``; returns the results dict (also written to ``ecfg.out``)."""
    t_start = time.perf_counter()
    phases_s: dict[str, float] = {}  # wall seconds per part of the evaluation (results timing.phases_s)
    last_lap = t_start

    def lap(name: str) -> None:  # the seconds since the previous lap go to phases_s[name]
        nonlocal last_lap
        now = time.perf_counter()
        phases_s[name] = phases_s.get(name, 0.0) + now - last_lap
        last_lap = now
    # ---- cheap checks first: dataset manifest, split vs task, checkpoint config -------------
    try:
        manifest = S.load_manifest(ecfg.data)
    except S.DatasetError as e:
        raise EvalError(f"--data {ecfg.data}: {e}") from None
    from vln_jax.data.generate import config_from_dict

    dcfg = config_from_dict(manifest.config)
    lh = dcfg.long_horizon
    if ecfg.split == "long_horizon" and not lh:
        raise EvalError(f"--split long_horizon: the dataset {ecfg.data} holds R2R-style episodes (task.task="
                        f"{dcfg.task.task!r}); generate one with --task long_horizon, or use --split seen|unseen")
    if ecfg.agent == "stop" and not lh:
        raise EvalError("--agent stop: only long-horizon tasks have a Stop action (the stand-still floor of "
                        "ISR / CSR / CGT); use --split long_horizon on a long-horizon dataset")
    if ecfg.split != "long_horizon" and lh:
        raise EvalError(f"--split {ecfg.split}: the dataset {ecfg.data} holds long-horizon tasks; use --split "
                        f"long_horizon (or an R2R-style dataset)")
    notes: list[str] = []
    ckpt = ncfg = run_cfg = None
    train_seeds, train_key, val_seeds = None, "", None
    if ecfg.agent == "navigator":
        from vln_jax.train.checkpoint import CheckpointError
        from vln_jax.train.loop import checkpoint_navigator_config

        ckpt = resolve_checkpoint(ecfg.checkpoint)
        run_cfg, found = read_checkpoint_config(ckpt)
        try:
            ncfg = checkpoint_navigator_config(ckpt)
        except (ConfigError, TypeError, CheckpointError) as e:
            raise EvalError(f"--checkpoint {ckpt}: its navigator config is invalid: {e}") from None
        check_action_space(ncfg, lh, f"--checkpoint {ckpt}")
        train_seeds, train_key = training_houses(found)
        val_seeds, _ = training_houses(found, VAL_HOUSE_KEYS)
        vocab_path = find_vocab(ckpt, ecfg.vocab)
    # ---- episodes, houses ----------------------------------------------------------------
    split = E.read_split(ecfg.data, ecfg.episodes)
    eps = split.episodes
    if split.errors:
        notes.append(f"{len(split.errors)} shards failed to load and were skipped: {'; '.join(split.errors[:3])}")
    if len(eps) < ecfg.episodes:
        notes.append(f"--episodes {ecfg.episodes} asked, the dataset holds {split.available}: evaluated {len(eps)}")
        log(f"warning: {notes[-1]}")
    eval_seeds = split.house_seeds
    overlap = sorted(set(eval_seeds) & set(train_seeds or ()))
    houses_doc: dict[str, Any] = {"eval": eval_seeds, "train_known": None if ecfg.agent != "navigator" else
                                  train_seeds is not None, "train_key": train_key,
                                  "train_count": None if train_seeds is None else len(set(train_seeds)),
                                  "overlap": overlap}
    if ecfg.agent == "navigator":
        if train_seeds is None:
            notes.append(f"The checkpoint's run config records no training house seeds (looked for "
                         f"{', '.join('.'.join(k) for k in TRAIN_HOUSE_KEYS)}): whether the {len(eval_seeds)} "
                         f"evaluation houses are unseen (or seen) is unknown, not verified.")
        elif ecfg.split == "unseen" and overlap:
            raise EvalError(f"--split unseen: {len(overlap)} of the {len(eval_seeds)} evaluation houses were in the "
                            f"checkpoint's training houses ({train_key}): seeds {overlap[:8]}"
                            f"{' ...' if len(overlap) > 8 else ''}; generate the evaluation dataset with another "
                            f"--seed (houses are seed * {1_000_003} + i)")
        val_overlap = sorted(set(eval_seeds) & set(val_seeds or ()))
        houses_doc["val_overlap"] = val_overlap
        if val_overlap:
            notes.append(f"{len(val_overlap)} evaluation houses were the run's validation houses (used to pick the "
                         f"best checkpoint, not trained on).")
        if train_seeds is not None and ecfg.split == "seen" and len(overlap) < len(eval_seeds):
            notes.append(f"--split seen: {len(eval_seeds) - len(overlap)} of the {len(eval_seeds)} evaluation houses "
                         f"are not among the checkpoint's training houses.")
    policy, policy_name, policy_sha, scale = load_policy(ecfg.policy, dcfg.policy_sha256)
    if policy_sha != dcfg.policy_sha256:
        notes.append(f"The locomotion policy ({policy_name}, sha256 {policy_sha[:12]}) is not the one the dataset was "
                     f"generated with (dataset.policy_sha256={dcfg.policy_sha256[:12] or 'unset'}).")
    if policy_name == "standing":
        notes.append("Standing locomotion policy (all-zero weights): the robot does not walk; a smoke run only.")
    else:
        notes.append(POLICY_NOTE.format(name=policy_name, sha=policy_sha[:12]))
    nav_cfg = dcfg.nav
    if scale is not None and abs(scale - nav_cfg.action_scale) > 1e-9:
        notes.append(f"nav.action_scale {nav_cfg.action_scale} from the dataset config, {scale} in the policy file: "
                     f"using the policy file's")
        nav_cfg = dataclasses.replace(nav_cfg, action_scale=scale)
    d_s = float(nav_cfg.success_distance)
    mounts = ecfg.mounts or (nav_cfg.camera.mount,)
    n_dec = cl.num_decisions(nav_cfg) + (nav.MAX_SUBTASKS if lh else 0)
    if ecfg.agent == "stop":  # each decision ends a subtask: done after at most MAX_SUBTASKS of them
        n_dec = nav.MAX_SUBTASKS
    lap("setup")  # checks, episode loading, policy
    # ---- agent, tokens --------------------------------------------------------------------
    params, tok = None, None
    bank, bank_key, bank_doc = None, (), None
    if ecfg.agent == "navigator":
        from vln_jax.train.loop import load_navigator

        params, tok = load_navigator(ckpt, ncfg, vocab_path)
        enc = tok.encode_batch([e.meta["instruction"] for e in eps], max_len=ncfg.language.max_len)
        ids, mask = enc.ids, enc.mask
        if enc.num_truncated:
            notes.append(f"{enc.num_truncated} instructions were truncated to language.max_len="
                         f"{ncfg.language.max_len} tokens.")
        lap("load")  # the checkpoint's params, the instruction tokens
        if ecfg.bank:
            from vln_jax.eval.bank import BankError, bank_from_dataset

            try:
                bank, bank_doc = bank_from_dataset(
                    params, ncfg, tok, ecfg.bank, train_seeds=train_seeds,
                    eval_seeds=eval_seeds if ecfg.split != "seen" else None,
                    episodes=ecfg.bank_episodes, capacity=ecfg.bank_capacity,
                    matmul_precision=ecfg.matmul_precision)
            except BankError as e:
                raise EvalError(str(e)) from None
            notes.extend(bank_doc.pop("notes"))
            log(f"long-term bank: {bank_doc['kept']} entries from {bank_doc['episodes']} episodes of {ecfg.bank}")
            lap("bank")  # re-rendering and encoding the bank's training episodes
            # the bank is baked into the compiled rollout as a constant: key it by its contents (a
            # re-saved checkpoint or a regenerated bank dataset at the same paths makes a new bank)
            bank_key = ("bank", bank_digest(bank))
        elif ncfg.uses_short:
            notes.append(f"navigator.memory={ncfg.memory!r} without a long-term bank (pass --bank TRAIN_DATA): "
                         f"the short-term memory only")
        agent = (cl.navigator_agent(ncfg, lh) if ncfg.memory == "none"
                 else cl.memory_navigator_agent(ncfg, lh, bank=bank))
        agent = cl.with_matmul_precision(agent, ecfg.matmul_precision)
        agent_key: tuple = ("navigator", ncfg, lh, ecfg.matmul_precision) + bank_key
    else:
        ids, mask = E.dataset_tokens(eps)
        # one program for the three baselines: a second baseline in this process reuses it
        # (cached_slim_rollout); a later process finds it in the persistent compilation cache
        agent = cl.baseline_agent(nav_cfg, dcfg.expert)._replace(name=ecfg.agent)
        params = jnp.int32(cl.BASELINES.index(ecfg.agent))
        agent_key = ("baseline", dcfg.expert)
    lap("load")
    houses = E.build_houses(dcfg, eps, log)
    tables = E.tables(houses, eps, dcfg.field_slots, ids, mask)
    # the rebuilt fields must give the recorded start distances: checked before any rollout
    d0_check = E.check_start_distances(np.asarray(E.start_distances(tables, dcfg.nav.geodesic)), eps,
                                       dcfg.nav.geodesic)
    if d0_check["mismatched"]:
        notes.append(f"{d0_check['mismatched']} of {len(eps)} rebuilt start distances differ from the recorded "
                     f"ones by up to {d0_check['max_error_m']:.3f} m (within "
                     f"{E.START_DISTANCE_TOLERANCE_CELLS:g} grid cells): the goal fields were rebuilt on another "
                     f"platform than the dataset's, and cells on an obstacle's clearance boundary can flip; "
                     f"the metrics use the rebuilt fields throughout")
        log(f"warning: {notes[-1]}")
    gt_len = np.asarray([float(e.fields["gt_distances"][0]) for e in eps])
    os.makedirs(ecfg.out, exist_ok=True)
    lap("houses")  # scenes, goal fields, the start-distance check
    # ---- rollouts ------------------------------------------------------------------------
    n = len(eps)
    b = min(ecfg.batch, n)
    plan = E.batches(n, b)
    keep = max(ecfg.videos, ecfg.maps)
    rows: list[dict[str, Any]] = []
    kept: dict[tuple[str, int], dict[str, Any]] = {}
    timing: dict[str, Any] = {"device": str(jax.devices()[0].device_kind), "batch": b, "per_mount": {}}
    max_d0_err = 0.0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n * len(mounts), unit="ep", desc=f"eval {agent.name}", dynamic_ncols=True)
    key = jax.random.key(ecfg.seed)
    envs = {}
    # navigator attention figures: while the attention of a batch fits ATTENTION_INLINE_BYTES of
    # device memory, the metrics rollout records it and returns the first batch's first episodes'
    # (one program to compile); beyond that a second, attention-recording rollout (a second
    # compile: ~1-2 min on a GPU) runs on the first episodes after the metrics
    want_att = ecfg.agent == "navigator" and ecfg.videos > 0
    att_bytes = 4 * b * n_dec * sum(int(np.prod(sh)) for sh in agent.attention_shape)  # recorded per batch
    n_att = min(ecfg.videos, n)  # the episodes with an attention plot: 0 .. n_att - 1
    # inline only when the first batch holds them all (--videos above --batch: the second rollout)
    inline_att = want_att and n_att <= b and att_bytes <= ATTENTION_INLINE_BYTES
    att_rows = n_att if inline_att else None
    att_recs: dict[str, Any] = {}

    def build():  # noqa: ANN202
        from vln_jax.world import physics

        env = nav.NavEnv(physics.make_world(dcfg.physics), policy, nav_cfg)
        return env, slim_rollout(cl.make_rollout(env, agent, record_attention=inline_att, decisions=n_dec),
                                 attention_rows=att_rows)

    # one program for every mount: the camera offset is an input (EpisodeInputs.cam_offset)
    base_env, run = cached_slim_rollout((dcfg.physics, nav_cfg, policy_sha, agent_key, att_rows, n_dec), build)
    try:
        for mount in mounts:
            ncam = dataclasses.replace(nav_cfg, camera=dataclasses.replace(nav_cfg.camera, mount=mount))
            envs[mount] = base_env._replace(cfg=ncam)  # (its cfg names the mount for the figures)
            tab_m = tables._replace(cam_offset=jnp.broadcast_to(camera.mount_offset(mount), (n, 3)))
            t_m = time.perf_counter()
            first_s = None
            for bi, (idx, real) in enumerate(plan):
                t0 = time.perf_counter()
                sl = jax.device_get(run(params, tab_m, jnp.asarray(idx), jax.random.fold_in(key, bi)))
                if first_s is None:
                    first_s = time.perf_counter() - t0
                if inline_att and bi == 0:
                    att_recs[mount] = jax.tree.map(lambda x: x[:n_att], sl.recs)
                res = _results(sl, gt_len[idx])
                sub = np.concatenate([np.zeros((len(idx), 1), np.int64), np.asarray(sl.recs.subtask)], axis=1)
                for j in range(real):
                    i = int(idx[j])
                    e = eps[i]
                    r = res[j]
                    max_d0_err = max(max_d0_err, abs(float(r["dist"][0]) - float(e.steps["geodesic"][0])))
                    m = (R.lh_row(r, sub[j], E.gt_steps(e), d_s) if lh else R.r2r_row(r, d_s))
                    m.update(index=int(e.index), house_seed=int(e.fields["house_seed"]), mount=mount,
                             n_subtasks=int(e.fields["n_subtasks"]), control_steps=int(r["control_steps"]))
                    rows.append(m)
                    if i < keep:
                        steps = ~np.asarray(sl.recs.was_done[j])
                        kept[(mount, i)] = {"res": r, "probs": np.asarray(sl.recs.probs[j])[steps],
                                            "pos": np.asarray(sl.recs.pos[j])[steps],
                                            "quat": np.asarray(sl.recs.quat[j])[steps],
                                            "qpos0": np.asarray(sl.qpos0[j])}
                if bar is not None:
                    bar.update(real)
                    done = [x for x in rows if x["mount"] == mount]
                    bar.set_postfix_str(f"{mount} SR {np.mean([x['success'] for x in done]):.1%}")
            total = time.perf_counter() - t_m
            steady = total - first_s
            timing["per_mount"][mount] = {
                "rollout_s": total, "first_batch_s": first_s, "batches": len(plan),
                "episodes_per_s": (n - plan[0][1]) / steady if len(plan) > 1 and steady > 0 else n / total}
    finally:
        if bar is not None:
            bar.close()
    per_m = timing["per_mount"].values()
    timing["rollout_s"] = sum(v["rollout_s"] for v in per_m)
    timing["first_batch_s"] = max(v["first_batch_s"] for v in per_m)
    timing["episodes_per_s"] = float(np.mean([v["episodes_per_s"] for v in per_m]))
    timing["start_distance_max_error_m"] = max_d0_err  # the rollouts' start vs the recorded one
    timing["start_distance_mismatches"] = d0_check["mismatched"]  # episodes off by > 0.1 mm
    timing["peak_device_bytes"] = (jax.devices()[0].memory_stats() or {}).get("peak_bytes_in_use")  # None on CPU
    if ncfg is not None:  # the recurrent state + memory buffers one episode carries
        lang = jax.ShapeDtypeStruct((ncfg.language.max_len, ncfg.language.hidden_size), jnp.float32)
        timing["carry_bytes"] = int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(
            jax.eval_shape(lambda lg: navigator.init_carry(lg, ncfg), lang))))
    lap("rollouts")  # incl. their compile
    # ---- metrics -------------------------------------------------------------------------
    summary = R.summarize(rows, lh, d_s)
    exp_rows = [dict(expert_row(e, lh, d_s), mount=dcfg.nav.camera.mount) for e in eps]
    expert = (R.lh_summary(exp_rows, d_s) if lh else R.r2r_summary(exp_rows))
    files: dict[str, list[str]] = {"maps": [], "videos": [], "attention": []}
    # ---- figures -------------------------------------------------------------------------
    for (mount, i), kp in sorted(kept.items()):
        e = eps[i]
        h = houses.seeds.index(int(e.fields["house_seed"]))
        house = houses.houses[h]
        r = kp["res"]
        agent_xy = r["xy"][r["valid"]]
        row = next(x for x in rows if x["mount"] == mount and x["index"] == int(e.index))
        if i < ecfg.maps:
            os.makedirs(os.path.join(ecfg.out, "maps"), exist_ok=True)
            p = os.path.join(ecfg.out, "maps", f"ep_{int(e.index):05d}_{mount}.png")
            tgt = ", ".join(e.meta.get("target_names", []))
            R.save_path_map(p, house, e.steps["robot_pos"][:, :2], agent_xy, e.fields["start"],
                            f"episode {int(e.index)} (house {house.seed}, {mount}) -> {tgt}: "
                            f"{agent.name} success {row['success']:.0f}", f"{agent.name} ({mount})")
            files["maps"].append(os.path.relpath(p, ecfg.out))
        if i < ecfg.videos:
            os.makedirs(os.path.join(ecfg.out, "videos"), exist_ok=True)
            p = os.path.join(ecfg.out, "videos", f"ep_{int(e.index):05d}_{mount}.mp4")
            scene = index_scene(houses.scenes, h)
            goal = np.asarray(e.meta["target_positions"][-1])[:2] if e.meta.get("target_positions") else None
            R.save_episode_video(p, house, scene, envs[mount].cfg.camera, kp["qpos0"][:3], kp["qpos0"][3:7],
                                 kp["pos"], kp["quat"], kp["probs"], r["actions"], goal, e.steps["robot_pos"][:, :2])
            files["videos"].append(os.path.relpath(p, ecfg.out))
    lap("figures")  # metrics, maps, videos
    if want_att:
        k = n_att
        inv = {v: t for t, v in tok.vocab.items()}
        for mount in mounts:
            if mount in att_recs:
                recs = att_recs[mount]
            else:
                att = cl.make_rollout(envs[mount], agent, record_attention=True, decisions=n_dec)
                idx = jnp.arange(k, dtype=jnp.int32)
                _, _, recs = jax.device_get(att(params, E.gather(tables, idx), jax.random.key(ecfg.seed)))
                # (no cam_offset in `tables`: the env's mount, envs[mount])
            os.makedirs(os.path.join(ecfg.out, "attention"), exist_ok=True)
            for j in range(k):
                e = eps[j]
                steps = ~np.asarray(recs.was_done[j])
                if not steps.any():
                    continue
                toks = [inv.get(int(t), "?") for t, mk in zip(ids[j], mask[j]) if mk]
                p = os.path.join(ecfg.out, "attention", f"ep_{int(e.index):05d}_{mount}.png")
                R.save_attention(p, recs.lang_attention[j][steps], recs.visual_attention[j][steps],
                                 recs.probs[j][steps], recs.action[j][steps], toks,
                                 f"episode {int(e.index)} ({mount}): {e.meta['instruction'][:80]}")
                files["attention"].append(os.path.relpath(p, ecfg.out))
    lap("attention")  # attention plots (and their own rollout when the metrics batch did not record it)
    timing["phases_s"] = phases_s
    # ---- write ---------------------------------------------------------------------------
    step = None
    if ckpt is not None:
        from vln_jax.train import checkpoint as ckm

        step = int(ckm.read_manifest(ckpt)["step"])  # its files were verified when loaded
    full_cfg = {
        "eval": json.loads(C.to_json(ecfg)), "dataset": manifest.config, "nav": json.loads(C.to_json(nav_cfg)),
        "mounts": list(mounts), "decisions": n_dec, "success_distance": d_s,
        "checkpoint": {"path": ckpt, "step": step, "run_config": run_cfg} if ckpt else None,
        "policy": {"path": policy_name, "sha256": policy_sha}, "agent": agent.name,
    }
    R.write_json(os.path.join(ecfg.out, "config.json"), full_cfg)
    results = {
        "agent": agent.name, "split": ecfg.split, "data": os.path.abspath(ecfg.data),
        "dataset_hash": manifest.dataset_hash(), "checkpoint": ckpt, "checkpoint_step": step,
        "episodes": n, "available": split.available, "long_horizon": lh, "success_distance": d_s,
        "decisions": n_dec, "mounts": list(mounts), "policy": policy_name, "houses": houses_doc,
        "summary": summary, "expert_recorded": expert, "timing": timing, "notes": notes, "files": files,
        "load_errors": split.errors, "bank": bank_doc, "per_episode": rows, "wall_s": time.perf_counter() - t_start,
    }
    R.write_json(os.path.join(ecfg.out, "results.json"), results)
    R.write_markdown(os.path.join(ecfg.out, "results.md"), results)
    return results
