"""Optimizer config of the navigator training stage (``vln_jax.train.optim`` / ``schedules``).

Defaults are the source work's (Recurrent-VLN-BERT-Isaac): AdamW lr 1e-5, betas (0.9, 0.999),
eps 1e-8, weight decay 0.01 (PyTorch's AdamW default), global-norm clip 40, cosine annealing
with a period of 100 iterations down to 0 (``CosineAnnealingLR(T_max=100, eta_min=0)`` stepped
once per iteration, which is periodic: down over 100 steps, back up over the next 100).

Frozen and checked in ``__post_init__``; a bad value raises :class:`ConfigError` naming the
field (``optim.<name>``) and the accepted range.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass

from vln_jax.config import ConfigError, _check_choice, _check_float, _check_int

SCHEDULES: tuple[str, ...] = ("cosine_periodic", "warmup_cosine", "constant")

# The runners' lr when --lr is not given, per navigator preset. paper: the source work's 1e-5.
# small (randomly initialised, hidden 64): 3e-4, because 1e-5 never leaves the majority class.
# Measured: session 28 on the H100 (869 episodes, 300 iterations at batch 16: validation
# accuracy 0.475, every prediction forward) and session 29 on the CPU (160 episodes in 8 small
# houses, 300 iterations at batch 16: 1e-5 stays at the majority floor 0.462; 3e-4 reaches 0.599
# and predicts all three actions). NOTES.md, session 29. A pretrained language encoder
# (--language-init) is fine-tuned at the source's 1e-5 whatever the preset, as the source
# fine-tunes its pretrained BERT.
PRESET_LR: dict[str, float] = {"paper": 1e-5, "small": 3e-4}
PRETRAINED_LANGUAGE_LR: float = 1e-5


def check_class_weights(weights, name: str, num_actions: int | None = None, shown: str | None = None) -> None:  # noqa: ANN001
    """ConfigError naming ``name`` (and ``shown``, the text given, else ``weights``) unless
    ``weights`` is a tuple of 3 or 4 finite numbers >= 0 (of length ``num_actions`` when given)
    with a positive sum."""
    n = f"{num_actions}" if num_actions else "3 or 4"
    ok = isinstance(weights, tuple) and len(weights) in ((num_actions,) if num_actions else (3, 4)) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in weights)
    if not ok or sum(weights) <= 0:
        raise ConfigError(f"{name}={shown if shown is not None else repr(weights)}: must be {n} finite numbers >= 0, one per navigator action "
                          f"(forward, left, right[, stop]), not all 0")


def parse_class_weights(text: str, name: str, num_actions: int | None = None) -> tuple[float, ...]:
    """``"1,1,1,10"`` -> ``(1.0, 1.0, 1.0, 10.0)``, checked by :func:`check_class_weights`."""
    try:
        weights = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"{name}={text!r}: must be comma-separated numbers, one per navigator action") from None
    check_class_weights(weights, name, num_actions, shown=text)
    return weights


def default_lr(preset: str, language_init: str | None = None) -> float:
    """The lr a training runner uses for navigator ``preset`` when none is given
    (:data:`PRETRAINED_LANGUAGE_LR` when the language encoder starts from ``language_init``)."""
    if preset not in PRESET_LR:
        raise ConfigError(f"preset={preset!r}: must be one of {sorted(PRESET_LR)}")
    return PRETRAINED_LANGUAGE_LR if language_init else PRESET_LR[preset]


@dataclass(frozen=True)
class OptimConfig:
    """AdamW (decoupled weight decay on matrices only) + global-norm clipping + an lr schedule.

    eps convention: PyTorch's / optax's default, eps OUTSIDE the square root and added to the
    bias-corrected second moment's root: ``update = m_hat / (sqrt(v_hat) + eps)``.
    """

    SECTION: typing.ClassVar[str] = "optim"
    lr: float = 1e-5  # peak / base learning rate
    betas: tuple[float, float] = (0.9, 0.999)  # (beta1, beta2), each in [0, 1)
    eps: float = 1e-8  # added to sqrt(v_hat) (outside the root), PyTorch/optax convention
    weight_decay: float = 0.01  # decoupled: p -= lr * weight_decay * p, matrices (ndim >= 2) only
    clip_norm: float | None = 40.0  # global L2 norm of the gradients; None = no clipping
    schedule: str = "cosine_periodic"  # one of SCHEDULES
    period: int = 100  # steps from lr down to min_lr ("cosine_periodic": T_max)
    min_lr: float = 0.0  # floor of the cosine schedules (eta_min / end value)
    warmup_steps: int = 0  # "warmup_cosine": linear ramp 0 -> lr over this many steps
    total_steps: int | None = None  # "warmup_cosine": cosine reaches min_lr here (required)
    # per-action weights of the training loss (masked_cross_entropy's weighted mean), one per
    # navigator action, e.g. (1, 1, 1, 10) to weigh the rare long-horizon Stop; None: unweighted.
    # Validation and the reported accuracies stay unweighted.
    class_weights: tuple[float, ...] | None = None
    # probability that a training episode is fed left/right mirrored (``vln_jax.train.mirror``:
    # frames flipped, turn labels swapped, and the instruction's ``mirror_token_pairs`` of vocab
    # ids swapped, filled in from the run's vocab by the trainers); 0: off.
    mirror: float = 0.0
    mirror_token_pairs: tuple[tuple[int, int], ...] = ()

    def __post_init__(self) -> None:
        _check_float(self, "lr", 0.0, 10.0, lo_open=True)
        b = self.betas
        if not (isinstance(b, tuple) and len(b) == 2):
            raise ConfigError(f"optim.betas={b!r}: must be a pair (beta1, beta2), each in [0, 1)")
        for i, v in enumerate(b):
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not (ok and 0.0 <= v < 1.0):
                raise ConfigError(f"optim.betas[{i}]={v!r}: must be a finite number in [0, 1)")
        _check_float(self, "eps", 0.0, 1.0, lo_open=True)
        _check_float(self, "weight_decay", 0.0, 10.0)
        if self.clip_norm is not None:
            _check_float(self, "clip_norm", 0.0, 1e9, lo_open=True)
        _check_choice(self, "schedule", SCHEDULES)
        _check_int(self, "period", 1, 10**9)
        _check_float(self, "min_lr", 0.0, self.lr)
        _check_int(self, "warmup_steps", 0, 10**9)
        if isinstance(self.class_weights, list):  # as read back from a JSON config
            object.__setattr__(self, "class_weights", tuple(self.class_weights))
        if self.class_weights is not None:
            check_class_weights(self.class_weights, "optim.class_weights")
        _check_float(self, "mirror", 0.0, 1.0)
        pairs = self.mirror_token_pairs
        if isinstance(pairs, list):  # as read back from a JSON config
            pairs = tuple(tuple(p) if isinstance(p, list) else p for p in pairs)
            object.__setattr__(self, "mirror_token_pairs", pairs)
        ok = isinstance(pairs, tuple) and all(
            isinstance(p, tuple) and len(p) == 2 and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0
                                                         for i in p) for p in pairs)
        if not ok or len({i for p in pairs for i in p}) != 2 * len(pairs):
            raise ConfigError(f"optim.mirror_token_pairs={pairs!r}: must be pairs of distinct token ids >= 0, "
                              f"no id in two pairs")
        if self.total_steps is not None:
            _check_int(self, "total_steps", 1, 10**9)
        if self.schedule == "warmup_cosine":
            if self.total_steps is None or self.total_steps <= self.warmup_steps:
                raise ConfigError(
                    f"optim.total_steps={self.total_steps!r}: schedule='warmup_cosine' needs an "
                    f"integer > optim.warmup_steps={self.warmup_steps}"
                )
        elif self.warmup_steps != 0:
            raise ConfigError(
                f"optim.warmup_steps={self.warmup_steps}: only used by schedule='warmup_cosine' "
                f"(schedule={self.schedule!r}); must be 0"
            )
