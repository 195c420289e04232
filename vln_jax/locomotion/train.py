"""Train the Go2 joystick policy with brax PPO (the only module that touches flax / optax).

Writes into ``out_dir``:
  policy.npz          the policy (vln_jax.locomotion.policy format), rewritten at every eval
  train_state.npz     brax's full (normaliser, policy, value) params at the last eval, so a
                      later run can continue: ``train(..., resume_from=<this file>)``
  policy.config.json  the full LocomotionTrainConfig
  log.jsonl           one line per eval: steps, reward, every reward term, wall time
  reward.png          the eval reward curve
  tb/                 TensorBoard events (if tensorboardX is installed)
  snapshots/policy_<env steps>.npz   the policy of every eval, to pick one afterwards
                      (``python -m bench.turn_probe DIR/snapshots/*.npz``)
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import shutil
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from vln_jax.locomotion import env as env_lib
from vln_jax.locomotion import policy as policy_lib
from vln_jax.locomotion import symmetry
from vln_jax.locomotion.config import REWARD_TERMS, LocomotionTrainConfig, save_json, to_dict
from vln_jax.sim_jit import compiler_options as sim_compiler_options
from vln_jax.sim_jit import sim_jit


def network_factory(cfg: LocomotionTrainConfig):  # noqa: ANN201
    """brax ``network_factory`` for ``ppo.train``: its PPO networks, with the policy made
    left-right symmetric when ``cfg.ppo.policy_symmetry`` is "sagittal"."""
    from brax.training.agents.ppo import networks as ppo_networks
    from flax import linen

    acts = {"swish": linen.swish, "relu": linen.relu, "tanh": linen.tanh, "elu": linen.elu}
    make = functools.partial(
        ppo_networks.make_ppo_networks,
        policy_hidden_layer_sizes=tuple(cfg.ppo.policy_hidden_layer_sizes),
        value_hidden_layer_sizes=tuple(cfg.ppo.value_hidden_layer_sizes),
        activation=acts[cfg.ppo.activation],
        policy_obs_key="state",
        value_obs_key="privileged_state" if cfg.ppo.privileged_critic else "state",
    )
    if cfg.ppo.policy_symmetry == "none":
        return make
    return lambda *args, **kwargs: sagittal_policy(make(*args, **kwargs))


def sagittal_policy(nets, obs_key: str = "state"):  # noqa: ANN001, ANN201
    """brax PPONetworks whose policy logits are ``symmetry.symmetrize``d: the raw observation is
    reflected before brax's normaliser, so the policy equals ``policy.policy`` with symmetry
    "sagittal" on the same (normaliser, MLP) params. Same params as the plain network."""
    import dataclasses

    from brax.training import networks as brax_networks

    inner = nets.policy_network

    def apply(processor_params, policy_params, obs):  # noqa: ANN001, ANN202
        def logits(state):  # noqa: ANN001, ANN202
            o = {**obs, obs_key: state} if isinstance(obs, Mapping) else state
            return inner.apply(processor_params, policy_params, o)

        state = obs[obs_key] if isinstance(obs, Mapping) else obs
        return symmetry.symmetrize(logits, state, policy_lib.OBS_PERM, policy_lib.OBS_SIGN)

    sym_net = brax_networks.FeedForwardNetwork(init=inner.init, apply=apply)
    return dataclasses.replace(nets, policy_network=sym_net)


def snapshot_path(out_dir: str, env_steps: int) -> str:
    """``out_dir/snapshots/policy_<env steps, 12 digits>.npz`` (sorts by steps)."""
    return os.path.join(out_dir, "snapshots", f"policy_{int(env_steps):012d}.npz")


def policy_meta(cfg: LocomotionTrainConfig, steps: int) -> dict[str, Any]:
    return {
        "action_scale": cfg.env.action_scale,
        "obs_layout": [[n, s] for n, s in env_lib.OBS_LAYOUT],
        "obs_key": "state",
        "home_ctrl": [float(x) for x in env_lib.robot.HOME_CTRL],
        "ctrl_dt": cfg.env.ctrl_dt,
        "env_steps": int(steps),
        "config": to_dict(cfg),
    }


def _write_json_line(path: str, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(record, sort_keys=True) + "\n")
        f.flush()


def plot_rewards(log_path: str, png_path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [json.loads(line) for line in open(log_path) if line.strip()]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["steps"] for r in rows], [r["reward"] for r in rows], marker="o")
    ax.set_xlabel("env steps")
    ax.set_ylabel("eval episode reward")
    ax.set_title("Go2 joystick PPO")
    ax.grid(True, alpha=0.3)
    tmp = png_path + ".tmp.png"
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, png_path)


def save_train_state(path: str, params: Any, env_steps: int) -> None:
    """Atomically write brax's ``(normalizer_params, policy_params, value_params)`` as ``.npz``
    (one array per leaf, keyed by its tree path; no pickle) with the env steps trained so far."""
    import jax

    leaves = jax.tree_util.tree_flatten_with_path(params)[0]
    arrays = {jax.tree_util.keystr(k): np.asarray(v) for k, v in leaves}
    arrays["__env_steps__"] = np.asarray(int(env_steps), np.int64)
    policy_lib.save_npz_atomic(path, arrays)


def load_train_state(path: str, template: Any) -> tuple[Any, int]:
    """The params saved by :func:`save_train_state`, in the structure of ``template`` (brax's
    freshly initialised params of the same config); a missing leaf or a shape mismatch is a
    ``ValueError`` naming the file, the leaf and both shapes."""
    import jax

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no locomotion train state to resume from")
    try:
        z = np.load(path, allow_pickle=False)
        arrays = {k: z[k] for k in z.files}
    except Exception as e:  # noqa: BLE001  (zip / npy errors of a corrupt file)
        raise ValueError(f"{path}: unreadable train state ({e})") from e
    flat, treedef = jax.tree_util.tree_flatten_with_path(template)
    out = []
    for k, v in flat:
        name = jax.tree_util.keystr(k)
        if name not in arrays:
            raise ValueError(f"{path}: leaf {name} missing (was it saved with another network shape?)")
        a = arrays[name]
        if a.shape != np.shape(v):
            raise ValueError(f"{path}: leaf {name} has shape {a.shape}, this config needs {np.shape(v)}")
        out.append(a.astype(np.asarray(v).dtype))
    return jax.tree_util.tree_unflatten(treedef, out), int(arrays.get("__env_steps__", 0))


def _patch_jax_for_brax() -> None:
    """brax 0.14.2 calls ``jax.device_put_replicated``, which jax 0.10 removed (it raises).

    Install the documented drop-in (stack copies along a new device axis, then put them on
    the devices) unless jax still has a working one.
    """
    import jax
    import jax.numpy as jnp

    try:
        jax.device_put_replicated  # noqa: B018
        return
    except AttributeError:
        pass

    def device_put_replicated(x, devices):  # noqa: ANN001, ANN202
        n = len(devices)
        sharding = jax.sharding.PmapSharding.default((n,), 0, devices) if n > 1 else None
        stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * n), x)
        return jax.device_put(stacked, sharding) if sharding is not None else stacked

    jax.device_put_replicated = device_put_replicated


def _patch_brax_evaluator() -> None:
    """Make brax's eval unroll compile once per run instead of twice, and its eval env reset never.

    brax 0.14.2 calls ``Evaluator.run_evaluation`` first with the initial params (no sharding,
    a weak-typed ``std_eps``) and then with params sliced from the pmapped training state
    (pmap-sharded, strong types); the differing input types retrace and recompile the whole
    eval unroll (~35 s on CPU for the smoke preset). Handing it host copies both times gives
    one set of input types. The params are a few hundred KiB, so the copy costs nothing.
    """
    import jax
    import jax.numpy as jnp
    from brax.training import acting

    run_evaluation = acting.Evaluator.run_evaluation
    if getattr(run_evaluation, "_vln_host_params", False):
        return

    def run_with_host_params(self, policy_params, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        host = jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), policy_params)
        return run_evaluation(self, host, *args, **kwargs)

    run_with_host_params._vln_host_params = True  # type: ignore[attr-defined]
    acting.Evaluator.run_evaluation = run_with_host_params

    # Evaluator.__init__ compiles the eval env's reset (``jax.jit(eval_env.reset)(keys)``) only to
    # get a state to donate to the eval unroll, which never reads it (the unroll resets itself).
    # A zero state of the same shapes (jax.eval_shape: traced, not compiled) is that buffer, one
    # full MJX reset compile less per run (~10 s on CPU).
    init = acting.Evaluator.__init__

    class _JitShim:
        """``acting.jax`` during Evaluator.__init__: ``jit(reset)`` -> zeros of its output shapes."""

        def __getattr__(self, name):  # noqa: ANN001, ANN204
            return getattr(jax, name)

        @staticmethod
        def jit(fun, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN205
            if not args and getattr(fun, "__name__", "") == "generate_eval_unroll":
                return sim_jit(fun, **kwargs)  # an MJX rollout: the simulation compile options
            if args or kwargs or getattr(fun, "__name__", "") != "reset":
                return jax.jit(fun, *args, **kwargs)

            def zeros_state(*a):  # noqa: ANN002, ANN202
                shapes = jax.eval_shape(fun, *a)
                if any(jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key) for x in jax.tree.leaves(shapes)):
                    return jax.jit(fun)(*a)  # typed keys have no zeros: compile as brax does
                return jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

            return zeros_state

    def init_without_reset_compile(self, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN202
        real, acting.jax = acting.jax, _JitShim()
        try:
            init(self, *args, **kwargs)
        finally:
            acting.jax = real

    acting.Evaluator.__init__ = init_without_reset_compile


def _sim_pmap(fun, **kwargs):  # noqa: ANN001, ANN003, ANN202
    """``jax.pmap(fun, **kwargs)`` compiled with sim_jit's CPU options (``sim_jit.compiler_options``).

    jax.pmap takes no compile options. In jax 0.10 it is a ``jit`` of a ``shard_map``, built at
    the first call by ``jax._src.pmap`` through its ``api.jit``; during each call that ``api`` is
    swapped for one whose ``jit`` adds the options. Where that internal is missing (another jax),
    or without options (GPU), this is plain ``jax.pmap``."""
    import jax

    pmapped = jax.pmap(fun, **kwargs)
    options = sim_compiler_options()
    if options is None:  # GPU: nothing to add, and no jax internals touched
        return pmapped
    try:
        from jax._src import pmap as pmap_impl
    except ImportError:  # another jax: plain pmap
        return pmapped
    api = getattr(pmap_impl, "api", None)
    if not hasattr(api, "jit") or not hasattr(pmap_impl, "_cached_shard_map"):
        return pmapped

    class _Api:
        def __getattr__(self, name):  # noqa: ANN001, ANN204
            return getattr(api, name)

        @staticmethod
        def jit(f, *args, **kw):  # noqa: ANN001, ANN002, ANN003, ANN205
            return api.jit(f, *args, compiler_options=options, **kw)

    @functools.wraps(fun)
    def call(*args, **kw):  # noqa: ANN002, ANN003, ANN202
        real, pmap_impl.api = pmap_impl.api, _Api()
        try:
            return pmapped(*args, **kw)
        finally:
            pmap_impl.api = real

    return call


class _PpoJaxShim:
    """``jax`` as brax's ppo.train sees it: its training epoch (an MJX unroll plus the SGD steps)
    is pmapped with the simulation compile options (``_sim_pmap``); everything else is jax. The
    env reset keeps the default options (legacy emitters compiled it slower: 9 -> 16 s)."""

    def __getattr__(self, name):  # noqa: ANN001, ANN204
        import jax

        return getattr(jax, name)

    @staticmethod
    def pmap(fun, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003, ANN205
        import jax

        if not args and getattr(fun, "__name__", "") == "training_epoch":
            return _sim_pmap(fun, **kwargs)
        return jax.pmap(fun, *args, **kwargs)


@contextlib.contextmanager
def _ppo_sim_programs():  # noqa: ANN202
    """During ``ppo.train``: its training epoch compiled with the simulation options."""
    from brax.training.agents.ppo import train as ppo

    real, ppo.jax = ppo.jax, _PpoJaxShim()
    try:
        yield
    finally:
        ppo.jax = real


def train(cfg: LocomotionTrainConfig, out_dir: str, progress: bool = True,
          resume_from: str | None = None) -> dict[str, Any]:
    """Run brax PPO on the joystick env; returns paths and the last eval metrics.

    ``resume_from``: a ``train_state.npz`` of an earlier run with the same network shapes; the
    run starts from its normaliser, policy and value params (brax ``restore_params``) and counts
    env steps on from the steps it had (``steps_total`` in the log, ``env_steps`` in the
    policy's meta). ``cfg.ppo.num_timesteps`` is the number of new steps."""
    from brax.training.agents.ppo import train as ppo

    _patch_jax_for_brax()
    _patch_brax_evaluator()
    os.makedirs(out_dir, exist_ok=True)
    paths = {
        "policy": os.path.join(out_dir, "policy.npz"),
        "config": os.path.join(out_dir, "policy.config.json"),
        "log": os.path.join(out_dir, "log.jsonl"),
        "png": os.path.join(out_dir, "reward.png"),
        "train_state": os.path.join(out_dir, "train_state.npz"),
    }
    save_json(cfg, paths["config"])
    if os.path.exists(paths["log"]):
        os.replace(paths["log"], paths["log"] + ".prev")

    houses = env_lib.make_houses(cfg.env)
    env = env_lib.JoystickEnv(cfg.env, houses)

    writer = None
    try:
        from tensorboardX import SummaryWriter

        writer = SummaryWriter(os.path.join(out_dir, "tb"))
    except ImportError:
        pass
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.ppo.num_timesteps, unit="step", unit_scale=True, desc="ppo")
    t0 = time.time()
    last: dict[str, Any] = {}
    offset = [0]  # env steps of the run resumed from

    def progress_fn(steps: int, metrics: dict) -> None:
        rec: dict[str, Any] = {
            "steps": int(steps),
            "steps_total": int(steps) + offset[0],
            "wall_s": time.time() - t0,
            "reward": float(metrics.get("eval/episode_reward", np.nan)),
            "reward_std": float(metrics.get("eval/episode_reward_std", np.nan)),
        }
        for term in REWARD_TERMS:
            rec[f"reward/{term}"] = float(metrics.get(f"eval/episode_{term}", np.nan))
        for k in (
            "training/sps",
            "eval/avg_episode_length",
            "training/policy_loss",
            "training/v_loss",
            "training/entropy_loss",
        ):
            if k in metrics:
                rec[k] = float(metrics[k])
        _write_json_line(paths["log"], rec)
        plot_rewards(paths["log"], paths["png"])
        if writer is not None:
            for k, v in rec.items():
                if k not in ("steps", "steps_total") and np.isfinite(v):
                    writer.add_scalar(k, v, int(steps))
            writer.flush()
        if bar is not None:
            bar.n = min(int(steps), cfg.ppo.num_timesteps)
            bar.set_postfix(reward=f"{rec['reward']:.2f}")
            bar.refresh()
        last.clear()
        last.update(rec)

    def save_fn(steps: int, make_policy, params) -> None:  # noqa: ANN001
        p = policy_lib.from_brax(params[0], params[1], cfg.ppo.activation,
                                 symmetry=cfg.ppo.policy_symmetry)
        policy_lib.save_policy(paths["policy"], p, policy_meta(cfg, steps + offset[0]))
        # every eval's policy kept (~0.8 MB each at the paper sizes), to pick one afterwards
        # (python -m bench.turn_probe DIR/snapshots/*.npz)
        snap = snapshot_path(out_dir, steps + offset[0])
        os.makedirs(os.path.dirname(snap), exist_ok=True)
        shutil.copyfile(paths["policy"], snap)
        save_train_state(paths["train_state"], params, steps + offset[0])

    p = cfg.ppo
    ppo_train = functools.partial(ppo.train, **ppo_kwargs(cfg, env))
    restore = None
    if resume_from is not None:
        template = ppo_train(num_timesteps=0)[1]  # brax returns its initial params at 0 steps
        restore, offset[0] = load_train_state(resume_from, template)
    with _ppo_sim_programs():
        _, params, _ = ppo_train(
            num_timesteps=p.num_timesteps,
            progress_fn=progress_fn,
            policy_params_fn=save_fn,
            restore_params=restore,
        )
    save_fn(last.get("steps", p.num_timesteps), None, params)
    if bar is not None:
        bar.n = cfg.ppo.num_timesteps
        bar.close()
    if writer is not None:
        writer.close()
    if not os.path.exists(paths["png"]) and os.path.exists(paths["log"]):
        plot_rewards(paths["log"], paths["png"])
    return {**paths, "last": last}


def ppo_kwargs(cfg: LocomotionTrainConfig, env) -> dict[str, Any]:  # noqa: ANN001
    """brax ``ppo.train`` arguments from the config (all but the step count and callbacks)."""
    import jax

    p = cfg.ppo
    return dict(
        environment=env,
        num_evals=p.num_evals,
        episode_length=cfg.env.episode_length,
        num_envs=p.num_envs,
        num_eval_envs=p.num_eval_envs,
        batch_size=p.batch_size,
        unroll_length=p.unroll_length,
        num_minibatches=p.num_minibatches,
        num_updates_per_batch=p.num_updates_per_batch,
        num_resets_per_eval=p.num_resets_per_eval,
        learning_rate=p.learning_rate,
        entropy_cost=p.entropy_cost,
        discounting=p.discounting,
        gae_lambda=p.gae_lambda,
        reward_scaling=p.reward_scaling,
        clipping_epsilon=p.clipping_epsilon,
        max_grad_norm=p.max_grad_norm,
        normalize_observations=p.normalize_observations,
        deterministic_eval=p.deterministic_eval,
        action_repeat=1,
        network_factory=network_factory(cfg),
        seed=p.seed,
        use_pmap_on_reset=jax.local_device_count() > 1,
    )
