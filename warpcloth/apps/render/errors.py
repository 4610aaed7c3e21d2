"""The error every input the renderer cannot draw raises, and the check of point arrays shared by its modules.

Bad inputs are refused before anything reaches OpenGL, Pillow or NumPy, whose own errors (or silently black and
NaN images) would not say which option was wrong or what it accepts.
"""

from __future__ import annotations

import numpy as np

__all__ = ["RenderInputError", "finite_points"]


class RenderInputError(ValueError):
    """An input of the renderer that it cannot draw: an image size, a camera, a texture or height map, a mesh.

    A ``ValueError``, so code that catches bad values catches it too.

    Attributes:
        option: the input at fault, as :func:`~warpcloth.apps.render.render_frame` names it (``"size"``,
            ``"camera"``, ``"texture"``, ``"height_map"``, ...). The message starts with it, then says what was
            wrong and what is accepted.
    """

    def __init__(self, option: str, problem: str) -> None:
        self.option, self.problem = option, problem
        super().__init__(f"{option}: {problem}")

    def __reduce__(self):  # the default would rebuild it from the whole message alone, which __init__ does not take
        return type(self), (self.option, self.problem)


def finite_points(points: np.ndarray, option: str = "positions") -> np.ndarray:
    """``points`` as a float64 (..., 3) array, refused when any coordinate is NaN or infinite.

    A simulation that diverged gives such points; drawn, they would vanish or smear a triangle across the image,
    and a camera framed on them would have a NaN eye.

    Args:
        points: (..., 3) positions, scene units.
        option: the input the points came from, for the message.

    Raises:
        RenderInputError: the points are not numbers in rows of three, or some are not finite.
    """
    try:
        p = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise RenderInputError(option, f"must be an array of (x, y, z) numbers ({e})") from e
    if p.ndim == 0 or p.shape[-1] != 3:
        raise RenderInputError(option, f"must be an array of shape (..., 3), got shape {p.shape}")
    bad = ~np.isfinite(p).all(axis=-1).reshape(-1)
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        raise RenderInputError(
            option,
            f"{int(bad.sum())} of {bad.size} points are NaN or infinite (the first is point {first}); only finite "
            "positions can be drawn (a simulation that diverged gives these: try more simulation_steps)",
        )
    return p
