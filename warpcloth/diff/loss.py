"""Fitting targets: observed cloth positions at some frames, and the loss that compares a rollout with them.

The loss is the mean squared distance (scene units squared) between simulated and target positions, averaged over
the points and over the target frames in ``1..F``. A target may be sparse in time: only its frames count. Frame 0
is the scene's initial state, which no parameter changes, so it is never counted.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Target", "load_target"]


@dataclass(frozen=True)
class Target:
    """Target positions by frame.

    Attributes:
        positions: frame -> (N, 3) float64 positions, scene units; frame k is the state after k frames.
        source: where the target came from, for messages.
    """

    positions: dict[int, np.ndarray]
    source: str = "<target>"

    @property
    def last_frame(self) -> int:
        return max(self.positions)

    def frames(self, upto: int) -> list[int]:
        """The frames that count in a loss over ``upto`` frames: the target's frames in ``1..upto``."""
        return sorted(f for f in self.positions if 1 <= f <= upto)

    def with_noise(self, sigma: float, seed: int = 0) -> Target:
        """A copy with independent Gaussian noise of standard deviation ``sigma`` (scene units) on every coordinate."""
        rng = np.random.default_rng(seed)
        noisy = {f: x + rng.normal(0.0, sigma, size=x.shape) for f, x in sorted(self.positions.items())}
        return Target(noisy, f"{self.source} + noise {sigma:g}")

    def subset(self, frames) -> Target:
        """A copy keeping only ``frames``."""
        return Target({f: self.positions[f] for f in frames}, f"{self.source} frames {list(frames)}")


def load_target(target, num_points: int) -> Target:
    """A :class:`Target` from a numpy array ``(F+1, N, 3)``, a mapping ``frame -> (N, 3)``, a USD stage path, a
    :class:`Target` or an object with ``points`` and ``frames`` (what :func:`warpcloth.usd.read_trajectory` returns).

    Raises:
        ValueError: wrong shapes, a point count other than ``num_points``, negative frames or non-finite values.
    """
    if isinstance(target, Target):
        positions, source = target.positions, target.source
    elif isinstance(target, (str, os.PathLike)):
        from ..usd import read_trajectory  # pxr is heavy: only for USD targets

        source = os.fspath(target)
        traj = read_trajectory(source, num_points=num_points)
        positions = dict(zip(traj.frames, traj.points))
    elif hasattr(target, "points") and hasattr(target, "frames"):
        positions, source = dict(zip(target.frames, target.points)), "<trajectory>"
    elif isinstance(target, Mapping):
        positions, source = dict(target), "<mapping>"
    else:
        array = np.asarray(target, dtype=np.float64)
        if array.ndim != 3:
            raise ValueError(f"a target array must have shape (F+1, N, 3), got {array.shape}")
        positions, source = dict(enumerate(array)), "<array>"
    out = {}
    for frame, x in positions.items():
        if int(frame) != frame or frame < 0:
            raise ValueError(f"{source}: target frames must be integers >= 0, got {frame!r}")
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (num_points, 3):
            raise ValueError(f"{source}: frame {frame} has shape {x.shape}, expected ({num_points}, 3)")
        if not np.isfinite(x).all():
            raise ValueError(f"{source}: frame {frame} holds non-finite positions")
        out[int(frame)] = x
    if not any(f >= 1 for f in out):
        raise ValueError(f"{source}: the target has no frame after frame 0, so nothing can be compared")
    return Target(out, source)
