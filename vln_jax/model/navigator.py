"""Recurrent-VLN-BERT-Isaac in pure JAX: language once per episode, a recurrent state per step.

Per episode: BERT over the instruction -> language tokens [L, H]; the state starts as the
language [CLS]. Per step t: ResNet-18(rgb_t) [512] and the depth CNN(depth_t) [512] are
concatenated [1024] -> Linear -> LayerNorm (-> dropout) -> one visual token [H]; 4 LXRT layers
update [state; visual] against the (fixed) language tokens; the updated state is carried to the
next step; pooler (dense + tanh) on the state -> linear action head -> logits [A].
The vision encoders run on all T frames at once (vmap), the recurrence is a ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from vln_jax.config import _check_float, _check_int, pick_preset
from vln_jax.model import bert, depth_cnn, lxrt, nn, resnet
from vln_jax.model.config import LanguageConfig
from vln_jax.model.config import preset as language_preset
from vln_jax.model.vision_config import VisionConfig, vision_preset

Params = dict


@dataclass(frozen=True)
class NavigatorConfig:
    SECTION: typing.ClassVar[str] = "navigator"
    language: LanguageConfig = dataclasses.field(default_factory=lambda: language_preset("paper"))
    vision: VisionConfig = dataclasses.field(default_factory=lambda: vision_preset("paper"))
    lxrt_layers: int = 4
    num_actions: int = 3  # 3 (forward / left / right) or 4 (with stop, long-horizon)
    visual_dropout: float = 0.1

    def __post_init__(self) -> None:
        _check_int(self, "lxrt_layers", 1, 24)
        _check_int(self, "num_actions", 3, 4)
        _check_float(self, "visual_dropout", 0.0, 0.9)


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


def init(key: jax.Array, cfg: NavigatorConfig) -> Params:
    lc, vc = cfg.language, cfg.vision
    h = lc.hidden_size
    k = jax.random.split(key, 7)
    return {
        "bert": bert.init(k[0], lc),
        "resnet": resnet.init(k[1], vc),
        "depth": depth_cnn.init(k[2], vc),
        "vis_proj": nn.dense_init(k[3], vc.rgb_dim + vc.depth_dim, h),
        "vis_norm": nn.layer_norm_init(h),
        "lxrt": lxrt.init(k[4], cfg.lxrt_layers, h, lc.num_heads, lc.intermediate_size),
        "pooler": nn.dense_init(k[5], h, h),
        "head": nn.dense_init(k[6], h, cfg.num_actions),
    }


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


def step(params: Params, state: jax.Array, visual: jax.Array, lang: jax.Array, lang_mask: jax.Array
         ) -> tuple[jax.Array, jax.Array, tuple[jax.Array, jax.Array]]:
    """One recurrent step: state [H], visual [H] -> (new state [H], logits [A], weights)."""
    x = jnp.stack([state, visual])  # [2, H]
    x, (w_cross, w_self) = lxrt.apply(params["lxrt"], x, lang, lang_mask)
    new_state = x[0]
    pooled = jnp.tanh(nn.dense(params["pooler"], new_state))  # [H]
    logits = nn.dense(params["head"], pooled)  # [A]
    return new_state, logits, (w_cross[:, :, 0], w_self[:, :, 0])  # [N, nh, L], [N, nh, 2]


def apply(params: Params, ids: jax.Array, mask: jax.Array, rgb: jax.Array, depth: jax.Array,
          cfg: NavigatorConfig, *, deterministic: bool = True, key: jax.Array | None = None,
          return_attention: bool = False) -> Outputs:
    """Teacher-forced episode: ids/mask [L]; rgb [T, h, w, 3]; depth [T, h, w, 1] -> logits [T, A].

    Padded steps (beyond an episode's length) may hold anything: step t depends only on steps
    <= t, so masking them in the loss is enough."""
    lang = encode_language(params, ids, mask, cfg)  # [L, H]
    vis = visual_tokens(params, rgb, depth, cfg, deterministic=deterministic, key=key)  # [T, H]

    def body(state, v):
        new_state, logits, w = step(params, state, v, lang, mask)
        return new_state, (logits, new_state, w)

    _, (logits, states, (w_lang, w_vis)) = jax.lax.scan(body, lang[0], vis)
    if not return_attention:
        w_lang = w_vis = None
    return Outputs(logits, states, w_lang, w_vis)
