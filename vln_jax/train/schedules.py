"""Learning-rate schedules: pure functions ``step -> lr``, jittable with a traced step.

``step`` is the number of optimizer updates already applied (0 for the first update), the same
convention as optax and as a PyTorch scheduler's ``last_epoch`` when ``scheduler.step()`` is
called once after every ``optimizer.step()``. All return a float32 scalar.

- :func:`cosine_periodic` — PyTorch ``CosineAnnealingLR(T_max=period, eta_min=min_lr)`` stepped
  every iteration and never reset (the source work's schedule). Its closed form
  ``min + (base - min) * (1 + cos(pi * t / T)) / 2`` is periodic with period ``2 T``: the lr
  falls to ``min_lr`` at ``t = T`` and climbs back to ``base`` at ``t = 2 T``. PyTorch computes
  it by a recurrence whose fixed points equal this closed form (checked against torch in tests).
- :func:`warmup_cosine` — linear warmup 0 -> base over ``warmup_steps`` then one cosine from
  base to ``min_lr`` at ``total_steps``, held there afterwards (optax's
  ``warmup_cosine_decay_schedule(0, base, warmup_steps, total_steps, min_lr)``: lr is 0 at step 0).
- :func:`constant`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vln_jax.train.config import OptimConfig


def constant(step: jax.Array | int, base_lr: float) -> jax.Array:
    """``base_lr`` at every step."""
    del step
    return jnp.asarray(base_lr, jnp.float32)


def cosine_periodic(
    step: jax.Array | int, base_lr: float, period: int, min_lr: float = 0.0
) -> jax.Array:
    """``min + (base - min) * (1 + cos(pi * step / period)) / 2`` (periodic in ``2 * period``)."""
    # Reduce the step in integers first so that float32 keeps full precision at large steps.
    t = jnp.mod(jnp.asarray(step, jnp.int32), 2 * period).astype(jnp.float32)  # [] in [0, 2T)
    cos = jnp.cos(jnp.pi * t / period)
    return jnp.asarray(min_lr + (base_lr - min_lr) * 0.5 * (1.0 + cos), jnp.float32)


def warmup_cosine(
    step: jax.Array | int,
    base_lr: float,
    warmup_steps: int,
    total_steps: int,
    min_lr: float = 0.0,
) -> jax.Array:
    """Linear 0 -> base over ``[0, warmup_steps]``, cosine base -> min over
    ``[warmup_steps, total_steps]``, ``min_lr`` afterwards."""
    s = jnp.asarray(step, jnp.float32)  # []
    if warmup_steps > 0:
        warm = base_lr * jnp.clip(s / warmup_steps, 0.0, 1.0)
    else:
        warm = jnp.asarray(base_lr, jnp.float32)
    decay = max(total_steps - warmup_steps, 1)
    frac = jnp.clip((s - warmup_steps) / decay, 0.0, 1.0)  # [] in [0, 1]
    cos = min_lr + (base_lr - min_lr) * 0.5 * (1.0 + jnp.cos(jnp.pi * frac))
    return jnp.asarray(jnp.where(s < warmup_steps, warm, cos), jnp.float32)


def learning_rate(step: jax.Array | int, cfg: OptimConfig) -> jax.Array:
    """The lr of ``cfg.schedule`` at ``step`` (cfg is static)."""
    if cfg.schedule == "constant":
        return constant(step, cfg.lr)
    if cfg.schedule == "cosine_periodic":
        return cosine_periodic(step, cfg.lr, cfg.period, cfg.min_lr)
    if cfg.schedule == "warmup_cosine":
        assert cfg.total_steps is not None  # validated by OptimConfig
        return warmup_cosine(step, cfg.lr, cfg.warmup_steps, cfg.total_steps, cfg.min_lr)
    raise ValueError(f"optim.schedule={cfg.schedule!r}: unknown")  # unreachable (validated)
