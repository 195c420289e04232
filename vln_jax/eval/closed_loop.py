"""Closed-loop evaluation: an agent drives the Go2 in MJX, one decision per discrete action.

An :class:`Agent` is a pair of pure functions closed over its static config:

- ``init(params, ep) -> carry``: per-episode state (the navigator encodes the instruction once
  and starts its recurrent state at the language CLS token);
- ``act(params, carry, state, key) -> (carry, probs, attention)``: from the nav env state (its
  ``frame`` is the observation at the current pose, rendered from the robot's real camera pose)
  to action probabilities ``probs [4]`` in the env's action order (STOP, FORWARD, LEFT, RIGHT)
  and, for the navigator, the attention weights of this step.

:func:`make_rollout` builds one jitted function ``(params, episodes, key) -> (final NavState,
StepRecord)`` that vmaps a ``lax.scan`` over decisions across a batch of episodes (each in its
own house). The greedy action (argmax of ``probs``) is taken; a finished episode is frozen by
the env; an agent that does not look (``Agent.looks=False``: the baselines) gets no rendered
frames (``nav.step(..., with_frame=False)``), which saves the renderer's compile and run time.
Baselines: :func:`random_agent`, :func:`forward_agent`, :func:`oracle_agent` (the PD expert
re-planning on the geodesic field), and :func:`baseline_agent`, all three behind one run-time
index (one compile for every baseline).

Navigator action indices map to env actions by :data:`NAVIGATOR_TO_ENV` (forward, left, right,
then stop for 4-action checkpoints), the order of the training labels
(``vln_jax.data.go2_matterport.ACTION_STRINGS`` + stop).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax import precision
from vln_jax.model import depth_cnn, navigator, resnet
from vln_jax.model.navigator import NavigatorConfig
from vln_jax.nav import env as nav
from vln_jax.nav import expert
from vln_jax.sim_jit import sim_jit
from vln_jax.world import geodesic
from vln_jax.world.scene_arrays import SceneArrays

NUM_ENV_ACTIONS = 4
NAVIGATOR_TO_ENV = (expert.FORWARD, expert.LEFT, expert.RIGHT, expert.STOP)  # navigator index -> env id


class EpisodeInputs(NamedTuple):
    """One evaluation episode (batch: leading axis B on every field)."""

    scene: SceneArrays  # the house (render + contact)
    free: jax.Array  # [G, G] bool occupancy grid at the robot's clearance (expert re-planning)
    fields: jax.Array  # [MAX_SUBTASKS, G, G] float32 geodesic distance to each subtask's goal set
    n_subtasks: jax.Array  # [] int32 (1 for R2R-style episodes)
    start: jax.Array  # [3] float32 x, y (metres, world), yaw (rad)
    ids: jax.Array  # [L] int32 instruction tokens
    lang_mask: jax.Array  # [L] bool
    cam_offset: jax.Array | None = None  # [3] float32 camera trunk-frame position (None: the env's mount)


class StepRecord(NamedTuple):
    """What each decision did (batch and time: [B, T, ...])."""

    action: jax.Array  # [] int32 env action taken
    probs: jax.Array  # [4] float32 action probabilities (env order)
    was_done: jax.Array  # [] bool: the episode had already ended (step ignored)
    pos: jax.Array  # [3] float32 trunk position after the action, metres (world)
    quat: jax.Array  # [4] float32 trunk orientation after the action, wxyz
    distance: jax.Array  # [] float32 geodesic distance to the current subtask goal after it
    subtask: jax.Array  # [] int32 subtask index after the action
    lang_attention: jax.Array  # [N, nh, L] state -> language (zeros unless recorded)
    visual_attention: jax.Array  # [N, nh, 2] state -> [state, visual] (zeros unless recorded)


class Agent(NamedTuple):
    name: str
    init: Callable[[Any, EpisodeInputs], Any]
    act: Callable[[Any, Any, nav.NavState, jax.Array], tuple[Any, jax.Array, tuple[jax.Array, jax.Array]]]
    attention_shape: tuple[tuple[int, ...], tuple[int, ...]] = ((1, 1, 1), (1, 1, 2))
    looks: bool = True  # reads state.frame; False: the rollout renders no frames (nav with_frame=False)


def _legal(long_horizon: bool) -> jax.Array:
    """[4] bool: the actions the task mode allows (no stop in 3-action mode)."""
    return jnp.array([long_horizon, True, True, True])


def own_choice(probs: jax.Array, to_env: jax.Array, long_horizon: bool) -> jax.Array:
    """[] int32 navigator index of the action :func:`make_rollout` will take from ``probs`` [4]
    (env order; its argmax over the legal actions): what a ``prev_action`` navigator is fed as
    its previous action at the next decision. ``to_env`` [A]: navigator index -> env id."""
    a_env = jnp.argmax(jnp.where(_legal(long_horizon), probs, -1.0))
    return jnp.argmax(to_env == a_env).astype(jnp.int32)


def _no_attention(agent_shape: tuple[tuple[int, ...], tuple[int, ...]]) -> tuple[jax.Array, jax.Array]:
    return jnp.zeros(agent_shape[0], jnp.float32), jnp.zeros(agent_shape[1], jnp.float32)


def random_agent(long_horizon: bool) -> Agent:
    """Uniform over the legal actions."""
    legal = _legal(long_horizon)  # [4]

    def act(params, carry, state, key):  # noqa: ANN001, ANN202
        u = jax.random.uniform(key, (NUM_ENV_ACTIONS,))  # the draw, as a one-hot "distribution"
        onehot = jax.nn.one_hot(jnp.argmax(jnp.where(legal, u, -1.0)), NUM_ENV_ACTIONS)
        return carry, onehot, _no_attention(((1, 1, 1), (1, 1, 2)))

    return Agent("random", lambda params, ep: (), act, looks=False)


def forward_agent() -> Agent:
    """Always "move forward" (the majority class of the expert data)."""

    def act(params, carry, state, key):  # noqa: ANN001, ANN202
        return carry, jax.nn.one_hot(expert.FORWARD, NUM_ENV_ACTIONS), _no_attention(((1, 1, 1), (1, 1, 2)))

    return Agent("forward", lambda params, ep: (), act, looks=False)


def stop_agent() -> Agent:
    """Always Stop (long-horizon only): the stand-still floor of the long-horizon metrics. It ends
    each subtask where it stands, so it succeeds exactly on the subtasks whose goal is within the
    success distance of the start (later subtasks start where the robot stood)."""

    def act(params, carry, state, key):  # noqa: ANN001, ANN202
        return carry, jax.nn.one_hot(expert.STOP, NUM_ENV_ACTIONS), _no_attention(((1, 1, 1), (1, 1, 2)))

    return Agent("stop", lambda params, ep: (), act, looks=False)


def oracle_agent(cfg: nav.NavConfig, ecfg: expert.ExpertConfig | None = None) -> Agent:
    """The PD expert re-planning from the current pose on the current subtask's field."""
    ecfg = ecfg or expert.ExpertConfig()  # the same expert that generated the dataset

    def init(params, ep):  # noqa: ANN001, ANN202
        return ep.free

    def act(params, free, state, key):  # noqa: ANN001, ANN202
        grid = geodesic.Grid(free=free, origin=state.grid_origin)
        a = expert.expert_action(state.fields[state.subtask], grid, state.data.qpos[:3], state.data.qpos[3:7],
                                 ecfg, cfg.geodesic, with_stop=cfg.long_horizon)
        return free, jax.nn.one_hot(a, NUM_ENV_ACTIONS), _no_attention(((1, 1, 1), (1, 1, 2)))

    return Agent("oracle", init, act, looks=False)


BASELINES = ("random", "forward", "oracle", "stop")  # baseline_agent's params: the index of one


def baseline_agent(cfg: nav.NavConfig, ecfg: expert.ExpertConfig | None = None) -> Agent:
    """The baselines in one agent, the one that acts chosen at run time by ``params``
    (an int32 index into :data:`BASELINES`, not batched), so every baseline runs one compiled
    rollout (``lax.switch`` on an unbatched index stays a conditional under vmap: only the
    chosen baseline is computed). Each branch is the corresponding single agent's ``act``."""
    rnd, fwd, orc, stp = random_agent(cfg.long_horizon), forward_agent(), oracle_agent(cfg, ecfg), stop_agent()
    branches = (lambda free, s, k: rnd.act(None, (), s, k)[1],  # BASELINES order
                lambda free, s, k: fwd.act(None, (), s, k)[1],
                lambda free, s, k: orc.act(None, free, s, k)[1],
                lambda free, s, k: stp.act(None, (), s, k)[1])

    def init(params, ep):  # noqa: ANN001, ANN202
        return ep.free  # the oracle's carry; the others ignore it

    def act(params, free, state, key):  # noqa: ANN001, ANN202
        probs = jax.lax.switch(jnp.clip(params, 0, len(branches) - 1), branches, free, state, key)
        return free, probs, _no_attention(((1, 1, 1), (1, 1, 2)))

    return Agent("baseline", init, act, looks=False)


def navigator_frame_inputs(frame, ncfg: NavigatorConfig) -> tuple[jax.Array, jax.Array]:  # noqa: ANN001
    """A rendered frame (rgb [H, W, 3] uint8, depth [H, W] metres) -> the navigator's inputs
    rgb [1, h, w, 3], depth [1, h, w, 1], preprocessed exactly as in training
    (``vln_jax.train.data``)."""
    vc = ncfg.vision
    r = resnet.preprocess(frame.rgb, vc.rgb_mean, vc.rgb_std, (vc.image_height, vc.image_width))
    d = depth_cnn.preprocess_depth(frame.depth, vc.depth_mean, vc.depth_std, vc.depth_fill,
                                   (vc.depth_height, vc.depth_width))
    return r[None], d[None]


def navigator_agent(ncfg: NavigatorConfig, long_horizon: bool) -> Agent:
    """Recurrent-VLN-BERT: language encoded once, one visual token and one LXRT step per decision."""
    if ncfg.memory != "none":
        raise ValueError(f"navigator_agent: navigator.memory={ncfg.memory!r}; a memory navigator steps "
                         f"through memory_navigator_agent")
    if long_horizon and ncfg.num_actions != 4:
        raise ValueError(
            f"navigator_agent: long-horizon tasks need a 4-action checkpoint (with stop); "
            f"this one has num_actions={ncfg.num_actions}")
    if not long_horizon and ncfg.num_actions != 3:
        raise ValueError(
            f"navigator_agent: R2R-style (3-action) episodes need num_actions=3; this checkpoint "
            f"has num_actions={ncfg.num_actions}")
    to_env = jnp.asarray(NAVIGATOR_TO_ENV[: ncfg.num_actions], jnp.int32)  # [A]
    lc = ncfg.language
    n_layers = ncfg.lxrt_layers
    heads = lc.num_heads

    none = jnp.int32(ncfg.num_actions)  # "no previous action" before the first decision

    def init(params, ep):  # noqa: ANN001, ANN202
        p = navigator.compute_params(params, ncfg)
        lang = navigator.encode_language(p, ep.ids, ep.lang_mask, ncfg)  # [L, H]
        return lang[0], lang, ep.lang_mask, none

    def act(params, carry, state, key):  # noqa: ANN001, ANN202
        h, lang, mask, prev = carry  # prev [] int32: this agent's previous choice (navigator index)
        p = navigator.compute_params(params, ncfg)
        rgb, depth = navigator_frame_inputs(state.frame, ncfg)
        vis = navigator.visual_tokens(p, rgb, depth, ncfg)[0]  # [H]
        # memory_step of a memory-free navigator is exactly navigator.step, plus what a
        # prev_action navigator is fed (navigator.fed_previous_actions), done in one place there
        c, logits, (w_lang, w_vis) = navigator.memory_step(p, navigator.Carry(h, None, None), vis, lang, mask, ncfg,
                                                           prev_action=prev if ncfg.prev_action else None)
        h = c.state
        probs_a = jax.nn.softmax(logits.astype(jnp.float32))  # [A]
        probs = jnp.zeros(NUM_ENV_ACTIONS, jnp.float32).at[to_env].set(probs_a)  # [4] env order
        return ((h, lang, mask, own_choice(probs, to_env, long_horizon)), probs,
                (w_lang.astype(jnp.float32), w_vis.astype(jnp.float32)))

    return Agent("navigator", init, act, ((n_layers, heads, lc.max_len), (n_layers, heads, 2)))


def with_matmul_precision(agent: Agent, name: str | None) -> Agent:
    """``agent`` with its ``init`` / ``act`` traced under ``jax.default_matmul_precision(name)``
    (``vln_jax.precision``): the navigator's convs and matmuls at ``name`` (e.g.
    "tensorfloat32" on a GPU), the physics and renderer of the rollout around them at the
    process default. None: ``agent`` unchanged."""
    if precision.check_matmul_precision(name) is None:
        return agent
    return agent._replace(init=precision.scoped(agent.init, name), act=precision.scoped(agent.act, name))


def num_decisions(cfg: nav.NavConfig) -> int:
    """Decisions that fit the control-step budget (3200 / 20 = 160 by default)."""
    return -(-cfg.max_control_steps // cfg.steps_per_action)


def make_rollout(env: nav.NavEnv, agent: Agent, record_attention: bool = False,
                 decisions: int | None = None) -> Callable:
    """jit(vmap(one episode)): ``(params, episodes [B], key) -> (NavState [B], StepRecord [B, T])``."""
    t_max = num_decisions(env.cfg) if decisions is None else int(decisions)
    legal = _legal(env.cfg.long_horizon)

    def one(params, ep: EpisodeInputs, key: jax.Array):  # noqa: ANN202
        s0 = nav.reset(env, ep.scene, ep.fields, ep.n_subtasks, ep.start, ep.cam_offset, with_frame=agent.looks)
        c0 = agent.init(params, ep)

        def body(carry, k):  # noqa: ANN001, ANN202
            s, c = carry
            c, probs, (w_lang, w_vis) = agent.act(params, c, s, k)
            a = jnp.argmax(jnp.where(legal, probs, -1.0)).astype(jnp.int32)
            s2 = nav.step(env, s, a, with_frame=agent.looks)
            if not record_attention:
                w_lang, w_vis = _no_attention(((1, 1, 1), (1, 1, 2)))
            rec = StepRecord(a, probs, s.done, s2.data.qpos[:3], s2.data.qpos[3:7], s2.distance, s2.subtask,
                             w_lang, w_vis)
            return (s2, c), rec

        (s_t, _), recs = jax.lax.scan(body, (s0, c0), jax.random.split(key, t_max))
        return s0, s_t, recs

    # vmap of a jit: JAX traces one episode and batches that trace, instead of tracing the episode
    # (its reset and agent init outside the time scan) under vmap; the same batched program, its
    # outputs bit-identical, traced ~13% faster (navigator rollout of tests/eval/test_closed_loop.py)
    batched = jax.vmap(jax.jit(one), in_axes=(None, 0, 0))

    @sim_jit
    def run(params, episodes: EpisodeInputs, key: jax.Array):  # noqa: ANN202
        b = episodes.start.shape[0]
        return batched(params, episodes, jax.random.split(key, b))

    return run


def episode_results(s0: nav.NavState, s_t: nav.NavState, recs: StepRecord, gt_length: np.ndarray,
                    gt_steps: np.ndarray | None = None) -> list[dict[str, Any]]:
    """Host-side: per-episode trajectories and bookkeeping for :mod:`vln_jax.nav.metrics`.

    Each dict: ``dist`` [T+1] geodesic distance to the goal (index 0 = start), ``xy`` [T+1, 2],
    ``valid`` [T+1], ``actions`` [T], plus ``fell``, ``collisions``, ``control_steps``,
    ``subtask_success`` / ``subtask_ne`` (long-horizon) and ``gt_length``."""
    d0 = np.asarray(s0.distance)  # [B]
    xy0 = np.asarray(s0.data.qpos[:, :2])  # [B, 2]
    dist = np.asarray(recs.distance)  # [B, T]
    xy = np.asarray(recs.pos)[..., :2]  # [B, T, 2]
    was_done = np.asarray(recs.was_done)  # [B, T]
    acts = np.asarray(recs.action)  # [B, T]
    out = []
    for i in range(d0.shape[0]):
        steps = ~was_done[i]  # [T] decisions that happened
        out.append({
            "dist": np.concatenate([[d0[i]], dist[i]]),
            "xy": np.concatenate([xy0[i][None], xy[i]]),
            "valid": np.concatenate([[True], steps]),
            "actions": acts[i][steps],
            "fell": bool(np.asarray(s_t.fell)[i]),
            "collisions": int(np.asarray(s_t.collisions)[i]),
            "control_steps": int(np.asarray(s_t.control_steps)[i]),
            "n_subtasks": int(np.asarray(s_t.n_subtasks)[i]),
            "subtask_success": np.asarray(s_t.subtask_success)[i],
            "subtask_ne": np.asarray(s_t.subtask_ne)[i],
            "gt_length": float(gt_length[i]),
            "gt_steps": None if gt_steps is None else np.asarray(gt_steps[i]),
        })
    return out


def memory_navigator_agent(ncfg: NavigatorConfig, long_horizon: bool, bank=None) -> Agent:  # noqa: ANN001
    """The navigator with its memory variant (``ncfg.memory``): one :func:`navigator.memory_step`
    per decision, the carry holding the recurrent state and the memory buffers (so its
    decisions equal the teacher-forced ``navigator.apply(..., bank=bank)`` on the same frames).

    ``bank``: an optional long-term memory (:class:`vln_jax.model.memory.Bank`, needs memory
    short_long / combined). It is closed over, i.e. baked into the compiled rollout as a
    constant: fine for banks of a few thousand entries; for a very large bank prefer a smaller
    ``capacity`` in ``build_bank``. ``ncfg.memory="none"`` behaves as :func:`navigator_agent`.
    The visual attention covers [state, visual] (+ the short-term memory slots)."""
    if long_horizon and ncfg.num_actions != 4:
        raise ValueError(
            f"memory_navigator_agent: long-horizon tasks need a 4-action checkpoint (with stop); "
            f"this one has num_actions={ncfg.num_actions}")
    if not long_horizon and ncfg.num_actions != 3:
        raise ValueError(
            f"memory_navigator_agent: R2R-style (3-action) episodes need num_actions=3; this "
            f"checkpoint has num_actions={ncfg.num_actions}")
    navigator._check_bank(bank, ncfg)
    to_env = jnp.asarray(NAVIGATOR_TO_ENV[: ncfg.num_actions], jnp.int32)  # [A]
    lc = ncfg.language
    n_layers, heads = ncfg.lxrt_layers, lc.num_heads
    n_vis = 2 + (ncfg.memory_cfg.short_size if ncfg.uses_short else 0)

    none = jnp.int32(ncfg.num_actions)  # "no previous action" before the first decision

    def init(params, ep):  # noqa: ANN001, ANN202
        p = navigator.compute_params(params, ncfg)
        lang = navigator.encode_language(p, ep.ids, ep.lang_mask, ncfg)  # [L, H]
        return navigator.init_carry(lang, ncfg), lang, ep.lang_mask, none

    def act(params, carry, state, key):  # noqa: ANN001, ANN202
        c, lang, mask, prev = carry  # prev [] int32: this agent's previous choice (navigator index)
        p = navigator.compute_params(params, ncfg)
        rgb, depth = navigator_frame_inputs(state.frame, ncfg)
        vis = navigator.visual_tokens(p, rgb, depth, ncfg)[0]  # [H]
        c, logits, (w_lang, w_vis) = navigator.memory_step(p, c, vis, lang, mask, ncfg, bank,
                                                           prev_action=prev if ncfg.prev_action else None)
        probs_a = jax.nn.softmax(logits.astype(jnp.float32))  # [A]
        probs = jnp.zeros(NUM_ENV_ACTIONS, jnp.float32).at[to_env].set(probs_a)  # [4] env order
        return ((c, lang, mask, own_choice(probs, to_env, long_horizon)), probs,
                (w_lang.astype(jnp.float32), w_vis.astype(jnp.float32)))

    return Agent(f"navigator_{ncfg.memory}", init, act,
                 ((n_layers, heads, lc.max_len), (n_layers, heads, n_vis)))
