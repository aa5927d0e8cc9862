"""Learning-rate and coarse-to-fine schedules, pure functions of the stage progress p = iteration / iterations
(so a resumed run recomputes exactly the values an uninterrupted one used)."""
from __future__ import annotations

import math


def exponential(p: float, lr: float, final_ratio: float) -> float:
    return lr * final_ratio ** min(max(p, 0.0), 1.0)


def delayed_cosine(p: float, start: float, ramp: float, lr: float, lr_final: float) -> float:
    """0 before `start`; linear ramp to `lr` over `ramp`; then cosine decay to `lr_final` at p = 1.

    The ramp matters for Adam: its first steps are full-size whatever the gradient, so a cold start with a
    large rate kicks the poses before the moment estimates settle.
    """
    if p < start:
        return 0.0
    if ramp > 0 and p < start + ramp:
        return lr * (p - start) / ramp
    q = min(max((p - start - ramp) / max(1.0 - start - ramp, 1e-9), 0.0), 1.0)
    return lr_final + 0.5 * (lr - lr_final) * (1.0 + math.cos(math.pi * q))


def log_decay(p: float, start: float, end: float) -> float:
    """Exponential interpolation from `start` to `end` over the stage."""
    p = min(max(p, 0.0), 1.0)
    return start * (end / start) ** p
