"""Speed against error: how far a run is from the converged motion of the same physics, and what it costs.

The sweep (:func:`sweep`) simulates each scene at a range of substep counts per frame, in float32 and float64, and
compares the positions at fixed simulated times with a converged reference of the same physics: float64 at many
more substeps, with ``damping_mode = "per_second"`` so that every substep count models the same material (in
CS184's own ``per_step`` mode a change of substeps is a change of damping). ``choose_substeps`` picks a substep
count for a scene from its explicit stability limit and a user's error tolerance; it backs ``--substeps auto``.

Measures, all in scene units, for positions ``x`` (N, 3) against the reference ``r`` (N, 3):

- ``rms``: ``sqrt(mean_i |x_i - r_i|^2)``, ``max``: ``max_i |x_i - r_i|`` (pointwise; mass i against mass i).
- ``chamfer``: the symmetric RMS nearest-neighbour distance between the two point sets. It ignores which mass is
  where and measures the shape. A cloth folding onto itself (selfCollision) is chaotic: after the first contacts
  any change of timestep, or one rounding, leads to another fold pattern, so pointwise errors stop converging and
  the shape is what a user can compare.
- ``centroid``: the distance between the centres of mass.

What is "converged" is checked, not assumed: the sweep also runs the reference at half its substeps and reports
that difference (the reference's *spread*, ``reference.self`` in the result) next to the errors.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field

import numpy as np

from ...scene import Scene
from ...stability import DivergenceError, PrecisionError, check_precision, stable_timestep

__all__ = [
    "DEFAULT_SUBSTEPS",
    "SAMPLE_TIMES",
    "Run",
    "SweepSettings",
    "choose_substeps",
    "errors",
    "run_samples",
    "same_material",
    "stable_substeps",
    "sweep",
]

SAMPLE_TIMES = (0.1, 0.5, 2.0)  # s; the sweep adds its rest time
REST_TIME = 3.0  # s: the pinned scenes are at rest (max speed below 1 cm/s); the contact scenes still creep
DEFAULT_SUBSTEPS = (5, 10, 15, 30, 60, 120, 180, 240)
REFERENCE_SUBSTEPS = 960
CS184_DEFAULT = (30, "float32")
STABILITY_SAFETY = 0.9  # fraction of the predicted explicit limit that choose_substeps allows (see docs/stability.md)


def same_material(scene: Scene) -> Scene:
    """The scene with dt-independent damping: its percent holds at CS184's 1/2700 s, rescaled at other steps."""
    return scene.with_simulation(damping_mode="per_second")


@dataclass
class Run:
    """One simulation sampled at fixed frames.

    Attributes:
        substeps: substeps per frame.
        precision: ``"float32"`` or ``"float64"``.
        status: ``"ok"``, ``"refused"`` (PrecisionError before the run) or ``"diverged"`` (non-finite state).
        forced: run although float32 refuses it (the check skipped), to show what the refusal prevents.
        samples: frame -> (N, 3) float64 positions, scene units, for the sampled frames reached.
        wall_s: wall time of the stepping (s), set-up and kernel compilation excluded.
        steps: substeps simulated.
        message: the refusal or divergence message, empty when ok.
        diverged_frame: first frame with a non-finite state, or None.
    """

    substeps: int
    precision: str
    status: str = "ok"
    samples: dict[int, np.ndarray] = field(default_factory=dict)
    wall_s: float = 0.0
    steps: int = 0
    message: str = ""
    diverged_frame: int | None = None
    forced: bool = False

    @property
    def ms_per_step(self) -> float:
        return 1e3 * self.wall_s / self.steps if self.steps else math.nan


def run_samples(
    scene: Scene,
    substeps: int,
    precision: str,
    frames: Iterable[int],
    device: str = "cpu",
    graph: bool = True,
    force: bool = False,
) -> Run:
    """Simulates ``scene`` at ``substeps`` per frame and keeps the positions at the given frames.

    A refusal (:class:`PrecisionError`) or a divergence is recorded in the returned :class:`Run`, not raised.
    ``force`` skips the float32 precision check, to measure what a refused setting would have produced; never for
    results a user relies on.
    """
    from ...simulator import Simulator

    wanted = sorted(set(int(f) for f in frames))
    scene = scene.with_simulation(simulation_steps=int(substeps))
    run = Run(substeps=int(substeps), precision=precision, forced=force)
    try:
        sim = Simulator(scene, device=device, precision=precision, graph=graph, check_precision=not force)
    except PrecisionError as e:
        run.status, run.message = "refused", str(e)
        return run
    if wanted and wanted[0] == 0:
        run.samples[0] = sim.positions
    start = time.perf_counter()
    try:
        for frame in wanted:
            if frame > sim.frame:
                # rollout checks every frame and raises DivergenceError at the first non-finite one.
                run.samples[frame] = sim.rollout(frame - sim.frame)[-1]
    except DivergenceError as e:
        run.status, run.diverged_frame, run.message = "diverged", e.frame, str(e)
    run.wall_s = time.perf_counter() - start
    run.steps = sim.steps
    return run


def _chamfer(x: np.ndarray, r: np.ndarray, block: int = 256) -> float:
    """Symmetric RMS nearest-neighbour distance between two point sets (brute force, in blocks of rows)."""

    def one_way(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        out = np.empty(len(a))
        for s in range(0, len(a), block):
            diff = a[s:s + block, None, :] - b[None, :, :]
            out[s:s + block] = np.einsum("ijk,ijk->ij", diff, diff).min(1)
        return out

    return float(math.sqrt(0.5 * (one_way(x, r).mean() + one_way(r, x).mean())))


def errors(x: np.ndarray, reference: np.ndarray) -> dict[str, float]:
    """Position errors of ``x`` against ``reference`` (both (N, 3), scene units): rms, max, chamfer, centroid."""
    d = np.linalg.norm(x - reference, axis=1)
    return {
        "rms": float(math.sqrt(np.mean(d * d))),
        "max": float(d.max()),
        "chamfer": _chamfer(x, reference),
        "centroid": float(np.linalg.norm(x.mean(0) - reference.mean(0))),
    }


def stable_substeps(scene: Scene, safety: float = STABILITY_SAFETY) -> int:
    """Smallest substep count per frame whose dt is within ``safety`` of the predicted explicit stability limit."""
    limit = stable_timestep(scene)
    if not math.isfinite(limit):
        return 1
    return max(1, math.ceil(1.0 / (scene.simulation.frames_per_sec * safety * limit) - 1e-9))


# --- the sweep ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepSettings:
    """What the sweep runs.

    Attributes:
        substeps: substep counts per frame compared.
        precisions: precisions compared.
        times: sample times (s); each is rounded to a whole frame.
        rest_time: a late time (s) reported as "rest" (see the reference's speed there in the result).
        reference_substeps: substeps per frame of the float64 reference; it also runs at half of that to show
            how converged it is.
        device: Warp device.
        force_refused: also run the float32 settings the precision check refuses, with the check skipped, to show
            what the refusal prevents (reported apart, never recommended).
    """

    substeps: tuple[int, ...] = DEFAULT_SUBSTEPS
    precisions: tuple[str, ...] = ("float32", "float64")
    times: tuple[float, ...] = SAMPLE_TIMES
    rest_time: float = REST_TIME
    reference_substeps: int = REFERENCE_SUBSTEPS
    device: str = "cpu"
    force_refused: bool = True


def _time_labels(settings: SweepSettings) -> list[tuple[str, float]]:
    labels = [(f"{t:g} s", t) for t in settings.times]
    labels.append((f"rest ({settings.rest_time:g} s)", settings.rest_time))
    return labels


def _frames(scene: Scene, settings: SweepSettings) -> dict[str, int]:
    fps = scene.simulation.frames_per_sec
    return {label: max(1, round(t * fps)) for label, t in _time_labels(settings)}


def sweep(
    scenes: dict[str, Scene],
    settings: SweepSettings | None = None,
    progress: Callable[[str], None] | None = None,
    map_fn: Callable | None = None,
) -> dict:
    """Runs every scene at every substep count and precision against its converged reference.

    Args:
        scenes: name -> scene; each is run with ``damping_mode = "per_second"`` (see :func:`same_material`).
        settings: what to run; :class:`SweepSettings` defaults otherwise.
        progress: called with one line per finished run.
        map_fn: ``map``-like function over job tuples (e.g. a process pool's ``map``); the built-in ``map`` by
            default.

    Returns:
        A JSON-ready dictionary: ``settings``, and per scene ``runs`` (substeps, precision, status, wall time per
        simulated second, and per sample time the four error measures) and ``reference`` (its self-difference
        and its speed at each sample time).
    """
    settings = settings or SweepSettings()
    map_fn = map_fn or map
    labels = _time_labels(settings)
    jobs = []
    for name, scene in scenes.items():
        scene = same_material(scene)
        frames = list(_frames(scene, settings).values())
        # The reference also keeps the frame before each sample, for its speed there.
        ref_frames = sorted(set(frames) | {f - 1 for f in frames})
        jobs.append((name, scene, settings.reference_substeps, "float64", ref_frames, settings.device, "reference"))
        jobs.append((name, scene, settings.reference_substeps // 2, "float64", frames, settings.device, "half"))
        for s in settings.substeps:
            for p in settings.precisions:
                jobs.append((name, scene, s, p, frames, settings.device, "run"))
            if settings.force_refused and "float32" in settings.precisions and _float32_refuses(scene, s):
                jobs.append((name, scene, s, "float32", frames, settings.device, "forced"))
    # Longest first, so that a pool is not left waiting on one long job at the end.
    jobs.sort(key=lambda j: -j[2])
    results: dict[str, dict[str, list]] = {name: {"reference": [], "half": [], "run": [], "forced": []}
                                           for name in scenes}
    for job, run in zip(jobs, map_fn(_run_job, jobs)):
        results[job[0]][job[6]].append(run)
        if progress is not None:
            progress(_describe(job[0], job[6], run))

    out: dict = {"settings": asdict(settings), "times": [label for label, _ in labels], "scenes": {}}
    for name, scene in scenes.items():
        frame_of = _frames(same_material(scene), settings)
        fps = scene.simulation.frames_per_sec
        ref, half = results[name]["reference"][0], results[name]["half"][0]
        if ref.status != "ok":
            raise RuntimeError(f"{name}: the float64 reference at {ref.substeps} substeps failed: {ref.message}")
        reference = {"substeps": ref.substeps, "wall_s": ref.wall_s, "self": {}, "speed_max": {}, "speed_rms": {}}
        for label, frame in frame_of.items():
            r = ref.samples[frame]
            if half.status == "ok":
                reference["self"][label] = errors(half.samples[frame], r)
            v = np.linalg.norm(r - ref.samples[frame - 1], axis=1) * fps  # units per s
            reference["speed_max"][label] = float(v.max())
            reference["speed_rms"][label] = float(math.sqrt(np.mean(v * v)))
        runs = []
        by_key = {(r.precision, r.substeps): r for r in results[name]["run"]}
        for run in sorted(results[name]["run"] + results[name]["forced"],
                          key=lambda r: (r.precision, r.substeps, r.forced)):
            entry = {
                "substeps": run.substeps,
                "precision": run.precision,
                "dt": 1.0 / fps / run.substeps,
                "status": run.status,
                "forced": run.forced,
                "message": run.message,
                "diverged_frame": run.diverged_frame,
                "ms_per_step": run.ms_per_step if run.steps else None,
                "wall_s_per_simulated_s": run.ms_per_step * 1e-3 * fps * run.substeps if run.steps else None,
                "errors": {},
                "rounding": {},  # float32 against float64 at the same substeps: the rounding error alone
            }
            if run.forced:
                entry["message"] = "refused by check_precision; run with the check skipped to show what it prevents"
            twin = by_key.get(("float64", run.substeps))
            for label, frame in frame_of.items():
                if frame in run.samples:
                    entry["errors"][label] = errors(run.samples[frame], ref.samples[frame])
                    if run.precision == "float32" and twin is not None and frame in twin.samples:
                        d = np.linalg.norm(run.samples[frame] - twin.samples[frame], axis=1)
                        entry["rounding"][label] = {"rms": float(math.sqrt(np.mean(d * d))), "max": float(d.max())}
            runs.append(entry)
        out["scenes"][name] = {
            "points": scene.cloth.num_points,
            "stable_substeps": stable_substeps(scene, 1.0),
            "reference": reference,
            "runs": runs,
        }
    return out


def _run_job(job: tuple) -> Run:
    _, scene, substeps, precision, frames, device, kind = job
    return run_samples(scene, substeps, precision, frames, device=device, force=kind == "forced")


def _describe(name: str, kind: str, run: Run) -> str:
    what = {"reference": "reference", "half": "reference/2", "run": "run", "forced": "forced run"}[kind]
    status = run.status if run.status != "ok" else f"{run.ms_per_step:.3f} ms/step"
    return f"{name:<14} {what:<11} {run.precision} {run.substeps:>4} substeps: {status}, {run.wall_s:.1f} s"


# --- the automatic choice -------------------------------------------------------------------------------------


def choose_substeps(
    scene: Scene,
    tolerance: float,
    precision: str = "float32",
    horizon: float = 0.5,
    max_substeps: int = 4096,
    device: str = "cpu",
    progress: Callable[[str], None] | None = None,
) -> int:
    """The smallest substep count per frame that is stable and keeps the position error under ``tolerance``.

    Method:

    1. Stability. The explicit Verlet step of the springs is stable for ``dt`` below
       :func:`~warpcloth.stability.stable_timestep` (``2 / omega_max`` from ks and the mass per point). The
       search starts at the smallest count whose dt is within 90% of that limit (:func:`stable_substeps`;
       docs/stability.md compares the predicted limit with the measured one).
    2. Error. The error of a run at ``S`` substeps is estimated from pilot runs of the scene's first ``horizon``
       seconds, in float64, at ``S``, ``2S``, ``4S``, ...: with ``d(S)`` the largest RMS position difference
       between the runs at ``S`` and ``2S`` over every frame of the horizon, and ``p`` the observed order
       ``log2(d(S/2) / d(S))`` (clamped to [0.5, 2]; 1 until two differences are known), the error of ``S``
       against the converged motion is ``e(S) = d(S) / (1 - 2^-p)`` (Richardson's estimate). Doubling stops at
       the first ``S`` with ``e(S) <= tolerance``; the count returned is the smallest one between the last failing
       and the first passing level that the fitted power law ``e ~ S^-p`` puts under the tolerance.
    3. Precision. For float32 the pilot at the chosen count is repeated in float32, and its difference from
       float64 (the rounding error, which grows with the substep count) is added to the estimate. If float32
       cannot meet the tolerance there, or refuses the count (:class:`~warpcloth.PrecisionError`), the error says
       to use float64.

    The tolerance is an RMS position error in scene units over the pilot horizon. Over a longer run the error of
    a cloth that comes to rest usually stays at that level; where the motion is chaotic (a cloth folding onto
    itself, see docs/accuracy.md) no substep count keeps pointwise errors small, and the estimate only bounds the
    early motion.

    The count is for the scene with dt-independent damping (``same_material(scene)``, ``per_second``): run it
    that way. In CS184's ``per_step`` mode the damping per second grows with the substep count, so another count
    is another material and no error estimate carries over.

    Args:
        scene: the scene; its damping is made dt-independent (``per_second``) for the pilot runs so that every
            count models the same material.
        tolerance: RMS position error (scene units) to stay under, > 0.
        precision: the precision the simulation will run in, ``"float32"`` or ``"float64"``.
        horizon: pilot simulated time (s); at least one frame is run.
        max_substeps: give up above this count.
        device: Warp device of the pilot runs.
        progress: called with one line of text as the search goes: where it starts, the estimated error of each
            level once its pilot pair has run, the float32 check; the command line prints them.

    Returns:
        Substeps per frame.

    Raises:
        ValueError: a non-positive tolerance, or no count up to ``max_substeps`` (or none float32 can represent)
            meets the tolerance; the message says what to change.
    """
    if not (tolerance > 0.0 and math.isfinite(tolerance)):
        raise ValueError(f"tolerance must be a finite number > 0, got {tolerance}")
    if precision not in ("float32", "float64"):
        raise ValueError(f"precision must be float32 or float64, got {precision!r}")
    scene = same_material(scene)
    frames = list(range(1, max(1, round(horizon * scene.simulation.frames_per_sec)) + 1))

    def pilot(s: int, p: str = "float64") -> Run:
        return run_samples(scene, s, p, frames, device=device, graph=False)

    def distance(a: Run, b: Run) -> float:
        if a.status != "ok" or b.status != "ok":
            return math.inf
        return max(_rms(a.samples[f], b.samples[f]) for f in frames)

    def say(line: str) -> None:
        if progress is not None:
            progress(line)

    runs: dict[int, Run] = {}
    diffs: dict[int, float] = {}
    order = 1.0
    s = stable_substeps(scene)
    say(f"pilot runs of the first {len(frames) / scene.simulation.frames_per_sec:.3g} s in float64, from {s} "
        f"substeps per frame ({STABILITY_SAFETY:.0%} of the stability limit)")
    runs[s] = pilot(s)
    while True:
        if precision == "float32" and _float32_refuses(scene, s):
            raise ValueError(
                f"{scene.source}: an error under {tolerance:g} needs more than {s // 2} substeps per frame "
                f"(estimated {_estimate(diffs.get(s // 2), order):.3g} at {s // 2}), and float32 cannot represent "
                f"the motion at {s} (one step of gravity is below its resolution); use precision float64")
        if 2 * s > max_substeps:
            raise ValueError(
                f"{scene.source}: no substep count up to {max_substeps} keeps the estimated error under "
                f"{tolerance:g} scene units (at {s} substeps: {_estimate(diffs.get(s // 2), order):.3g}); "
                f"raise the tolerance")
        runs[2 * s] = pilot(2 * s)
        diffs[s] = distance(runs[s], runs[2 * s])
        prev = s // 2
        if prev in diffs and math.isfinite(diffs[prev]) and 0.0 < diffs[s] < diffs[prev]:
            order = min(2.0, max(0.5, math.log2(diffs[prev] / diffs[s])))
        passed = _estimate(diffs[s], order) <= tolerance
        say(f"{s} against {2 * s} substeps: error at {s} about {_estimate(diffs[s], order):.1e} "
            f"{'<=' if passed else '>'} {tolerance:g}")
        if passed:
            break
        earlier = s // 4
        if earlier in diffs and math.isfinite(diffs[earlier]) and diffs[s] > diffs[earlier] / 1.4:
            # Two doublings bought less than 1.4x (first order gives 4x): the motion over the horizon is chaotic
            # (folds that go one way or another) or the model does not converge; more substeps will not help.
            raise ValueError(
                f"{scene.source}: the error does not fall with more substeps over the first {horizon:g} s "
                f"(difference {diffs[earlier]:.3g} at {earlier} and {diffs[s]:.3g} at {s} substeps): the motion is "
                f"chaotic or contact-dominated there; no substep count keeps it under {tolerance:g} mass by mass")
        s *= 2

    def truncation(count: int) -> float:
        # e(S) = e(level) * (level / S)^p from the last failing level below S, or the passing level's estimate.
        below = [k for k in diffs if k < count and math.isfinite(diffs[k])]
        if not below:
            return _estimate(diffs[s], order)
        level = max(below)
        return _estimate(diffs[level], order) * (level / count) ** order

    prev = s // 2
    chosen = s
    if prev in diffs and math.isfinite(diffs[prev]):
        # The smallest S' in (prev, s] that the power law puts under the tolerance.
        e_prev = _estimate(diffs[prev], order)
        chosen = min(s, max(prev + 1, math.ceil(prev * (e_prev / tolerance) ** (1.0 / order))))
        say(f"the power law of order {order:.2g} between {prev} and {s} puts {chosen} under {tolerance:g}")

    if precision == "float32":
        # Rounding grows with the number of steps and truncation falls: find the count where their sum fits.
        for _ in range(8):
            if _float32_refuses(scene, chosen):
                raise ValueError(
                    f"{scene.source}: an error under {tolerance:g} needs {chosen} substeps per frame in float32, "
                    f"which float32 cannot represent (one step of gravity is below its resolution); use precision "
                    f"float64")
            f64 = runs[chosen] if chosen in runs else pilot(chosen)
            rounding = distance(pilot(chosen, "float32"), f64)
            passed = truncation(chosen) + rounding <= tolerance
            say(f"float32 at {chosen} substeps: truncation {truncation(chosen):.1e} + rounding {rounding:.1e} "
                f"{'<=' if passed else '>'} {tolerance:g}")
            if passed:
                break
            if rounding >= 0.5 * tolerance:
                raise ValueError(
                    f"{scene.source}: float32 cannot keep the error under {tolerance:g}: at {chosen} substeps its "
                    f"rounding alone is {rounding:.3g} and it grows with more substeps; use precision float64 or "
                    f"a larger tolerance")
            # Leave the truncation error what the rounding leaves of the tolerance.
            target = tolerance - rounding
            chosen = max(chosen + 1, math.ceil(chosen * (truncation(chosen) / target) ** (1.0 / order)))
        else:
            raise ValueError(f"{scene.source}: no float32 substep count found for an error under {tolerance:g}; "
                             f"use precision float64")
    return int(chosen)


def _float32_refuses(scene: Scene, substeps: int) -> bool:
    from ...model import grid_positions

    try:
        check_precision(scene.with_simulation(simulation_steps=substeps), "float32", grid_positions(scene))
    except PrecisionError:
        return True
    return False


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _estimate(difference: float | None, order: float) -> float:
    """Richardson: the error of S from the difference between S and 2S, for error ~ S^-order."""
    if difference is None:
        return math.inf
    return difference / (1.0 - 2.0 ** -order)
