"""Tape gradients against central finite differences of the forward simulation.

Where every stage is smooth along the rollout, the two agree to rounding (float64: about 1e-7 relative for steps
of 1e-5 relative). Where a stage switches (a mass starts touching the sphere or crosses the plane, a spring passes
110% and enters Provot's mean, a pair enters self-collision reach) the loss has small jumps: the tape gives the
derivative of the branch the rollout is on (the contact set held fixed), while a difference quotient across a
jump sees the jump too. Comparing over several step sizes tells which is which.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from .grad import Objective

__all__ = ["GradientCheck", "finite_difference_check"]


@dataclass(frozen=True)
class GradientCheck:
    """One parameter's tape derivative against one central difference.

    Attributes:
        name: the parameter.
        value: where the derivative is taken (scene units).
        step: the difference step (scene units), ``rel_step * |value|`` (or ``rel_step`` for a zero value).
        tape: d loss / d parameter from the tape.
        fd: ``(loss(value + step) - loss(value - step)) / (2 * step)``.
    """

    name: str
    value: float
    step: float
    tape: float
    fd: float

    @property
    def rel_error(self) -> float:
        """``|tape - fd| / max(|tape|, |fd|)`` (0 when both are 0)."""
        scale = max(abs(self.tape), abs(self.fd))
        return abs(self.tape - self.fd) / scale if scale > 0 else 0.0


def finite_difference_check(
    objective: Objective,
    values: Mapping[str, float] | None = None,
    rel_steps: Iterable[float] = (1e-4, 1e-5, 1e-6),
    frames: int | None = None,
) -> list[GradientCheck]:
    """Tape gradient of ``objective`` at ``values`` against central differences, for each parameter and step.

    A friction is kept inside [0, 1]: its step is shrunk where a full step would leave the interval.
    """
    values = dict(objective.values() if values is None else values)
    _, tape = objective(values, frames=frames)
    rows = []
    for p in objective.params:
        x = values[p.name]
        for rel in rel_steps:
            h = rel * abs(x) if x != 0 else rel
            if not p.log:  # frictions
                h = min(h, max(x, 1e-12), max(1.0 - x, 1e-12))
            plus, _ = objective({**values, p.name: x + h}, frames=frames, grad=False)
            minus, _ = objective({**values, p.name: x - h}, frames=frames, grad=False)
            rows.append(GradientCheck(p.name, x, h, tape[p.name], (plus - minus) / (2.0 * h)))
    return rows
