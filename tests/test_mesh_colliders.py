"""Mesh colliders (kernels/collide_mesh.py, warpcloth/mesh_colliders.py): contact, friction, motion, gradients.

Inside a closed mesh is decided here independently of the solver: by ray parity in NumPy float64 (three skew rays,
majority vote), against the collider's triangles as the test built them. The cloth is a 16 x 16 grid with the
mass per point of CS184's 50 x 50 scenes, as in tests/test_hard_cases.py, so that its stability limit is CS184's.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import warpcloth
from warpcloth import SceneError, Simulator, load_scene, parse_scene
from warpcloth.apps.accuracy.sweep import stable_substeps
from warpcloth.cloth_mesh import cloth_mesh_from_grid
from warpcloth.diff import Objective, finite_difference_check, scene_with
from warpcloth.mesh_io import polygon_mesh, write_obj
from warpcloth.model import build_grid
from warpcloth.stability import stable_timestep

N = 16


def cloth_scene(**cloth) -> dict:
    """The shipped plane scene's cloth on an N x N grid with the 50 x 50 scene's mass per point, without the plane."""
    data = load_scene("plane").to_dict()
    data.pop("plane")
    c = data["cloth"]
    c.update(num_width_points=N, num_height_points=N, density=c["density"] * N * N / 2500, thickness=0.0)
    c.update(cloth)
    return data


def with_meshes(data: dict, folder, *meshes: dict, **simulation) -> warpcloth.Scene:
    data = json.loads(json.dumps(data))
    data["meshes"] = list(meshes)
    data.setdefault("simulation", {}).update(simulation)
    return parse_scene(data, source=str(folder / "scene.json"), base_dir=folder)


def save(folder, name: str, points, triangles) -> str:
    triangles = np.asarray(triangles)
    write_obj(folder / name, polygon_mesh(points, np.full(len(triangles), 3), triangles.ravel()))
    return name


def box(lo, hi) -> tuple[np.ndarray, np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    points = np.array([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0),
                       (x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], dtype=np.float64)
    quads = [(0, 3, 2, 1), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (0, 4, 7, 3), (1, 2, 6, 5)]
    return points, np.array([(a, b, c) for a, b, c, _ in quads] + [(a, c, d) for a, _, c, d in quads])


def icosphere(centre, radius, subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + math.sqrt(5.0)) / 2.0
    points = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
              (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    points = [np.array(p, dtype=np.float64) / np.linalg.norm(p) for p in points]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    middle = {}  # (vertex, vertex) -> the vertex between them, on the unit sphere

    def mid(a, b):
        key = (min(a, b), max(a, b))
        if key not in middle:
            m = points[a] + points[b]
            points.append(m / np.linalg.norm(m))
            middle[key] = len(points) - 1
        return middle[key]

    for _ in range(subdivisions):
        faces = [f for a, b, c in faces for f in ((a, mid(a, b), mid(c, a)), (b, mid(b, c), mid(a, b)),
                                                  (c, mid(c, a), mid(b, c)), (mid(a, b), mid(b, c), mid(c, a)))]
    return np.array(points) * radius + np.asarray(centre, dtype=np.float64), np.array(faces)


def inside(x: np.ndarray, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Which points of ``x`` are inside the closed mesh: odd crossings of a ray, by a majority of three skew rays
    (Moller-Trumbore in float64); points outside the mesh's bounding box are outside."""
    out = np.zeros(len(x), dtype=bool)
    near = ((x >= points.min(axis=0)) & (x <= points.max(axis=0))).all(axis=1)
    if near.any():
        out[near] = _parity_votes(x[near], points, triangles) >= 2
    return out


def _parity_votes(x: np.ndarray, points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = points[triangles[:, 0]], points[triangles[:, 1]], points[triangles[:, 2]]
    e1, e2 = b - a, c - a
    votes = np.zeros(len(x), dtype=int)
    for direction in ((0.3141, 0.9273, 0.2718), (-0.577, 0.2113, 0.7887), (0.1618, -0.4142, -0.8944)):
        d = np.asarray(direction) / np.linalg.norm(direction)
        p = np.cross(d, e2)
        inv = 1.0 / (e1 * p).sum(axis=1)
        s = x[:, None, :] - a[None]
        u = (s * p[None]).sum(axis=2) * inv
        q = np.cross(s, e1[None])
        v = (q * d).sum(axis=2) * inv
        t = (q * e2[None]).sum(axis=2) * inv
        hits = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        votes += hits.sum(axis=1) % 2
    return votes


def test_inside_oracle_knows_a_box_and_a_sphere():
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.0, 2.0, size=(2000, 3))
    points, tris = box((0.1, 0.2, 0.3), (0.9, 0.6, 0.7))
    expected = ((x > [0.1, 0.2, 0.3]) & (x < [0.9, 0.6, 0.7])).all(axis=1)
    assert np.array_equal(inside(x, points, tris), expected) and expected.any()
    points, tris = icosphere((0.5, 0.5, 0.5), 0.5)
    r = np.linalg.norm(x - 0.5, axis=1)
    sure = (r < 0.5 * math.cos(math.pi / 10)) | (r > 0.5)  # off the band between the facets and the sphere
    assert np.array_equal(inside(x, points, tris)[sure], (r < 0.5)[sure])


# --- no mass gets in ---------------------------------------------------------------------------------------------


HARD = {  # collider, impact speed (units/s), precision
    "slab-100": ("slab", 100.0, "float32"),
    "slab-1000": ("slab", 1000.0, "float64"),
    "icosphere-100": ("icosphere", 100.0, "float64"),
    "icosphere-1000": ("icosphere", 1000.0, "float32"),
}


@pytest.mark.parametrize("case", list(HARD))
def test_fast_drop_never_enters_a_closed_mesh(case, tmp_path, device):
    # An undamped cloth falls 1 unit onto a slab 1 cm thick or an icosphere of radius 0.25 (top at y = 0), at the
    # fewest substeps the stability limit allows (6 a frame: 0.76 of the limit), so that a mass moves 0.19 units a
    # substep at 100 units/s (19 slab thicknesses, 0.74 of the radius) and 1.9 at 1000 (past the whole collider in
    # one substep). A discrete test would let it through; Provot then drags stopped masses back in (without the
    # pass after Provot 12 masses were inside at 100 units/s). No free mass is inside after any substep.
    kind, speed, precision = HARD[case]
    if kind == "slab":
        points, tris = box((0.25, -0.01, 0.25), (0.75, 0.0, 0.75))

        def touches(x):  # resting on its top
            return (np.abs(x[:, 1]) < 1e-3) & ((x[:, [0, 2]] > 0.25) & (x[:, [0, 2]] < 0.75)).all(axis=1)
    else:
        points, tris = icosphere((0.5, -0.25, 0.5), 0.25)

        def touches(x):  # within the sphere through its vertices: on a facet
            return np.linalg.norm(x - [0.5, -0.25, 0.5], axis=1) < 0.25
    g = speed * speed / 2.0  # from y = 1 to y = 0
    scene = with_meshes(cloth_scene(damping=0.0), tmp_path,
                        {"mesh": save(tmp_path, "collider.obj", points, tris), "friction": 0.0},
                        gravity=[0.0, -g, 0.0])
    scene = scene.with_simulation(simulation_steps=stable_substeps(scene))
    assert scene.simulation.dt > 0.75 * stable_timestep(scene)
    sim = Simulator(scene, precision=precision, graph=False, device=device)
    entered, landed = 0, False
    for _ in range(int((speed / g + 0.1) / scene.simulation.dt)):
        sim.step()
        x = sim.positions
        entered = max(entered, int(inside(x, points, tris).sum()))
        landed = landed or bool(touches(x).any())
    assert np.isfinite(x).all()
    assert entered == 0
    assert landed


def test_cloth_placed_through_a_closed_mesh_is_pushed_out(tmp_path, device):
    # A box through the cloth's middle: 36 masses start inside; the first substep puts them on its surface, and
    # none is inside again.
    points, tris = box((0.3, 0.95, 0.3), (0.7, 1.05, 0.7))
    scene = with_meshes(cloth_scene(), tmp_path, {"mesh": save(tmp_path, "box.obj", points, tris), "friction": 0.5})
    sim = Simulator(scene, device=device)
    assert inside(sim.positions, points, tris).sum() == 36
    traj = sim.rollout(30)
    assert not inside(traj[1:].reshape(-1, 3), points, tris).any()


# --- the same model as the plane ---------------------------------------------------------------------------------


def quad(y: float, half: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    corners = [(-half, -half), (half, -half), (half, half), (-half, half)]
    return np.array([(0.5 + x, y, 0.5 + z) for x, z in corners]), np.array([(0, 3, 2), (0, 2, 1)])


def test_mesh_of_a_plane_moves_the_cloth_as_the_plane(tmp_path, device):
    # The shipped plane scene, its plane given as two triangles instead: a crossing is the plane's sign change and
    # the response its formula, and the quad's normal is exactly the plane's, so the motion is the plane's to the
    # bit on the CPU, in float64 (no mass comes within the mesh test's rounding band, 1.5e-13 here, of the quad).
    # CUDA runs the plane inside the Verlet pass and the mesh in a launch of its own, whose contractions into FMAs
    # differ: 1e-12 allows their rounding.
    data = cloth_scene(thickness=load_scene("plane").cloth.thickness * 49 / (N - 1))
    plane = load_scene("plane").plane
    points, tris = quad(plane.point[1])
    mesh = with_meshes(data, tmp_path, {"mesh": save(tmp_path, "quad.obj", points, tris), "friction": plane.friction})
    data["plane"] = {"point": list(plane.point), "normal": list(plane.normal), "friction": plane.friction}
    reference = Simulator(parse_scene(data), precision="float64", device=device).rollout(90)
    traj = Simulator(mesh, precision="float64", device=device).rollout(90)
    assert (reference[..., 1] < plane.point[1] + 2e-4).any()  # it landed
    assert np.abs(traj - reference).max() <= (0.0 if device == "cpu" else 1e-12)


def ramp(angle_degrees: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A square of half-side 3 through (0.5, 0.5, 0.5), tilted about z; its normal and downhill direction."""
    a = math.radians(angle_degrees)
    normal, downhill = np.array([math.sin(a), math.cos(a), 0.0]), np.array([math.cos(a), -math.sin(a), 0.0])
    centre, across = np.full(3, 0.5), np.array([0.0, 0.0, 1.0])
    points = np.array([centre + 3.0 * (s * downhill + t * across) for s, t in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    return points, np.array([(0, 3, 2), (0, 2, 1)]), normal, downhill


def test_friction_on_a_ramp_holds_or_lets_slide(tmp_path):
    # A 30 degree ramp. Without friction the cloth slides down as on the plane collider of the same ramp (the same
    # travel to 1e-6); CS184's friction (the motion towards the contact point scaled by 1 - friction) slows it as it
    # grows, and friction 1 holds it: it creeps by what the contact offset lets it fall between contacts, less than
    # a tenth of the frictionless slide. 90 frames after the cloth lands (frame 23).
    points, tris, normal, downhill = ramp(30.0)
    name = save(tmp_path, "ramp.obj", points, tris)
    travel = {}
    for friction in (0.0, 0.5, 1.0):
        scene = with_meshes(cloth_scene(), tmp_path, {"mesh": name, "friction": friction})
        traj = Simulator(scene, precision="float64").rollout(113)
        travel[friction] = float((traj[-1].mean(0) - traj[23].mean(0)) @ downhill)
        assert ((traj - 0.5) @ normal).min() > 0.0
    data = cloth_scene()
    data["plane"] = {"point": [0.5, 0.5, 0.5], "normal": normal.tolist(), "friction": 0.0}
    plane = Simulator(parse_scene(data), precision="float64").rollout(113)
    assert travel[0.0] == pytest.approx(float((plane[-1].mean(0) - plane[23].mean(0)) @ downhill), rel=1e-6)
    assert travel[0.0] > travel[0.5] > travel[1.0] > 0.0
    assert travel[1.0] < 0.1 * travel[0.0]
    assert travel[0.0] > 0.5  # slid half a unit


# --- moving colliders --------------------------------------------------------------------------------------------


def rising_box(tmp_path, speed: float):
    lo, hi = np.array([0.2, 0.3, 0.2]), np.array([0.8, 0.5, 0.8])
    points, tris = box(lo, hi)
    collider = {"mesh": save(tmp_path, "box.obj", points, tris), "friction": 0.5,
                "keyframes": [{"frame": 0}, {"frame": 90, "translate": [0.0, speed, 0.0]}]}
    return lo, hi, collider


@pytest.mark.parametrize("precision", ["float32", "float64"])
def test_rising_box_lifts_the_cloth(precision, tmp_path, device):
    # A box keyframed to rise at 3 units/s meets the falling cloth at frame 13 and carries it: from then on no
    # mass is ever inside the box as it is at that substep (its pose linear in time), and after 45 frames the cloth
    # over its top rests on it (within 1 mm) and rises with it, at its speed to within 5%.
    speed = 3.0
    lo, hi, collider = rising_box(tmp_path, speed)
    scene = with_meshes(cloth_scene(), tmp_path, collider)
    sim = Simulator(scene, precision=precision, graph=False, device=device)
    steps = 45 * scene.simulation.simulation_steps
    lift = np.array([0.0, speed * scene.simulation.dt, 0.0])  # the box's rise a substep
    entered = 0
    for k in range(1, steps + 1):
        sim.step()
        x = sim.positions
        entered = max(entered, int(((x > lo + k * lift) & (x < hi + k * lift)).all(axis=1).sum()))
    assert entered == 0
    before = sim.positions
    sim.step()
    rise = (sim.positions - before)[:, 1] / scene.simulation.dt
    over = ((before[:, [0, 2]] > 0.3) & (before[:, [0, 2]] < 0.7)).all(axis=1)
    top = hi[1] + steps * lift[1]
    assert over.sum() > 20
    assert (before[over, 1] > top).all() and (before[over, 1] < top + 1e-3).all()
    assert rise[over].mean() == pytest.approx(speed, rel=0.05)


def test_usd_time_samples_move_a_collider_as_keyframes_do(tmp_path, device):
    # A box rising 1/64 a frame, once as the time-sampled points of a USD mesh (a sample a frame, 0 to 90), once as
    # an OBJ with a keyframe a frame: both give the collider the same frames (dyadic numbers, exact in the stage's
    # float32 and in float64), hence the same motion, to the bit.
    from pxr import Usd, UsdGeom, Vt

    points, tris = box((0.1875, 0.3125, 0.1875), (0.8125, 0.5, 0.8125))
    stage = Usd.Stage.CreateNew(str(tmp_path / "rising.usda"))
    mesh = UsdGeom.Mesh.Define(stage, "/Box")
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * len(tris)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray(tris.ravel().tolist()))
    attr = mesh.CreatePointsAttr()
    for frame in range(91):
        attr.Set(Vt.Vec3fArray.FromNumpy((points + [0.0, frame / 64.0, 0.0]).astype(np.float32)), frame)
    stage.GetRootLayer().Save()
    keyframes = [{"frame": f, "translate": [0.0, f / 64.0, 0.0]} for f in range(91)]
    keyframed = with_meshes(cloth_scene(), tmp_path, {"mesh": save(tmp_path, "box.obj", points, tris),
                                                      "friction": 0.5, "keyframes": keyframes})
    sampled = with_meshes(cloth_scene(), tmp_path, {"mesh": "rising.usda", "friction": 0.5})
    frames = warpcloth.mesh_colliders.collider_geometry(sampled.meshes[0]).frames
    assert frames.shape == (91, 8, 3)
    assert np.array_equal(frames, warpcloth.mesh_colliders.collider_geometry(keyframed.meshes[0]).frames)
    a = Simulator(keyframed, precision="float64", device=device).rollout(30)
    b = Simulator(sampled, precision="float64", device=device).rollout(30)
    assert np.array_equal(a, b)
    # The captured frames, the BVH's refit recorded in them, replay what the launches do one by one.
    assert np.array_equal(Simulator(sampled, precision="float64", device=device, graph=False).rollout(30), b)
    assert (a[-1, :, 1] > a[-2, :, 1]).any()  # the box lifts the cloth


def test_grid_as_mesh_cloth_meets_a_mesh_collider_as_the_grid(tmp_path, device):
    # The mesh cloth's solver calls the same collider passes: a grid stepped as a mesh onto an icosphere follows the
    # grid to float64 rounding (the mesh cloth sums a vertex's springs in another order). On CUDA the two cloth
    # kernels' contractions into FMAs differ too, and the contact with the facets grows that rounding: 7.3e-11
    # after 20 frames on an H100 (2026-12-23), far below any wrong contact (1e-6 and more within a substep).
    points, tris = icosphere((0.5, 0.7, 0.5), 0.2)
    scene = with_meshes(cloth_scene(), tmp_path, {"mesh": save(tmp_path, "ball.obj", points, tris), "friction": 0.3})
    grid = Simulator(scene, precision="float64", device=device).rollout(20)
    mesh = Simulator(scene, precision="float64", device=device, mesh=cloth_mesh_from_grid(build_grid(scene)))
    traj = mesh.rollout(20)
    assert (np.linalg.norm(grid - [0.5, 0.7, 0.5], axis=2) < 0.21).any()  # it touched the ball
    assert np.abs(traj - grid).max() < (1e-12 if device == "cpu" else 1e-9)


# --- gradients ---------------------------------------------------------------------------------------------------


def test_gradient_through_a_mesh_plane_is_the_planes(tmp_path):
    # The tape through the mesh's contact, on the quad that is cases.small's plane (1 cm below a 12 x 12 cloth, which
    # lands on it at frame 7): the same motion by the same arithmetic, so the plane's gradient (the plane's from the
    # hand-written adjoint, warpcloth/diff/substep_adjoint.py: the same derivative summed in another order, 1.9e-14
    # apart relative), and central differences agree with it (measured 2e-7 relative). (With wp.config.verify_autograd_array_access the mesh's
    # kernels raise no warning; it is left off here, where it would recompile every kernel for half a minute.)
    from cases import small

    scene = small("plane")
    data = scene.to_dict()
    plane = data.pop("plane")
    points, tris = quad(plane["point"][1], half=5.0)
    meshed = with_meshes(data, tmp_path, {"mesh": save(tmp_path, "quad.obj", points, tris),
                                          "friction": plane["friction"]})
    target = Simulator(scene_with(scene, {"damping": 0.3}), precision="float64").rollout(8)
    values = {"damping": scene.cloth.damping}
    on_plane = Objective(scene, target, ["damping"], frames=8, precision="float64")(values)[1]["damping"]
    check = finite_difference_check(Objective(meshed, target, ["damping"], frames=8, precision="float64"), values,
                                    rel_steps=(1e-6,))[0]
    assert check.tape == pytest.approx(on_plane, rel=1e-12) and on_plane != 0.0
    assert check.rel_error < 1e-5


@pytest.mark.slow
def test_gradient_through_an_icosphere_matches_differences(tmp_path):
    # On an icosphere where cases.small has its sphere, a mass's contact point moves from facet to facet as the
    # parameter moves, and with it the plane it is projected onto: the loss jumps at relative steps of 1e-7 and
    # more, and the tape, the derivative of the branch the rollout is on, agrees with the differences at 1e-8
    # (measured 1.3e-5 relative; 0.8 and more at the larger steps).
    from cases import small

    sphere = small("sphere")
    data = sphere.to_dict()
    ball = data.pop("sphere")
    points, tris = icosphere(ball["origin"], ball["radius"])
    meshed = with_meshes(data, tmp_path, {"mesh": save(tmp_path, "ball.obj", points, tris),
                                          "friction": ball["friction"]})
    target = Simulator(scene_with(meshed, {"damping": 0.3}), precision="float64").rollout(8)
    objective = Objective(meshed, target, ["damping"], frames=8, precision="float64")
    assert (np.linalg.norm(objective.trajectory() - ball["origin"], axis=2) < ball["radius"]).any()  # it touched
    checks = finite_difference_check(objective, rel_steps=(1e-6, 1e-7, 1e-8))
    assert min(c.rel_error for c in checks) < 1e-4


def test_gradients_refuse_a_moving_collider(tmp_path):
    _, _, collider = rising_box(tmp_path, 1.0)
    scene = with_meshes(cloth_scene(), tmp_path, collider)
    with pytest.raises(ValueError, match="moving mesh collider.*static mesh colliders only"):
        warpcloth.loss_and_grad(scene, np.zeros((2, N * N, 3)), params=["ks"], frames=1)


# --- output ------------------------------------------------------------------------------------------------------


def test_usd_output_holds_the_colliders(tmp_path):
    # A static collider written once, a moving one at every frame it moves (USD holds its last sample after).
    from pxr import Usd, UsdGeom

    points, tris = icosphere((0.5, 0.3, 0.5), 0.2, subdivisions=1)
    _, _, rising = rising_box(tmp_path, 3.0)
    rising["keyframes"][1]["frame"] = 4
    scene = with_meshes(cloth_scene(), tmp_path, {"mesh": save(tmp_path, "ball.obj", points, tris), "friction": 0.1},
                        rising)
    traj = Simulator(scene).rollout(6)
    warpcloth.write_usd(tmp_path / "out.usda", scene, traj)
    stage = Usd.Stage.Open(str(tmp_path / "out.usda"))
    ball = UsdGeom.Mesh(stage.GetPrimAtPath("/World/MeshColliders/Mesh0"))
    moving = UsdGeom.Mesh(stage.GetPrimAtPath("/World/MeshColliders/Mesh1"))
    assert ball.GetPointsAttr().GetTimeSamples() == []
    np.testing.assert_allclose(np.asarray(ball.GetPointsAttr().Get()), points, atol=1e-6)
    assert np.asarray(ball.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3).shape == tris.shape
    assert moving.GetPointsAttr().GetTimeSamples() == [0.0, 1.0, 2.0, 3.0, 4.0]
    box_points, _ = box((0.2, 0.3, 0.2), (0.8, 0.5, 0.8))
    for frame in (2, 6):
        np.testing.assert_allclose(np.asarray(moving.GetPointsAttr().Get(frame)),
                                   box_points + [0.0, 3.0 * min(frame, 4) / 4.0, 0.0], atol=1e-6)


# --- the scene keys ----------------------------------------------------------------------------------------------


BAD = {
    "not a list": ({"mesh": "box.obj", "friction": 0.3}, r"'meshes' expected a list of mesh colliders"),
    "not an object": ([3], r"'meshes\[0\]' must be a JSON object"),
    "no friction": ([{"mesh": "box.obj"}], r"missing key 'meshes\[0\].friction'"),
    "friction above 1": ([{"mesh": "box.obj", "friction": 1.5}], (r"'meshes\[0\].friction' expected a finite number "
                         r"in \[0, 1\]")),
    "unknown key": ([{"mesh": "box.obj", "friction": 0.3, "colour": 1}], (r"unknown key 'meshes\[0\].colour' "
                    r"\(expected one of: friction, keyframes, mesh, prim, transform\)")),
    "missing file": ([{"mesh": "table.obj", "friction": 0.3}], (r"'meshes\[0\].mesh' = \"table.obj\": no such file "
                     r"\(.*table.obj; a relative path is relative to the scene file's folder\)")),
    "not a mesh file": ([{"mesh": "box.stl", "friction": 0.3}], (r"'meshes\[0\].mesh' = \"box.stl\" is not an OBJ or "
                        r"USD file")),
    "bad scale": ([{"mesh": "box.obj", "friction": 0.3, "transform": {"scale": [1, 0, 1]}}],
                  r"'meshes\[0\].transform.scale' expected a number > 0 or a list of 3 numbers > 0"),
    "bad transform key": ([{"mesh": "box.obj", "friction": 0.3, "transform": {"shift": [0, 1, 0]}}],
                          r"unknown key 'meshes\[0\].transform.shift'"),
    "keyframe without frame": ([{"mesh": "box.obj", "friction": 0.3, "keyframes": [{"translate": [0, 1, 0]}]}],
                               r"missing key 'meshes\[0\].keyframes\[0\].frame'"),
    "keyframes out of order": ([{"mesh": "box.obj", "friction": 0.3, "keyframes": [{"frame": 9}, {"frame": 3}]}],
                               r"'meshes\[0\].keyframes\[1\].frame' = 3 does not come after the frame 9"),
    "negative frame": ([{"mesh": "box.obj", "friction": 0.3, "keyframes": [{"frame": -1}]}],
                       r"'meshes\[0\].keyframes\[0\].frame' expected an integer >= 0"),
    "prim of an OBJ": ([{"mesh": "box.obj", "friction": 0.3, "prim": "/World/Box"}],
                       r"'meshes\[0\].prim' names a prim, but \"box.obj\" is an OBJ file"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_mesh_keys_are_refused_with_the_key_named(case, tmp_path):
    meshes, message = BAD[case]
    points, tris = box((0, 0, 0), (1, 1, 1))
    save(tmp_path, "box.obj", points, tris)
    (tmp_path / "box.stl").write_text("solid\n")
    data = {**cloth_scene(), "meshes": meshes}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(data))
    with pytest.raises(SceneError, match=f"^{path}: {message}"):
        load_scene(path)


def test_bad_mesh_file_is_refused_when_the_simulation_is_built(tmp_path):
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nf 1 2 3\n")
    scene = with_meshes(cloth_scene(), tmp_path, {"mesh": "broken.obj", "friction": 0.3})
    with pytest.raises(SceneError, match=r"broken.obj: line 3: vertex index 3 is beyond the file's 2 vertices"):
        Simulator(scene)


def test_mesh_collider_keys_round_trip(tmp_path):
    points, tris = box((0, 0, 0), (1, 1, 1))
    collider = {"mesh": save(tmp_path, "box.obj", points, tris), "friction": 0.25,
                "transform": {"translate": [0, 1, 0], "rotate": [0, 45, 0], "scale": 0.5},
                "keyframes": [{"frame": 0}, {"frame": 30, "rotate": [0, 90, 0]}]}
    scene = with_meshes(cloth_scene(), tmp_path, collider)
    again = parse_scene(json.loads(json.dumps(scene.to_dict())), source="elsewhere")
    assert again.meshes == scene.meshes
    m = scene.meshes[0]
    assert m.mesh == str(tmp_path / "box.obj") and m.transform.scale == (0.5, 0.5, 0.5)
    assert [k.frame for k in m.keyframes] == [0, 30]
    # The pose at frame 15: half way between the keyframes' rotations, after the static transform.
    frames = warpcloth.mesh_colliders.collider_geometry(m).frames
    assert frames.shape[0] == 31
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)
    turn = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # 45 degrees about y
    static = (points * 0.5) @ turn.T + [0.0, 1.0, 0.0]
    np.testing.assert_allclose(frames[15], static @ turn.T, atol=1e-12)
