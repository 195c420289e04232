"""Recurrent-VLN-BERT-Isaac in pure JAX: language once per episode, a recurrent state per step.

Per episode: BERT over the instruction -> language tokens [L, H]; the state starts as the
language [CLS]. Per step t: ResNet-18(rgb_t) [512] and the depth CNN(depth_t) [512] are
concatenated [1024] -> Linear -> LayerNorm (-> dropout) -> one visual token [H]; 4 LXRT layers
update [state; visual] against the (fixed) language tokens; the updated state is carried to the
next step; pooler (dense + tanh) on the state -> linear action head -> logits [A].
The vision encoders run on all T frames at once (vmap), the recurrence is a ``lax.scan``; the
LXRT cross-attention keys / values of the language are projected once per episode
(:func:`vln_jax.model.lxrt.language_kv`), not at every step. The stepwise API (:func:`step`,
:func:`memory_step`) takes them as ``lang_kv`` or, without it, projects them itself.

Mixed precision: ``NavigatorConfig.compute_dtype="bfloat16"`` casts every matrix (leaves named
``kernel``) to bf16 inside :func:`apply`, so dense / attention / conv matmuls run in bf16 with
float32 accumulation while LayerNorm, GroupNorm, BatchNorm, softmax, the recurrent state and
the params themselves (the master weights the optimiser updates) stay float32. Default
``"float32"`` (and in tests).

Memory variants (``NavigatorConfig.memory``; default ``"none"`` is the plain model above, with
the same params and outputs):

- ``"short_long"``: MGDM-style short-term memory (:mod:`vln_jax.model.memory`): the last
  ``memory_cfg.short_size`` history tokens (each step's fused visual token, the LXRT output at
  the visual position) are extra keys / values of every LXRT self-attention (queries
  ``[state; visual]``, keys ``[state; visual; memory]`` masked by count), forgotten by
  entropy-guided pooling once full; plus the long-term bank (if one is passed as ``bank=``):
  ``logits + long_weight * log(mean one-hot of the top-k retrieved actions + long_eps)``, the
  query being this step's visual token (the bank holds visual tokens of training frames,
  :func:`bank_from_episodes`). No extra params.
- ``"topological"``: the graph memory (:mod:`vln_jax.model.topo_memory`): the visual token
  updates the graph (new node when cos < ``topo_threshold``), then the state reads the nodes
  (attention + LayerNorm, params ``"topo"``) before the LXRT layers.
- ``"combined"``: both (graph read first, then LXRT with the short-term memory, then the bank).

Per step (:func:`memory_step`, carry :class:`Carry`): graph update + read -> LXRT (with
memory tokens) -> pooler / head -> bank blend -> push (fused visual token, softmax of the final
logits) into the short-term memory. :func:`apply` scans exactly this, so a closed-loop agent
stepping :func:`memory_step` reproduces the teacher-forced logits.

Previous action (``NavigatorConfig.prev_action``, default off; issue 7): a learned embedding
``params["prev_action"] [A + 1, H]`` of the action executed before this step (row A: none, at
the first step) is added to the recurrent state before the step, so the state knows what the
agent just did. In long-horizon mode a Stop leaves the robot (and so the next frame) where it
was, and without this the step after a Stop sees the same input as the Stop itself: the
session-42 CPU pilot's Stop-weighted navigator followed each subtask-ending Stop with another
at once (37 of 37 later subtasks ended without moving). Teacher forcing feeds the expert's
previous action (:func:`previous_actions` of the labels), DAgger the executed one, the closed
loop its own previous choice. Applies to every memory variant (the state is conditioned before
the graph read).

What is fed (``NavigatorConfig.prev_action_feed``): ``"all"`` (default) every previous action;
``"stop"`` only whether it was a Stop (the Stop row after a Stop, the "none" row otherwise:
:func:`fed_previous_actions`), i.e. a "new subtask" signal in long-horizon mode. Fed every
action, session 44's Stop-weighted long-horizon baseline spun in place: on the 1000 evaluation
tasks every episode ran the 160-decision budget with a 2.5 m mean path (no collision), and
each of the 16 re-evaluated with action counts repeated one turn 160 times (no forward move, no
Stop). Expert turns come in runs, so "turned before" predicts "turn now" in teacher forcing,
and in closed loop the navigator feeds itself that turn forever. A Stop-only input cannot loop
that way.

Bad input: :func:`apply` checks the shapes and dtypes of its inputs (static under jit) and
raises a ``ValueError`` naming the argument, what it got and the expected shape / dtype.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vln_jax.config import ConfigError, _check_choice, _check_float, _check_int, pick_preset
from vln_jax.model import bert, depth_cnn, lxrt, memory, nn, resnet, topo_memory
from vln_jax.model.config import LanguageConfig
from vln_jax.model.config import preset as language_preset
from vln_jax.model.memory import MemoryConfig
from vln_jax.model.vision_config import VisionConfig, vision_preset

Params = dict

COMPUTE_DTYPES: tuple[str, ...] = ("float32", "bfloat16")
MEMORY_KINDS: tuple[str, ...] = ("none", "short_long", "topological", "combined")
PREV_ACTION_FEEDS: tuple[str, ...] = ("all", "stop")  # NavigatorConfig.prev_action_feed


# NavigatorConfig.scan_unroll = 0 resolves to this per JAX backend (others: 1)
AUTO_SCAN_UNROLL: dict[str, int] = {"gpu": 8, "cpu": 1}


@dataclass(frozen=True)
class NavigatorConfig:
    SECTION: typing.ClassVar[str] = "navigator"
    language: LanguageConfig = dataclasses.field(default_factory=lambda: language_preset("paper"))
    vision: VisionConfig = dataclasses.field(default_factory=lambda: vision_preset("paper"))
    lxrt_layers: int = 4
    num_actions: int = 3  # 3 (forward / left / right) or 4 (with stop, long-horizon)
    visual_dropout: float = 0.1
    compute_dtype: str = "float32"  # matmul dtype: "float32" or "bfloat16" (f32 master weights)
    memory: str = "none"  # one of MEMORY_KINDS: none | short_long | topological | combined
    memory_cfg: MemoryConfig = dataclasses.field(default_factory=MemoryConfig)
    # recurrent steps per loop iteration of the teacher-forced scan (``lax.scan(unroll=...)``):
    # the same function, only compiled differently; 0 = auto (:data:`AUTO_SCAN_UNROLL`: 8 on a
    # GPU, where each of the T steps is a handful of small kernels and unrolling 8 made the
    # paper-preset train step 9% faster at batch 36 on an H200, session 31; 1 on CPU, where it
    # only lengthens the compile). Not part of a checkpoint's identity: a run trained with one
    # value resumes / evaluates with any other (``loop.check_checkpoint``).
    scan_unroll: int = 0
    # condition the recurrent state on the previous action (see the module docstring)
    prev_action: bool = False
    # what of it is fed: "all" (every action) or "stop" (only whether it was a Stop; 4 actions)
    prev_action_feed: str = "all"

    def __post_init__(self) -> None:
        _check_int(self, "lxrt_layers", 1, 24)
        _check_int(self, "scan_unroll", 0, 1024)
        _check_int(self, "num_actions", 3, 4)
        _check_float(self, "visual_dropout", 0.0, 0.9)
        _check_choice(self, "compute_dtype", COMPUTE_DTYPES)
        _check_choice(self, "memory", MEMORY_KINDS)
        if not isinstance(self.prev_action, bool):
            raise ConfigError(f"navigator.prev_action={self.prev_action!r}: must be true or false")
        _check_choice(self, "prev_action_feed", PREV_ACTION_FEEDS)
        if self.prev_action_feed == "stop" and self.num_actions != 4:
            raise ConfigError(f"navigator.prev_action_feed='stop' needs the Stop action (num_actions=4); "
                              f"got num_actions={self.num_actions}")
        if self.prev_action_feed != "all" and not self.prev_action:
            raise ConfigError(f"navigator.prev_action_feed={self.prev_action_feed!r} needs navigator.prev_action=true")
        if not isinstance(self.memory_cfg, MemoryConfig):
            raise ConfigError(f"navigator.memory_cfg={self.memory_cfg!r}: must be a MemoryConfig")

    @property
    def uses_short(self) -> bool:
        """Short-term memory tokens in the LXRT layers (and the long-term bank blend)."""
        return self.memory in ("short_long", "combined")

    @property
    def uses_topo(self) -> bool:
        """The topological-graph memory."""
        return self.memory in ("topological", "combined")


PRESETS = {
    "paper": NavigatorConfig(),
    "small": NavigatorConfig(language=language_preset("small"), vision=vision_preset("small"), lxrt_layers=2),
}


def preset(name: str) -> NavigatorConfig:
    return pick_preset(PRESETS, name, "navigator preset")


class Outputs(NamedTuple):
    logits: jax.Array  # [T, A]
    state: jax.Array  # [T, H] the recurrent state after each step
    lang_attention: jax.Array | None  # [T, N_lxrt, nh, L] state -> language weights
    visual_attention: jax.Array | None  # [T, N_lxrt, nh, 2] state -> [state, visual] weights
    # (with short-term memory: [T, N_lxrt, nh, 2 + short_size] -> [state, visual, memory])


def compute_params(params: Params, cfg: NavigatorConfig) -> Params:
    """The params the forward pass uses: matrices cast to ``cfg.compute_dtype`` (a no-op for
    float32). Differentiable, so gradients reach the float32 master weights."""
    if cfg.compute_dtype == "float32":
        return params
    return nn.cast_matrices(params, jnp.dtype(cfg.compute_dtype))


def _shape(x: typing.Any) -> tuple[int, ...]:
    return tuple(int(d) for d in jnp.shape(x))


def check_inputs(ids: typing.Any, mask: typing.Any, rgb: typing.Any, depth: typing.Any,
                 cfg: NavigatorConfig) -> None:
    """Raise ``ValueError`` naming the argument, its shape / dtype and the expected ones.

    Expected (one episode; vmap for batches): ``ids [L] int``, ``mask [L] bool/int`` with
    L = ``cfg.language.max_len``, ``rgb [T, h, w, 3]`` float (ImageNet-normalised, see
    ``resnet.preprocess``), ``depth [T, dh, dw, 1]`` float (see ``depth_cnn.preprocess_depth``),
    the same T >= 1 for both."""
    lc, vc = cfg.language, cfg.vision
    L = lc.max_len
    where = "navigator.apply"

    def bad(name: str, x: typing.Any, expect: str) -> ValueError:
        return ValueError(f"{where}: {name} has shape {_shape(x)} dtype {jnp.result_type(x)}; "
                          f"expected {expect}")

    if _shape(ids) != (L,) or not jnp.issubdtype(jnp.result_type(ids), jnp.integer):
        raise bad("ids", ids, f"[{L}] int32 token ids (language.max_len={L}; one episode, "
                  "vmap for batches)")
    mdt = jnp.result_type(mask)
    if _shape(mask) != (L,) or not (mdt == jnp.bool_ or jnp.issubdtype(mdt, jnp.integer)):
        raise bad("mask", mask, f"[{L}] bool (True at real tokens)")
    rgb_expect = f"[T, {vc.image_height}, {vc.image_width}, 3] float32"
    rs = _shape(rgb)
    if (len(rs) != 4 or rs[1:] != (vc.image_height, vc.image_width, 3) or rs[0] < 1
            or not jnp.issubdtype(jnp.result_type(rgb), jnp.floating)):
        raise bad("rgb", rgb, f"{rgb_expect} (ImageNet-normalised frames; uint8 RGB goes through "
                  "resnet.preprocess first)")
    ds = _shape(depth)
    d_expect = f"[{rs[0]}, {vc.depth_height}, {vc.depth_width}, 1] float32"
    if (len(ds) != 4 or ds != (rs[0], vc.depth_height, vc.depth_width, 1)
            or not jnp.issubdtype(jnp.result_type(depth), jnp.floating)):
        raise bad("depth", depth, f"{d_expect} (the same T as rgb; metres go through "
                  "depth_cnn.preprocess_depth first)")


def init(key: jax.Array, cfg: NavigatorConfig) -> Params:
    lc, vc = cfg.language, cfg.vision
    h = lc.hidden_size
    k = jax.random.split(key, 7)
    params = {
        "bert": bert.init(k[0], lc),
        "resnet": resnet.init(k[1], vc),
        "depth": depth_cnn.init(k[2], vc),
        "vis_proj": nn.dense_init(k[3], vc.rgb_dim + vc.depth_dim, h),
        "vis_norm": nn.layer_norm_init(h),
        "lxrt": lxrt.init(k[4], cfg.lxrt_layers, h, lc.num_heads, lc.intermediate_size),
        "pooler": nn.dense_init(k[5], h, h),
        "head": nn.dense_init(k[6], h, cfg.num_actions),
    }
    if cfg.uses_topo:  # extra params from a folded key: the shared ones equal the plain model's
        params["topo"] = topo_memory.init(jax.random.fold_in(key, 7), h, lc.num_heads)
    if cfg.prev_action:  # [A + 1, H]: row A is "no previous action" (the first step)
        # unit scale, as the state it is added to (a LayerNorm output); at BERT's 0.02 the table
        # is 1/50 of the state and Adam moves it ~lr per step: in a 300-step CPU pilot (lr 3e-4)
        # the navigator learned nothing from it (NOTES.md, session 43)
        params["prev_action"] = jax.random.normal(jax.random.fold_in(key, 8), (cfg.num_actions + 1, h))
    return params


def previous_actions(actions: jax.Array, num_actions: int) -> jax.Array:
    """actions [..., T] int (the actions executed at each step) -> [..., T] int32: the action
    before each step, ``num_actions`` (none) at t = 0."""
    a = jnp.asarray(actions, jnp.int32)
    first = jnp.full((*a.shape[:-1], 1), num_actions, jnp.int32)
    return jnp.concatenate([first, a[..., :-1]], axis=-1)


def fed_previous_actions(prev: jax.Array | None, cfg: NavigatorConfig) -> jax.Array | None:
    """prev [...] int32 (in [0, A]; A = none) -> what the navigator is fed, same shape: ``prev``
    itself for ``prev_action_feed="all"``; for ``"stop"`` the Stop index (A - 1) where it was a
    Stop and A (none) everywhere else. Idempotent; None stays None."""
    if prev is None or cfg.prev_action_feed == "all":
        return prev
    stop = cfg.num_actions - 1
    return jnp.where(jnp.asarray(prev) == stop, stop, cfg.num_actions).astype(jnp.int32)


def condition_state(params: Params, state: jax.Array, prev_action: jax.Array | None) -> jax.Array:
    """state [H] + the embedding of prev_action [] int32 (in [0, A]; A = none); the state
    unchanged for ``prev_action=None`` (a model without ``prev_action``)."""
    if prev_action is None:
        return state
    return state + params["prev_action"][prev_action].astype(state.dtype)


def encode_language(params: Params, ids: jax.Array, mask: jax.Array, cfg: NavigatorConfig) -> jax.Array:
    """ids [L] int32, mask [L] bool -> language tokens [L, H]."""
    return bert.apply(params["bert"], ids, None, mask, cfg=cfg.language)


def visual_tokens(params: Params, rgb: jax.Array, depth: jax.Array, cfg: NavigatorConfig, *,
                  deterministic: bool = True, key: jax.Array | None = None) -> jax.Array:
    """rgb [T, h, w, 3] ImageNet-normalised float, depth [T, h, w, 1] preprocessed -> [T, H]."""
    f_rgb = jax.vmap(lambda x: resnet.apply(params["resnet"], x, cfg.vision))(rgb)  # [T, 512]
    f_d = jax.vmap(lambda x: depth_cnn.apply(params["depth"], x, cfg.vision))(depth)  # [T, 512]
    v = nn.dense(params["vis_proj"], jnp.concatenate([f_rgb, f_d], axis=-1))  # [T, H]
    v = nn.layer_norm(params["vis_norm"], v, cfg.language.layer_norm_eps)
    return nn.dropout(key, v, cfg.visual_dropout, deterministic)


def step(params: Params, state: jax.Array, visual: jax.Array, lang: jax.Array, lang_mask: jax.Array,
         lang_kv: tuple[jax.Array, jax.Array] | None = None, prev_action: jax.Array | None = None
         ) -> tuple[jax.Array, jax.Array, tuple[jax.Array, jax.Array]]:
    """One recurrent step: state [H], visual [H] -> (new state [H], logits [A], weights).
    ``lang_kv``: :func:`lxrt.language_kv` of ``lang``, projected once per episode (None: this
    step projects the language keys / values itself; same result). ``prev_action`` [] int32:
    what is fed of the action before this step (only for a ``prev_action`` model; already
    :func:`fed_previous_actions`: :func:`apply` and :func:`memory_step`, the callers, do it;
    step through :func:`memory_step` to feed raw previous actions; :func:`condition_state`)."""
    state = condition_state(params, state, prev_action)
    x = jnp.stack([state, visual])  # [2, H]
    x, (w_cross, w_self) = lxrt.apply(params["lxrt"], x, lang, lang_mask, kv=lang_kv)
    new_state = x[0]
    pooled = jnp.tanh(nn.dense(params["pooler"], new_state))  # [H]
    logits = nn.dense(params["head"], pooled)  # [A]
    return new_state, logits, (w_cross[:, :, 0], w_self[:, :, 0])  # [N, nh, L], [N, nh, 2]


def apply(params: Params, ids: jax.Array, mask: jax.Array, rgb: jax.Array, depth: jax.Array,
          cfg: NavigatorConfig, *, deterministic: bool = True, key: jax.Array | None = None,
          return_attention: bool = False, bank: memory.Bank | None = None,
          prev_actions: jax.Array | None = None) -> Outputs:
    """Teacher-forced episode: ids/mask [L]; rgb [T, h, w, 3]; depth [T, h, w, 1] -> logits [T, A].

    ``prev_actions`` [T] int32: the action before each step (:func:`previous_actions` of the
    executed actions); required by a ``prev_action`` model, refused by any other.

    ``bank``: the long-term memory (only with ``memory`` short_long / combined); the memory
    variants scan :func:`memory_step` (see the module docstring).

    Padded steps (beyond an episode's length) may hold anything: step t depends only on steps
    <= t, so masking them in the loss is enough. Inputs are checked (:func:`check_inputs`);
    the matrices run in ``cfg.compute_dtype`` (:func:`compute_params`)."""
    check_inputs(ids, mask, rgb, depth, cfg)
    _check_prev_actions(prev_actions, jnp.shape(rgb)[0], cfg)
    _check_bank(bank, cfg)
    prev_actions = fed_previous_actions(prev_actions, cfg)
    params = compute_params(params, cfg)
    lang = encode_language(params, ids, mask, cfg)  # [L, H]
    vis = visual_tokens(params, rgb, depth, cfg, deterministic=deterministic, key=key)  # [T, H]
    if cfg.memory != "none":
        return recur(params, lang, mask, vis, cfg, bank=bank, return_attention=return_attention,
                     prev_actions=prev_actions)
    out = scan_steps(params, lang, mask, vis, unroll=resolved_scan_unroll(cfg), prev_actions=prev_actions)
    if not return_attention:
        out = out._replace(lang_attention=None, visual_attention=None)
    return out


def _check_prev_actions(prev_actions: typing.Any, t: int, cfg: NavigatorConfig) -> None:
    if cfg.prev_action and prev_actions is None:
        raise ValueError("navigator.apply: this navigator has prev_action=True and needs prev_actions "
                         f"[{t}] int32 (navigator.previous_actions of the executed actions)")
    if not cfg.prev_action and prev_actions is not None:
        raise ValueError("navigator.apply: prev_actions given, but this navigator has prev_action=False")
    if prev_actions is not None and (_shape(prev_actions) != (t,)
                                     or not jnp.issubdtype(jnp.result_type(prev_actions), jnp.integer)):
        raise ValueError(f"navigator.apply: prev_actions has shape {_shape(prev_actions)} dtype "
                         f"{jnp.result_type(prev_actions)}; expected [{t}] int32 in [0, {cfg.num_actions}]")


def resolved_scan_unroll(cfg: NavigatorConfig, backend: str | None = None) -> int:
    """The ``lax.scan`` unroll of the teacher-forced recurrence: ``cfg.scan_unroll``, or for 0
    (auto) :data:`AUTO_SCAN_UNROLL` of ``backend`` (default: JAX's default backend)."""
    if cfg.scan_unroll:
        return cfg.scan_unroll
    return AUTO_SCAN_UNROLL.get(backend or jax.default_backend(), 1)


def scan_steps(params: Params, lang: jax.Array, lang_mask: jax.Array, vis: jax.Array, *,
               unroll: int = 1, prev_actions: jax.Array | None = None) -> Outputs:
    """The recurrence without memory: lang [L, H] (:func:`encode_language`), lang_mask [L],
    vis [T, H] (:func:`visual_tokens`) -> :class:`Outputs` with the attention weights.
    ``params``: the compute params (:func:`compute_params`). The language keys / values are
    projected once, then :func:`step` is scanned over T from the [CLS] token, ``unroll`` steps
    per loop iteration (``NavigatorConfig.scan_unroll``). ``prev_actions`` [T] int32 or None
    (as in :func:`apply`)."""
    lang_kv = lxrt.language_kv(params["lxrt"], lang)  # ([N, L, nh, dh], [N, L, nh, dh])

    def body(state, xs):
        v, prev = xs
        new_state, logits, w = step(params, state, v, lang, lang_mask, lang_kv, prev)
        return new_state, (logits, new_state, w)

    _, (logits, states, (w_lang, w_vis)) = jax.lax.scan(body, lang[0], (vis, prev_actions), unroll=unroll)
    return Outputs(logits, states, w_lang, w_vis)


# ---------------------------------------------------------------------------------------------
# Memory variants: a stepwise API (closed loop) and its scan (teacher forcing)
# ---------------------------------------------------------------------------------------------


class Carry(NamedTuple):
    """The per-episode recurrent carry of :func:`memory_step` (None: that memory is off)."""

    state: jax.Array  # [H] the recurrent state
    short: memory.ShortTermMemory | None  # tokens [N, H], conf [N, A], count []
    topo: topo_memory.TopoMemory | None  # features [C, H], adjacency [C, C], count [], last []


def init_carry(lang: jax.Array, cfg: NavigatorConfig) -> Carry:
    """lang [L, H] (from :func:`encode_language`) -> the carry before the first step: the state
    is the language [CLS], the memories are empty."""
    h, mc = cfg.language.hidden_size, cfg.memory_cfg
    short = memory.short_init(mc.short_size, h, cfg.num_actions) if cfg.uses_short else None
    topo = topo_memory.empty(mc.topo_capacity, h) if cfg.uses_topo else None
    return Carry(lang[0], short, topo)


def _check_bank(bank: memory.Bank | None, cfg: NavigatorConfig) -> None:
    if bank is not None and not cfg.uses_short:
        raise ValueError(f"navigator: a long-term memory bank needs navigator.memory in "
                         f"['short_long', 'combined']; got memory={cfg.memory!r}")
    if bank is not None and bank.features.shape[-1] != cfg.language.hidden_size:
        raise ValueError(f"navigator: bank features have size {bank.features.shape[-1]}; "
                         f"expected hidden_size={cfg.language.hidden_size}")


def memory_step(params: Params, carry: Carry, visual: jax.Array, lang: jax.Array,
                lang_mask: jax.Array, cfg: NavigatorConfig, bank: memory.Bank | None = None,
                lang_kv: tuple[jax.Array, jax.Array] | None = None, prev_action: jax.Array | None = None
                ) -> tuple[Carry, jax.Array, tuple[jax.Array, jax.Array]]:
    """One step of any variant: visual [H] -> (carry, logits [A], (lang weights [N, nh, L],
    self weights [N, nh, 2 (+ short_size)])). ``params`` are the compute params
    (:func:`compute_params`). ``memory="none"`` is exactly :func:`step`; ``lang_kv`` and
    ``prev_action`` as there (``prev_action`` is required by, and only taken by, a
    ``prev_action`` model)."""
    _check_bank(bank, cfg)
    if cfg.prev_action != (prev_action is not None):
        raise ValueError(f"navigator.memory_step: navigator.prev_action={cfg.prev_action} but prev_action "
                         f"{'missing' if prev_action is None else 'given'}")
    prev_action = fed_previous_actions(prev_action, cfg)
    if cfg.memory == "none":
        state, logits, w = step(params, carry.state, visual, lang, lang_mask, lang_kv, prev_action)
        return Carry(state, None, None), logits, w
    mc = cfg.memory_cfg
    state, short, topo = carry
    state = condition_state(params, state, prev_action)
    if topo is not None:
        topo = topo_memory.update(topo, visual, mc.topo_threshold)
        state, _ = topo_memory.read(params["topo"], topo, state)
    x = jnp.stack([state, visual])  # [2, H]
    if short is not None:
        x, (w_cross, w_self) = memory.lxrt_apply(params["lxrt"], x, lang, lang_mask, short.tokens,
                                                 memory.short_mask(short), kv=lang_kv)
    else:
        x, (w_cross, w_self) = lxrt.apply(params["lxrt"], x, lang, lang_mask, kv=lang_kv)
    new_state = x[0]
    pooled = jnp.tanh(nn.dense(params["pooler"], new_state))  # [H]
    logits = nn.dense(params["head"], pooled)  # [A]
    if bank is not None:
        prior = memory.action_prior(bank, visual, mc.long_topk, cfg.num_actions)  # [A]
        logits = memory.blend_logits(logits, prior, mc.long_weight, mc.long_eps)
    if short is not None:
        probs = jax.lax.stop_gradient(jax.nn.softmax(logits.astype(jnp.float32)))  # [A]
        short = memory.short_push(short, x[1], probs)
    return Carry(new_state, short, topo), logits, (w_cross[:, :, 0], w_self[:, :, 0])


def recur(params: Params, lang: jax.Array, mask: jax.Array, vis: jax.Array, cfg: NavigatorConfig,
          *, bank: memory.Bank | None = None, return_attention: bool = False,
          prev_actions: jax.Array | None = None) -> Outputs:
    """The recurrence of :func:`apply` on precomputed tokens (compute params): lang [L, H],
    mask [L], vis [T, H] (, prev_actions [T] int32 for a ``prev_action`` model) ->
    :class:`Outputs`, a ``lax.scan`` of :func:`memory_step` (any variant; the memory variants
    of :func:`apply` are exactly this)."""
    _check_bank(bank, cfg)
    lang_kv = lxrt.language_kv(params["lxrt"], lang)  # ([N, L, nh, dh], [N, L, nh, dh])

    def body(carry, xs):
        v, prev = xs
        carry, logits, w = memory_step(params, carry, v, lang, mask, cfg, bank, lang_kv, prev)
        return carry, (logits, carry.state, w)

    _, (logits, states, (w_lang, w_vis)) = jax.lax.scan(body, init_carry(lang, cfg), (vis, prev_actions),
                                                        unroll=resolved_scan_unroll(cfg))
    if not return_attention:
        w_lang = w_vis = None
    return Outputs(logits, states, w_lang, w_vis)


def bank_from_episodes(params: Params, rgb: typing.Any, depth: typing.Any, actions: typing.Any,
                       valid: typing.Any, cfg: NavigatorConfig, capacity: int | None = None
                       ) -> memory.Bank:
    """Long-term memory from training episodes: rgb [E, T, h, w, 3], depth [E, T, dh, dw, 1]
    (preprocessed as for :func:`apply`), expert actions [E, T] int, valid [E, T] bool -> a
    :class:`memory.Bank` of the valid steps' visual tokens (:func:`visual_tokens`,
    deterministic) and actions. One jitted call per episode (one compile per T)."""
    f = episode_features(params, rgb, depth, cfg)
    return memory.build_bank(f, np.asarray(actions), valid, capacity, cfg.num_actions)


def episode_features(params: Params, rgb: typing.Any, depth: typing.Any, cfg: NavigatorConfig) -> np.ndarray:
    """[E, T, H] float32 host array: :func:`visual_tokens` (deterministic) of every step of
    rgb [E, T, h, w, 3] / depth [E, T, dh, dw, 1], one jitted call per episode."""
    p = compute_params(params, cfg)
    return np.stack([np.asarray(jax.device_get(_visual_tokens_jit(p, jnp.asarray(r), jnp.asarray(d), cfg)))
                     for r, d in zip(rgb, depth)])


# one jitted wrapper for every call of episode_features (eval.bank calls it once per chunk)
_visual_tokens_jit = jax.jit(visual_tokens, static_argnums=3)
