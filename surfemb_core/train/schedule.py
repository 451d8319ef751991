"""Learning-rate schedules, pure functions of the step (a resumed run needs no scheduler state).

- ``"constant"`` (the authors' default, SPEC §3): linear warm-up over ``warmup_steps``, then 1.
- ``"cosine"``: the same linear warm-up to 1, then a half cosine from 1 down to ``min_factor`` at
  step ``total_steps`` (and ``min_factor`` afterwards).
- ``"onecycle"``: linear warm-up from ``min_factor`` instead of ``1 / warmup_steps``, then the
  same cosine decay (a one-cycle shape whose peak is the configured learning rate).
"""

from __future__ import annotations

import math

from surfemb_core.errors import ConfigError

#: accepted ``schedule`` names
SCHEDULES = ("constant", "cosine", "onecycle")


def warmup_factor(step: int, warmup_steps: int) -> float:
    """Multiplier of the base learning rates at optimisation step ``step`` (0-based).

    Rises linearly from ``1 / warmup_steps`` at step 0 to 1 at step ``warmup_steps - 1`` and
    stays 1 afterwards; ``warmup_steps = 0`` disables the warm-up.

    Raises:
        ConfigError: negative step or warm-up length.
    """
    if step < 0 or warmup_steps < 0:
        raise ConfigError(f"step and warmup_steps must be >= 0, got {step}, {warmup_steps}")
    if warmup_steps == 0:
        return 1.0
    return min(1.0, (step + 1) / warmup_steps)


def lr_factor(step: int, warmup_steps: int, schedule: str = "constant",
              total_steps: int | None = None, min_factor: float = 0.0) -> float:
    """Multiplier of the base learning rates at step ``step`` for a named schedule.

    Args:
        step: 0-based optimisation step.
        warmup_steps: linear warm-up length (0: none).
        schedule: ``"constant"``, ``"cosine"`` or ``"onecycle"`` (module docstring).
        total_steps: end of the cosine decay (needed by ``cosine`` and ``onecycle``).
        min_factor: factor at the end of the decay (and at the start of a one-cycle warm-up),
            in [0, 1].

    Returns:
        The factor in [0, 1].

    Raises:
        ConfigError: unknown schedule, missing or too small ``total_steps``, bad ``min_factor``.
    """
    if schedule not in SCHEDULES:
        raise ConfigError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
    if not 0.0 <= min_factor <= 1.0:
        raise ConfigError(f"min_factor must be in [0, 1], got {min_factor!r}")
    if schedule == "constant":
        return warmup_factor(step, warmup_steps)
    if total_steps is None or total_steps <= warmup_steps:
        raise ConfigError(f"schedule {schedule!r} needs total_steps > warmup_steps "
                          f"({warmup_steps}), got {total_steps!r}")
    if step < warmup_steps:
        w = warmup_factor(step, warmup_steps)
        if schedule == "onecycle":
            w = min_factor + (1.0 - min_factor) * step / max(warmup_steps - 1, 1)
        return w
    progress = min(1.0, (step - warmup_steps) / (total_steps - warmup_steps))
    return min_factor + (1.0 - min_factor) * 0.5 * (1.0 + math.cos(math.pi * progress))


def set_learning_rates(optimizer, base_lrs: list[float], step: int, warmup_steps: int,
                       schedule: str = "constant", total_steps: int | None = None,
                       min_factor: float = 0.0) -> float:
    """Set every parameter group's lr to ``base_lr * lr_factor(step, ...)``; returns the factor.

    The schedule is a pure function of the step, so a resumed run needs no scheduler state.
    """
    f = lr_factor(step, warmup_steps, schedule, total_steps, min_factor)
    for group, base in zip(optimizer.param_groups, base_lrs, strict=True):
        group["lr"] = base * f
    return f
