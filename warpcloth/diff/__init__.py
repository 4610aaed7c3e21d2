"""Differentiable cloth: gradients of a rollout's loss by ``wp.Tape`` (with checkpointing) and parameter fitting.

``loss_and_grad`` and ``fit`` are the entry points; ``Objective`` keeps one scene's taped buffers for repeated
evaluations (and runs several parameter points as copies of one rollout); ``finite_difference_check`` compares the
tape with central differences. ``fit`` reports which parameters the target determines and how well
(``FitResult.determined``, ``FitResult.uncertainty``) and runs several starts batched (``starts=K``).

What the gradient is. The tape differentiates the same kernels as the forward simulation (``Solver`` built with
``differentiable=True``: every stage writes new arrays; self-collision lists its candidate pairs off the tape and
differentiates the pushes over them). Where the motion is smooth it agrees with central differences to ~1e-8 in
float64. Contact, Provot's 110% limit and self-collision switch: a mass starts touching, a spring enters the
correction, a pair comes within reach, and because those stages move a mass by the *mean* of its corrections, the
loss has small jumps there. The tape gives the derivative with the contact set held fixed; differences whose
interval holds a jump are off by the jump. Two cases are worse than jumps: on the plane, masses bounce (CS184's
response), and the exact derivative grows ~25-fold per frame after the landing; a vertical cloth collapsing on
itself (selfCollision.json) buckles, and its derivative grows ~10-fold per frame from frame ~6. ``fit`` truncates
the gradient to one frame on scenes with a plane (``truncate``).

Damping. ``damping`` is the scene's percent, read through ``simulation.damping_mode``: ``"per_step"`` (CS184: the
percent removed each substep) or ``"per_second"`` (the same decay per second at any substep count); its
derivative goes through ``SimulationSettings.step_damping``.

Memory. ``checkpoint="auto"`` tapes a rollout whole when it fits 2 GiB and otherwise stores every
``ceil(sqrt(steps))``-th state and replays segments in the backward pass (see warpcloth/diff/rollout.py).
"""

from .check import GradientCheck, finite_difference_check
from .fit import FitResult, fit
from .grad import Objective, loss_and_grad
from .loss import Target, load_target
from .params import PARAMETER_NAMES, scene_with

__all__ = [
    "PARAMETER_NAMES",
    "FitResult",
    "GradientCheck",
    "Objective",
    "Target",
    "finite_difference_check",
    "fit",
    "load_target",
    "loss_and_grad",
    "scene_with",
]
