"""Loss and gradient w.r.t. scene parameters: the public entry points over :class:`~warpcloth.diff.rollout.Rollout`."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ..scene import Scene
from ..stability import DivergenceError
from .loss import Target, load_target
from .params import Parameter, material_values, resolve_parameters, scene_with
from .rollout import DEFAULT_MEMORY_BUDGET, Evaluation, Rollout

__all__ = ["Objective", "loss_and_grad"]


class Objective:
    """The loss of a scene against a target as a function of some scene parameters, with its gradient.

    Building one compiles nothing twice and allocates the taped buffers once, so calling it repeatedly (as a fit
    does) costs only the rollouts. :meth:`evaluate_many` and :meth:`trajectories` run several parameter points as
    copies of one rollout (the solver's batched materials), with their own buffers, allocated on first use.

    Args:
        scene: the scene; the parameters not fitted keep its values.
        target: see :func:`~warpcloth.diff.loss.load_target` (array, mapping, USD path).
        params: names among ks, damping, density, friction, sphere_friction, plane_friction (or a comma-separated
            string).
        frames: frames simulated; the loss counts the target frames in ``1..frames``. Default: the target's last.
        device, precision, checkpoint, memory_budget, truncate, adjoint: see :class:`~warpcloth.diff.rollout.Rollout`
            (``adjoint``: ``"auto"``, ``"hand"`` or ``"tape"``, how the derivatives are computed).
    """

    def __init__(
        self,
        scene: Scene,
        target,
        params: Iterable[str] | str = ("ks", "damping"),
        frames: int | None = None,
        device: str = "cpu",
        precision: str = "float32",
        checkpoint: int | str | None = "auto",
        memory_budget: int = DEFAULT_MEMORY_BUDGET,
        truncate: int | None = None,
        adjoint: str = "auto",
    ):
        self.scene = scene
        self.params: list[Parameter] = resolve_parameters(scene, params)
        self.target: Target = load_target(target, scene.cloth.num_points)
        self.frames = self.target.last_frame if frames is None else int(frames)
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if not self.target.frames(self.frames):
            raise ValueError(f"{self.target.source}: no target frame in 1..{self.frames}")
        self.rollout = Rollout(scene, device=device, precision=precision, checkpoint=checkpoint,
                               memory_budget=memory_budget, truncate=truncate, adjoint=adjoint)
        self.last: Evaluation | None = None
        self._settings = {"device": device, "precision": precision, "checkpoint": checkpoint,
                          "memory_budget": memory_budget, "truncate": truncate, "adjoint": adjoint}
        self._batched: dict[int, Rollout] = {}  # copies -> rollout

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    def values(self, scene: Scene | None = None) -> dict[str, float]:
        """The parameters' values in ``scene`` (default: the objective's scene)."""
        return {p.name: p.value(scene or self.scene) for p in self.params}

    def scene_at(self, values: Mapping[str, float] | None) -> Scene:
        """The scene with ``values`` (parameter name -> value) in place of its own."""
        return scene_with(self.scene, dict(values)) if values else self.scene

    def __call__(self, values: Mapping[str, float] | None = None, frames: int | None = None,
                 grad: bool = True) -> tuple[float, dict[str, float]]:
        """Loss at ``values`` (default: the scene's) over ``frames`` (default: the objective's), and its gradient.

        Returns:
            ``(loss, {name: d loss / d parameter})``, in the scene's units (the gradient is empty without ``grad``).

        Raises:
            DivergenceError: the rollout became non-finite at these values.
        """
        scene = self.scene_at(values)
        self.last = ev = self.rollout.evaluate(material_values(scene), self.target,
                                               self.frames if frames is None else frames, grad=grad)
        grads = {}
        if grad:
            for p in self.params:
                _, dfield = p.to_material(scene, p.value(scene))
                grads[p.name] = float(ev.grad[p.field][0] * dfield)
        return float(ev.loss[0]), grads

    def trajectory(self, values: Mapping[str, float] | None = None, frames: int | None = None):
        """The simulated positions ``(frames + 1, N, 3)`` at ``values``, by the same solver as the loss."""
        scene = self.scene_at(values)
        return self.rollout.trajectory(material_values(scene), self.frames if frames is None else frames)

    def evaluate_many(self, points: Sequence[Mapping[str, float]], frames: int | None = None,
                      grad: bool = True) -> list[tuple[float, dict[str, float]]]:
        """Loss and gradient (as :meth:`__call__`) at each of ``points``, as copies of one rollout.

        The copies do not interact, so each copy's gradient is that of its own loss. A point whose rollout diverges
        gets ``(inf, {})``: when any copy diverges, the points are evaluated again one by one to tell which.
        """
        points = list(points)
        frames = self.frames if frames is None else frames
        if len(points) == 1:
            return [self._guarded(points[0], frames, grad)]
        scenes = [self.scene_at(v) for v in points]
        try:
            ev = self._rollout_of(len(points)).evaluate(_stacked(scenes), self.target, frames, grad=grad)
        except DivergenceError:
            return [self._guarded(v, frames, grad) for v in points]
        out = []
        for k, scene in enumerate(scenes):
            grads = {}
            if grad:
                for p in self.params:
                    _, dfield = p.to_material(scene, p.value(scene))
                    grads[p.name] = float(ev.grad[p.field][k] * dfield)
            out.append((float(ev.loss[k]), grads))
        return out

    def trajectories(self, points: Sequence[Mapping[str, float]], frames: int | None = None) -> list[np.ndarray | None]:
        """The simulated positions ``(frames + 1, N, 3)`` at each of ``points``, as variants of one forward
        :class:`~warpcloth.Simulator` (no tape is needed, and the forward step costs a fraction of the
        differentiable one: on pinned2 the probes of a fit took 54 s in the differentiable solver); ``None`` for a
        point whose rollout is not finite."""
        from ..simulator import Simulator

        points = list(points)
        frames = self.frames if frames is None else frames
        if not points:
            return []
        scenes = [self.scene_at(v) for v in points]
        try:
            sim = Simulator(self.scene, device=self._settings["device"], precision=self._settings["precision"],
                            variants=_variants(scenes), check_precision=False)
            x = sim.rollout(frames)  # (frames + 1, copies, N, 3)
        except DivergenceError:
            if len(points) == 1:
                return [None]
            return [t for v in points for t in self.trajectories([v], frames)]
        return [x[:, k] for k in range(len(points))]

    def _guarded(self, values, frames, grad):
        try:
            return self(values, frames=frames, grad=grad)
        except DivergenceError:
            return math.inf, {}

    def _rollout_of(self, copies: int) -> Rollout:
        if copies not in self._batched:
            if len(self._batched) >= 2:  # each holds its own taped buffers: keep the latest few only
                self._batched.pop(next(iter(self._batched)))
            self._batched[copies] = Rollout(self.scene, copies=copies, **self._settings)
        return self._batched[copies]


def _variants(scenes: Sequence[Scene]) -> dict[str, list[float]]:
    """The fitted scenes as the forward Simulator's variants: one value per copy of each material parameter."""
    out = {key: [getattr(s.cloth, key) for s in scenes] for key in ("ks", "damping", "density")}
    if scenes[0].sphere is not None:
        out["sphere_friction"] = [s.sphere.friction for s in scenes]
    if scenes[0].plane is not None:
        out["plane_friction"] = [s.plane.friction for s in scenes]
    return out


def _stacked(scenes: Sequence[Scene]) -> dict[str, np.ndarray]:
    """The material of each scene, one entry per copy."""
    materials = [material_values(s) for s in scenes]
    return {name: np.array([m[name] for m in materials]) for name in materials[0]}


def loss_and_grad(
    scene: Scene,
    target,
    params: Iterable[str] | str = ("ks", "damping"),
    frames: int | None = None,
    device: str = "cpu",
    precision: str = "float32",
    checkpoint: int | str | None = "auto",
    memory_budget: int = DEFAULT_MEMORY_BUDGET,
    truncate: int | None = None,
    adjoint: str = "auto",
) -> tuple[float, dict[str, float]]:
    """The loss of ``scene`` against ``target`` and its derivatives w.r.t. ``params``, by the adjoint.

    The loss is the mean squared distance (scene units squared) between simulated and target positions, over the
    points and the target frames in ``1..frames``. Derivatives are in the scene's units: per N/m for ks, per
    percent for damping (through the scene's ``damping_mode``), per kg/m^2 for density, per unit of friction.

    Args:
        scene: the scene, at the parameter values where the gradient is taken.
        target: a numpy array ``(F+1, N, 3)``, a mapping frame -> ``(N, 3)`` or a USD stage path.
        params: names among ks, damping, density, friction, sphere_friction, plane_friction.
        frames: frames to simulate (default: the target's last frame).
        device: Warp device.
        precision: ``"float32"`` or ``"float64"``.
        checkpoint: ``"auto"`` (checkpoint only rollouts whose tape would exceed ``memory_budget`` bytes),
            ``"sqrt"``, ``None`` or a number of substeps per segment.
        truncate: differentiate each loss term through at most this many substeps back (default: the exact
            gradient); see :class:`~warpcloth.diff.rollout.Rollout`.
        adjoint: ``"auto"`` (default), ``"hand"`` or ``"tape"``: the hand-written adjoint or Warp's tape (see
            :class:`~warpcloth.diff.rollout.Rollout`); both give the same derivatives to rounding.

    Returns:
        ``(loss, {name: d loss / d parameter})``.

    Raises:
        ValueError: unknown parameters, a target that does not match the scene.
        DivergenceError: the rollout became non-finite.
    """
    objective = Objective(scene, target, params, frames=frames, device=device, precision=precision,
                          checkpoint=checkpoint, memory_budget=memory_budget, truncate=truncate, adjoint=adjoint)
    return objective()
