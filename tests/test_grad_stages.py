"""Each stage of a differentiable step alone: tape derivatives against central finite differences, float64.

A stage maps ``(x_last, x, v)`` and the material to ``(x_out, v_out)``. For random inputs where the stage has work
to do (springs beyond 110%, pairs within reach, masses crossing the plane or inside the sphere), the tape's
directional derivative of a random linear functional of the outputs is compared with a central difference along
the same random direction of all inputs at once. A step of 1e-7 keeps every input further than that from a
threshold with overwhelming probability, so the stage is smooth over the difference and the two must agree to
rounding.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from warpcloth.scene import Scene, load_scene, parse_scene
from warpcloth.solver import Solver, State

SCENES = Path(__file__).resolve().parent.parent / "scenes"
H = 1e-7


@pytest.fixture(autouse=True)
def _verify_access():
    wp.config.verify_autograd_array_access = True
    yield
    wp.config.verify_autograd_array_access = False


def small(name: str, n: int = 12, **cloth) -> Scene:
    # The shipped spacing (1/49), so thickness and reach keep their meaning, on an n x n grid.
    size = (n - 1) / 49.0
    scene = load_scene(SCENES / f"{name}.json")
    data = scene.with_cloth(num_width_points=n, num_height_points=n, width=size, height=size, pinned=[[0, 0]],
                            **cloth).to_dict()
    if "sphere" in data:
        data["sphere"].update(origin=[size / 2, 0.8, size / 2], radius=0.2 * size / 1.0 + 0.05)
    return parse_scene(data, source=f"{name} {n}x{n}")


def inputs(scene: Scene, stage: str, rng: np.random.Generator):
    c = scene.cloth
    spacing = c.width / (c.num_width_points - 1)
    n = c.num_points
    u, w = np.meshgrid(np.arange(c.num_width_points) * spacing, np.arange(c.num_height_points) * spacing)
    rest = np.stack([u.ravel(), np.ones(n), w.ravel()], axis=1)
    x = rest + rng.normal(scale=spacing / 3.0, size=(n, 3))
    last = x - rng.normal(scale=spacing / 10.0, size=(n, 3))
    if stage == "plane":
        p, nrm = np.asarray(scene.plane.point), np.asarray(scene.plane.normal)
        last = last - np.outer((last - p) @ nrm, nrm) + np.outer(rng.uniform(-0.01, 0.01, n), nrm)
        x = last + np.outer(rng.uniform(-0.02, 0.02, n), nrm)
    elif stage == "sphere":
        s = scene.sphere
        d = rng.normal(size=(n, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        x = np.asarray(s.origin) + d * (s.radius * rng.uniform(0.8, 1.1, n))[:, None]
        last = x + rng.normal(scale=0.01, size=(n, 3))
    elif stage == "self_collision":
        # Two layers a little closer than the reach, so most masses have neighbours in the other layer.
        reach = 2.0 * c.thickness
        layer = rng.integers(0, 2, n)
        x = rest.copy()
        x[:, 1] += layer * 0.6 * reach + rng.normal(scale=0.1 * reach, size=n)
        x[:, [0, 2]] += (layer * 0.5 * spacing)[:, None] + rng.normal(scale=0.05 * spacing, size=(n, 2))
        last = x - rng.normal(scale=0.001, size=(n, 3))
    return last, x, x - last


def run_stage(solver: Solver, stage: str, material, last, x, v):
    def arr(a):
        return wp.array(a, dtype=solver.vec3, requires_grad=True)

    src_last, src = State(arr(last), arr(last - 0.0)), State(arr(x), arr(v))
    dst = solver.new_state(requires_grad=True)
    solver.run_stage(stage, material, src_last, src, dst)
    return src_last, src, dst


STAGE_CASES = [
    ("pinned2", "verlet"),
    ("pinned2", "provot"),
    ("selfCollision", "self_collision"),
    ("selfCollision", "self_collision:32"),  # lists longer than Warp's default unroll limit (16)
    ("plane", "plane"),
    ("sphere", "sphere"),
]


@pytest.mark.parametrize("name,stage", STAGE_CASES)
def test_stage_gradient_matches_finite_differences(name, stage):
    stage, _, max_pairs = stage.partition(":")
    scene = small(name)
    solver = Solver(scene, precision="float64", differentiable=True)
    if max_pairs:
        solver.self_collision.set_max_pairs(int(max_pairs))
    assert stage in solver.stage_names
    rng = np.random.default_rng(7)
    last, x, v = inputs(scene, stage, rng)
    fields = ("ks", "damping", "mass", "sphere_friction", "plane_friction")
    mat0 = {"ks": 5000.0, "damping": 0.01, "mass": 0.06, "sphere_friction": 0.3, "plane_friction": 0.4}
    wx, wv = rng.normal(size=x.shape), rng.normal(size=x.shape)
    dirs = {k: rng.normal(size=x.shape) for k in ("last", "x", "v")}
    dmat = {f: rng.normal() * mat0[f] for f in fields}

    def functional(scale: float) -> float:
        m = solver.material(**{f: mat0[f] + scale * dmat[f] for f in fields})
        _, _, dst = run_stage(solver, stage, m, last + scale * dirs["last"], x + scale * dirs["x"],
                              v + scale * dirs["v"])
        return float(np.sum(wx * dst.x.numpy()) + np.sum(wv * dst.v.numpy()))

    material = solver.material(**mat0, requires_grad=True)
    tape = wp.Tape()
    with tape:
        src_last, src, dst = run_stage(solver, stage, material, last, x, v)
    tape.backward(grads={dst.x: wp.array(wx, dtype=solver.vec3), dst.v: wp.array(wv, dtype=solver.vec3)})
    directional = (np.sum(src_last.x.grad.numpy() * dirs["last"]) + np.sum(src.x.grad.numpy() * dirs["x"])
                   + np.sum(src.v.grad.numpy() * dirs["v"])
                   + sum(getattr(material, f).grad.numpy()[0] * dmat[f] for f in fields))
    fd = (functional(H) - functional(-H)) / (2 * H)
    assert abs(directional - fd) <= 1e-6 * max(abs(fd), 1e-3), (directional, fd)

    # The stage had work to do: its output differs from its input for a good share of the masses.
    moved = np.linalg.norm(dst.x.numpy() - src.x.numpy(), axis=1) > 0
    assert moved.mean() > 0.1
