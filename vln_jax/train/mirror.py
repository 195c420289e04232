"""Left/right mirror augmentation of navigator training batches.

A training episode seen in a mirror is another valid episode: every frame flipped left to right
(RGB and depth), every "turn left" a "turn right" and back, and the instruction's "left" and
"right" swapped. Feeding a random half of each batch mirrored gives the navigator as many left
turns as right ones; without it the session-44 CPU pilot and session 42's topological GPU row
collapsed onto one turn direction (Turn left recall 0; NOTES.md, session 44).

- :func:`mirror_batch` mirrors the episodes of a batch (TRAIN_KEYS layout, optionally
  ``executed``) where ``flip`` is set; the others are unchanged, bit for bit.
- :func:`augment` draws ``flip`` with probability ``OptimConfig.mirror`` per episode from a key
  and applies it; with ``mirror == 0`` it returns the batch itself (no op is traced).
- :func:`token_pairs` finds the vocab ids to swap ("left" <-> "right" as whole words).

Navigator actions are (forward, left, right[, stop]): indices 1 and 2 swap, forward and Stop stay.

How exact the mirror world is (tests/world/test_mirror_render.py, against the renderer): both Go2
camera mounts are on the trunk's centre plane, and a house mirrored about the camera's vertical
plane renders the flipped frame's **depth and semantic ids bit for bit**. **RGB is not**: the
fixed sun (``world.render.SUN_DIR``) has a sideways component and the floor / wall patterns are
anchored to world coordinates, so a flipped RGB frame is the mirrored house lit by a mirrored sun
with mirrored patterns (20-24 levels of 255 on the side faces; exact with the sun mirrored and
plain patterns): the augmentation also varies the lighting side. Frames are flipped after
preprocessing; the bilinear resize commutes with the flip to float32 rounding at the small
preset's 64 x 64 and to ~1e-4 at 224 x 224 (the scale rounded to float32). The Go2's trunk inertia
has small off-diagonal terms, so its gait is not exactly mirror-symmetric either. The long-term
memory bank of evaluation (built from unmirrored training frames) is not affected: training steps
do not read it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp

from vln_jax.config import ConfigError

# navigator action indices (forward, left, right[, stop]; eval.closed_loop.NAVIGATOR_TO_ENV, not
# imported: it would load the simulator into every training module; test_mirror checks they agree)
LEFT, RIGHT = 1, 2
KEY_STREAM = 0x6D6972  # fold_in of a train step's key that draws its flips (its dropout keys are unchanged)
MIRROR_WORDS: tuple[tuple[str, str], ...] = (("left", "right"),)  # whole-word vocab entries swapped


def token_pairs(vocab: Mapping[str, int], words: Sequence[tuple[str, str]] = MIRROR_WORDS) -> tuple[tuple[int, int], ...]:
    """The ``(id_a, id_b)`` vocab ids of each mirrored word pair that has both words as whole
    tokens. A pair with neither word (a corpus without them, e.g. long-horizon instructions) is
    skipped; a pair with only one raises :class:`ConfigError` (a mirrored instruction could not
    say the other)."""
    out = []
    for a, b in words:
        ia, ib = vocab.get(a), vocab.get(b)
        if ia is None and ib is None:
            continue
        if ia is None or ib is None:
            have, lack = (a, b) if ia is not None else (b, a)
            raise ConfigError(f"optim.mirror: the vocab has {have!r} but not {lack!r} as a whole word, so a "
                              f"mirrored instruction cannot swap them; train without --mirror or with a vocab "
                              f"that has both")
        out.append((int(ia), int(ib)))
    return tuple(out)


def swap_values(x: jax.Array, pairs: Sequence[tuple[int, int]], where: jax.Array) -> jax.Array:
    """``x`` [B, ...] int with each pair's two values exchanged in the rows where ``where`` [B] bool."""
    w = where.reshape(where.shape + (1,) * (x.ndim - 1))
    out = x
    for a, b in pairs:
        out = jnp.where(w & (x == a), b, jnp.where(w & (x == b), a, out))
    return out.astype(x.dtype)


def flip_width(frames: jax.Array, where: jax.Array) -> jax.Array:
    """``frames`` [B, T, H, W, C] with the rows where ``where`` [B] bool flipped along W."""
    return jnp.where(where[:, None, None, None, None], frames[:, :, :, ::-1], frames)


def mirror_batch(b: Mapping[str, Any], flip: jax.Array, pairs: Sequence[tuple[int, int]]) -> dict[str, Any]:
    """Batch ``b`` (ids [B, L], rgb [B, T, h, w, 3], depth [B, T, dh, dw, 1], actions [B, T],
    optionally executed [B, T]; other keys pass through) with episode ``i`` mirrored where
    ``flip[i]``: frames flipped left to right, turn labels (and executed turns) swapped, the
    instruction's ``pairs`` of token ids swapped."""
    out = dict(b)
    out["rgb"] = flip_width(b["rgb"], flip)
    out["depth"] = flip_width(b["depth"], flip)
    for k in ("actions", "executed"):
        if k in b:
            out[k] = swap_values(b[k], ((LEFT, RIGHT),), flip)
    if pairs:
        out["ids"] = swap_values(b["ids"], pairs, flip)
    return out


def augment(b: Mapping[str, Any], key: jax.Array, prob: float, pairs: Sequence[tuple[int, int]]) -> Mapping[str, Any]:
    """Batch ``b`` with each episode mirrored with probability ``prob`` (drawn from ``key``);
    ``b`` itself when ``prob == 0``."""
    if prob == 0:
        return b
    flip = jax.random.bernoulli(key, prob, (b["actions"].shape[0],))  # [B] bool
    return mirror_batch(b, flip, pairs)


__all__ = ["KEY_STREAM", "LEFT", "MIRROR_WORDS", "RIGHT", "augment", "flip_width", "mirror_batch", "swap_values", "token_pairs"]
