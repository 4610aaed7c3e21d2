"""The Python API takes NumPy values and a scene's own values back, refuses to step a diverged state, refuses
variants the scene cannot hold, and reaches Python between chunks of a large frame (Ctrl-C), with chunked frames
bitwise equal to whole ones."""

import json
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from warpcloth import DivergenceError, SceneError, Simulator, load_scene, parse_scene

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def shipped(name):
    return load_scene(SCENES / f"{name}.json")


def small(name, n=10, **changes):
    """A smaller cloth with the shipped grid spacing (1/49), so the physics keeps its meaning."""
    size = (n - 1) / 49.0
    return shipped(name).with_cloth(num_width_points=n, num_height_points=n, width=size, height=size,
                                    pinned=[[0, 0], [n - 1, 0]], **changes)


# --- NumPy values ----------------------------------------------------------------------------------------------


def test_numpy_scalars_are_taken_as_python_numbers():
    s = shipped("pinned2")
    changed = s.with_cloth(ks=np.float32(100), density=np.float64(120.5), num_width_points=np.int64(10),
                           num_height_points=np.int32(12), enable_bending=np.bool_(False), damping=np.array(0.5),
                           pinned=np.array([[0, 0], [9, 11]]))
    c = changed.cloth
    assert (c.ks, c.density, c.num_width_points, c.num_height_points, c.damping) == (100.0, 120.5, 10, 12, 0.5)
    assert c.enable_bending is False and c.pinned == ((0, 0), (9, 11))
    assert all(type(v) is float for v in (c.ks, c.density, c.damping))
    assert all(type(v) is int for v in (c.num_width_points, c.num_height_points, *c.pinned[1]))
    sim = changed.with_simulation(gravity=np.array([0.0, -9.8, 0.0], dtype=np.float32),
                                  simulation_steps=np.uint16(20), self_collision=np.bool_(False)).simulation
    assert sim.gravity == pytest.approx((0.0, -9.8, 0.0)) and sim.simulation_steps == 20
    assert sim.self_collision is False and type(sim.simulation_steps) is int
    json.dumps(changed.to_dict())  # plain Python values all the way down


def test_numpy_vectors_in_a_scene_dictionary():
    data = shipped("sphere").to_dict()
    data["sphere"]["origin"] = np.array([0.5, 0.2, 0.5])
    data["plane"] = {"point": np.zeros(3), "normal": np.array([0, 2, 0]), "friction": np.float16(0.5)}
    scene = parse_scene(data)
    assert scene.sphere.origin == (0.5, 0.2, 0.5) and scene.plane.normal == (0.0, 1.0, 0.0)
    assert scene.plane.friction == 0.5


@pytest.mark.parametrize("changes, expected", [
    ({"ks": np.float32("nan")}, "'cloth.ks' expected a finite number >= 0"),
    ({"ks": np.float64(1e300)}, "'cloth.ks' expected a finite number >= 0"),
    ({"ks": np.array([1.0, 2.0])}, "'cloth.ks' expected a finite number >= 0"),
    ({"num_width_points": np.float64(10.5)}, "'cloth.num_width_points' expected an integer"),
    ({"enable_shearing": np.int64(1)}, "'cloth.enable_shearing' expected true or false"),
    ({"pinned": np.array([[0.5, 0.0]])}, "'cloth.pinned[0]' expected an [x, y] pair of integers"),
    ({"pinned": np.array([0, 0])}, "'cloth.pinned[0]' expected an [x, y] pair of integers"),
])
def test_bad_numpy_values_get_the_scene_message(changes, expected):
    with pytest.raises(SceneError) as err:
        shipped("pinned2").with_cloth(**changes)
    message = str(err.value)
    assert message.startswith(f"{SCENES / 'pinned2.json'}: ") and expected in message, message


# --- a scene's own values round-trip ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pinned2", "pinned4", "sphere", "plane", "selfCollision"])
def test_a_scene_takes_its_own_values_back(name):
    s = shipped(name)
    assert s.with_cloth(pinned=s.cloth.pinned) == s
    assert s.with_cloth(**asdict(s.cloth)) == s
    assert s.with_simulation(**asdict(s.simulation)) == s
    data = {"cloth": asdict(s.cloth), "simulation": asdict(s.simulation)}
    for collider in ("sphere", "plane"):
        if getattr(s, collider) is not None:
            data[collider] = asdict(getattr(s, collider))
    assert parse_scene(data, source=s.source) == s
    assert parse_scene(s.to_dict(), source=s.source) == s


# --- stepping after a divergence -------------------------------------------------------------------------------


def test_a_diverged_state_is_not_stepped_on():
    sim = Simulator(small("pinned2").with_simulation(simulation_steps=2))
    with pytest.raises(DivergenceError) as err:
        sim.rollout(60)
    frame, steps = err.value.frame, sim.steps
    assert frame == sim.frame and steps == 2 * frame and not np.isfinite(sim.positions).all()
    expected = rf"diverged \(non-finite positions\) at frame {frame} \(substep {steps}\).*create a new Simulator"
    for again in (sim.step, sim.advance_frame, lambda: sim.rollout(1)):
        with pytest.raises(DivergenceError, match=expected) as again_err:
            again()
        assert again_err.value.frame == frame
    assert (sim.frame, sim.steps) == (frame, steps)  # nothing ran


def test_rollout_frames_must_be_a_count():
    sim = Simulator(small("pinned2", n=6))
    with pytest.raises(TypeError, match="frames must be an integer >= 0, got 2.5"):
        sim.rollout(2.5)
    with pytest.raises(ValueError, match="frames must be >= 0, got -1"):
        sim.rollout(-1)
    assert sim.rollout(np.int64(1)).shape == (2, 36, 3)


# --- variants --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("scene, variants, error, expected", [
    ("pinned2", {"ks": []}, ValueError, "variant 'ks' is an empty list"),
    ("pinned2", {"ks": np.array([])}, ValueError, "variant 'ks' is an empty list"),
    ("pinned2", {"sphere_friction": [0.1]}, SceneError, "variant 'sphere_friction' given, but the scene has no sphere"),
    ("sphere", {"plane_friction": [0.1, 0.2]}, SceneError, "variant 'plane_friction' given, but the scene has no plane"),
    ("sphere", {"sphere_friction": [0.2, 1.5]}, SceneError, "'sphere.friction' expected a finite number in [0, 1]"),
    ("pinned2", {"ks": [100.0, -1.0]}, SceneError, "'cloth.ks' expected a finite number >= 0"),
    ("pinned2", {"density": [1e-30]}, SceneError, "'cloth.density'"),
    ("pinned2", {"ks": ["stiff"]}, ValueError, "variant 'ks' must be a flat list of finite numbers"),
    ("pinned2", {"ks": [[1.0, 2.0]]}, ValueError, "variant 'ks' must be a flat list of finite numbers"),
    ("pinned2", {"ks": [1.0, np.nan]}, ValueError, "variant 'ks' must be a flat list of finite numbers"),
    ("pinned2", {"ks": [1.0, 2.0], "damping": [1.0]}, ValueError, "the same length"),
    ("pinned2", {"stiffness": [1.0]}, ValueError, "unknown variant parameter 'stiffness'"),
    ("pinned2", [("ks", [1.0])], TypeError, "variants must be a dict"),
])
def test_bad_variants_are_refused(scene, variants, error, expected):
    with pytest.raises(error) as err:
        Simulator(small(scene, n=6), variants=variants)
    assert expected in str(err.value), str(err.value)


def test_numpy_variants_match_separate_runs():
    sc = small("pinned2", n=8)
    sim = Simulator(sc, variants={"ks": np.array([500.0, 5000.0], dtype=np.float32), "density": (100, np.int64(150))})
    assert sim.copies == 2
    batched = sim.rollout(2)
    assert batched.shape == (3, 2, 64, 3)
    for k, (ks, density) in enumerate(((500.0, 100.0), (5000.0, 150.0))):
        alone = Simulator(sc.with_cloth(ks=ks, density=density)).rollout(2)
        np.testing.assert_allclose(batched[:, k], alone, rtol=0, atol=1e-6)
    assert np.abs(batched[-1, 0] - batched[-1, 1]).max() > 1e-5  # the copies are different cloths


# --- chunked frames --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["pinned2", "selfCollision", "sphere"])
def test_chunked_frames_equal_whole_frames_bitwise(name):
    sc = small(name, n=12)
    whole = Simulator(sc)
    assert whole.substeps_per_chunk == sc.simulation.simulation_steps == 30  # a small cloth runs frames whole
    expected = whole.rollout(8)
    for chunk, graph in ((7, True), (1, True), (4, False)):  # 30 = 4 x 7 + 2: a short last chunk too
        sim = Simulator(sc, substeps_per_chunk=chunk, graph=graph)
        assert sim.substeps_per_chunk == chunk
        got = sim.rollout(8)
        assert sim.steps == 8 * 30 and sim.frame == 8
        assert np.array_equal(got, expected), f"chunk {chunk}, graph {graph}: {np.abs(got - expected).max()}"
    assert np.abs(expected[-1] - expected[0]).max() > 0.005  # the cloth moved: the frames compared are not rest


def test_chunk_option_is_checked():
    with pytest.raises(ValueError, match="substeps_per_chunk must be >= 1"):
        Simulator(small("pinned2", n=6), substeps_per_chunk=0)
    with pytest.raises(TypeError, match="substeps_per_chunk must be an integer"):
        Simulator(small("pinned2", n=6), substeps_per_chunk=2.5)
    assert Simulator(small("pinned2", n=6), substeps_per_chunk=1000).substeps_per_chunk == 30


# A cloth large enough that one frame takes many seconds on one CPU core: 700 x 700 masses, 450 substeps a frame
# (at 6 frames per second: CS184's substep of 1/2700 s), ks scaled to keep that substep stable.
INTERRUPTED = """
import sys, time
import warpcloth

n = 700
scene = warpcloth.load_scene(sys.argv[1]).with_cloth(
    num_width_points=n, num_height_points=n, ks=5000.0 * (49 / (n - 1)) ** 2, pinned=[[0, 0], [n - 1, 0]]
).with_simulation(frames_per_sec=6.0, simulation_steps=450, self_collision=False)
sim = warpcloth.Simulator(scene)
sim.step()  # loads the kernels
start = time.perf_counter()
sim.step()
print("step", time.perf_counter() - start, "chunk", sim.substeps_per_chunk, flush=True)
try:
    print("stepping", flush=True)
    sim.rollout(3)
    print("finished", flush=True)
except KeyboardInterrupt:
    print("interrupted", sim.steps, sim.frame, flush=True)
    sys.exit(130)
"""


def test_ctrl_c_interrupts_a_large_frame_promptly():
    proc = subprocess.Popen([sys.executable, "-c", INTERRUPTED, str(SCENES / "pinned2.json")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        first = proc.stdout.readline().split()
        assert first[:1] == ["step"], first + [proc.stderr.read()]
        step_s, chunk = float(first[1]), int(first[3])
        assert 450 * step_s > 4.0, f"one frame takes {450 * step_s:.1f} s here: too short to show the interrupt"
        assert 1 <= chunk < 450 and chunk * step_s < 0.5
        assert proc.stdout.readline().strip() == "stepping"
        time.sleep(1.5)  # well inside the first frame
        sent = time.perf_counter()
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
        waited = time.perf_counter() - sent
    finally:
        proc.kill()
    assert proc.returncode == 130, err
    assert waited < 3.0, f"exited {waited:.1f} s after SIGINT"
    word, steps, frame = out.split()
    assert word == "interrupted" and int(frame) == 0
    assert 2 < int(steps) < 2 + 450 and (int(steps) - 2) % chunk == 0  # whole chunks after the two single steps


def test_self_collision_cells_beyond_memory_are_refused():
    with pytest.raises(SceneError, match=r"'cloth.thickness' = 1e-09 is too small .* more than 100000; use a "
                                         r"thickness of at least"):
        Simulator(small("pinned2", n=6).with_cloth(thickness=1e-9))
    Simulator(small("pinned2", n=6).with_cloth(thickness=1e-9).with_simulation(self_collision=False))
