"""Bad inputs get a clear error naming the source, the key, what was wrong and what is accepted: scene files that
are not UTF-8 JSON objects, numbers that would break float32 arithmetic later, and USD stages that are not the cloth
they claim to be. Never a traceback from deep inside, never a silent NaN."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from warpcloth import SceneError, load_scene, parse_scene, scene_warnings, write_usd
from warpcloth.model import build_grid
from warpcloth.stability import grid_spacing, stable_timestep

SCENES = Path(__file__).resolve().parent.parent / "scenes"
PINNED2 = (SCENES / "pinned2.json").read_text(encoding="utf-8")


def _full_scene() -> dict:
    """pinned2 with a sphere, a plane and every simulation key: every numeric key of the format is present."""
    data = json.loads(PINNED2)
    data["sphere"] = {"origin": [0.5, 0.2, 0.5], "radius": 0.2, "friction": 0.3}
    data["plane"] = {"point": [0.0, -0.5, 0.0], "normal": [0.0, 1.0, 0.0], "friction": 0.5}
    data["simulation"] = {"frames_per_sec": 90, "simulation_steps": 30, "gravity": [0.0, -9.8, 0.0], "seed": 3}
    return data


def _write(tmp_path: Path, name: str, content: bytes | str) -> Path:
    path = tmp_path / name
    if isinstance(content, str):
        path.write_text(content, encoding="utf-8")
    else:
        path.write_bytes(content)
    return path


def _refused(path: Path, *expected: str) -> str:
    with pytest.raises(SceneError) as err:
        load_scene(path)
    message = str(err.value)
    assert message.startswith(f"{path}: "), message
    for text in expected:
        assert text in message, message
    return message


# --- files that are not UTF-8 JSON objects ---------------------------------------------------------------------


def test_utf8_with_a_byte_order_mark_is_accepted(tmp_path):
    path = _write(tmp_path, "bom.json", b"\xef\xbb\xbf" + PINNED2.encode("utf-8"))
    assert load_scene(path).to_dict() == load_scene(SCENES / "pinned2.json").to_dict()


def test_latin1_file_is_refused(tmp_path):
    text = PINNED2.replace('"damping": 0.2', '"damping": 0.2, "caf\u00e9": 1')
    path = _write(tmp_path, "latin1.json", text.encode("latin-1"))
    _refused(path, "not UTF-8", "byte 0xe9", "save it as UTF-8")


@pytest.mark.parametrize("encoding, named", [("utf-16", "UTF-16 (little-endian)"), ("utf-16-be", "NUL byte"),
                                             ("utf-16-le", "NUL byte"), ("utf-32", "UTF-32")])
def test_utf16_and_utf32_files_are_refused(tmp_path, encoding, named):
    path = _write(tmp_path, f"{encoding}.json", PINNED2.encode(encoding))
    _refused(path, named, "must be UTF-8")


@pytest.mark.parametrize("content", ["", "   \n\t ", b"\xef\xbb\xbf"])
def test_empty_file_is_refused(tmp_path, content):
    _refused(_write(tmp_path, "empty.json", content), "the file is empty", "'cloth'")


@pytest.mark.parametrize("cut", [1, 2, 3])
def test_truncated_file_is_refused(tmp_path, cut):
    text = PINNED2.strip()
    path = _write(tmp_path, "cut.json", text[: len(text) * cut // 4])
    _refused(path, "malformed JSON at line")


def test_pathologically_nested_json_is_refused(tmp_path):
    depth = 200_000
    _refused(_write(tmp_path, "deep.json", "[" * depth + "]" * depth), "nested too deeply")
    deep_pin = "[" * 500 + "]" * 500  # within the parser's reach, but no [x, y] pair
    text = PINNED2.replace("[49, 0]", deep_pin)
    message = _refused(_write(tmp_path, "deep_pin.json", text), "'cloth.pinned[1]' expected an [x, y] pair")
    assert len(message) < 400  # the nested value is shown cut short


@pytest.mark.parametrize("where", ["top", "cloth"])
def test_duplicate_keys_are_refused(tmp_path, where):
    if where == "top":
        text = PINNED2.rstrip().removesuffix("}") + ', "cloth": {}}'
        key = "'cloth'"
    else:
        text = PINNED2.replace('"ks": 5000.0', '"ks": 5000.0, "ks": 50.0')
        key = "'ks'"
    _refused(_write(tmp_path, "dup.json", text), f"duplicate key {key}", "each key may appear once")


def test_integer_literal_beyond_the_digit_limit_is_refused(tmp_path):
    text = PINNED2.replace('"ks": 5000.0', '"ks": 1' + "0" * 5000)
    _refused(_write(tmp_path, "digits.json", text), "malformed JSON")


def test_not_a_path_is_a_type_error():
    with pytest.raises(TypeError, match="load_scene: expected a scene file path"):
        load_scene(42)


# --- numbers that validate as numbers but break arithmetic later -----------------------------------------------

# (path to the value in _full_scene(), the key the message names)
NUMERIC_KEYS = [
    (("cloth", "width"), "cloth.width"),
    (("cloth", "height"), "cloth.height"),
    (("cloth", "num_width_points"), "cloth.num_width_points"),
    (("cloth", "num_height_points"), "cloth.num_height_points"),
    (("cloth", "thickness"), "cloth.thickness"),
    (("cloth", "damping"), "cloth.damping"),
    (("cloth", "density"), "cloth.density"),
    (("cloth", "ks"), "cloth.ks"),
    (("cloth", "orientation"), "cloth.orientation"),
    (("sphere", "origin", 0), "sphere.origin"),
    (("sphere", "radius"), "sphere.radius"),
    (("sphere", "friction"), "sphere.friction"),
    (("plane", "point", 1), "plane.point"),
    (("plane", "normal", 2), "plane.normal"),
    (("plane", "friction"), "plane.friction"),
    (("simulation", "frames_per_sec"), "simulation.frames_per_sec"),
    (("simulation", "simulation_steps"), "simulation.simulation_steps"),
    (("simulation", "gravity", 0), "simulation.gravity"),
    (("simulation", "seed"), "simulation.seed"),
]
EXTREMES = {"1e308": 1e308, "-1e308": -1e308, "1e-320": 1e-320, "1e-13": 1e-13, "1e13": 1e13,
            "10**400": 10**400, "-(10**400)": -(10**400)}


def _set(data: dict, path: tuple, value) -> dict:
    target = data
    for step in path[:-1]:
        target = target[step]
    target[path[-1]] = value
    return data


@pytest.mark.parametrize("value", sorted(EXTREMES))
@pytest.mark.parametrize("path, key", NUMERIC_KEYS, ids=[k for _, k in NUMERIC_KEYS])
def test_extreme_numbers_are_refused_in_every_numeric_key(path, key, value):
    data = _set(_full_scene(), path, EXTREMES[value])
    if (key, value) == ("simulation.seed", "1e13"):  # a seed is no quantity: any integer NumPy takes will do
        assert parse_scene(data).simulation.seed == 10**13
        return
    with pytest.raises(SceneError) as err:
        parse_scene(data, source="extreme.json")
    message = str(err.value)
    assert message.startswith(f"extreme.json: '{key}' expected "), message
    assert "got " in message and len(message) < 400


def test_the_limits_themselves_are_accepted():
    data = _full_scene()
    data["cloth"].update(ks=1e12, thickness=1e-12, damping=1e-12)
    data["sphere"].update(radius=1e12, friction=1e-12)
    data["simulation"].update(gravity=[1e-12, -1e12, 0.0], seed=2**63 - 1)
    scene = parse_scene(data)
    assert scene.cloth.ks == 1e12 and scene.sphere.radius == 1e12 and scene.simulation.seed == 2**63 - 1


@pytest.mark.parametrize("value, why", [(1e308, "overflow"), (1e-300, "underflow"), (10**400, "too large for a float")])
def test_magnitude_messages_say_why(value, why):
    with pytest.raises(SceneError, match=why):
        parse_scene(_set(_full_scene(), ("cloth", "ks"), value), source="s.json")


def test_grid_whose_mass_count_overflows_is_refused():
    data = _set(_full_scene(), ("cloth", "num_width_points"), 20_000)
    _set(data, ("cloth", "num_height_points"), 20_000)
    with pytest.raises(SceneError, match=r"'cloth.num_width_points' x 'cloth.num_height_points' = 20000 x 20000 = "
                                         r"400000000 masses, more than the 100000000"):
        parse_scene(data, source="big.json")
    with pytest.raises(SceneError, match=r"'cloth.num_width_points' expected an integer >= 1, at most 100000000, got "
                                         r"1000000000000: too large"):
        parse_scene(_set(_full_scene(), ("cloth", "num_width_points"), 10**12), source="big.json")
    with pytest.raises(SceneError, match="'simulation.simulation_steps' expected an integer >= 1, at most 1000000"):
        parse_scene(_set(_full_scene(), ("simulation", "simulation_steps"), 10**7), source="big.json")


@pytest.mark.parametrize("changes, derived", [
    ({"width": 1e-6, "height": 1e-6, "density": 1e-6}, "the mass per point"),
    ({"width": 1e6, "height": 1e6, "density": 1e6, "num_width_points": 2, "num_height_points": 2, "pinned": []},
     "the mass per point"),
    ({"width": 1e-9, "density": 1e6, "num_width_points": 10_000, "num_height_points": 2, "pinned": []},
     "the grid spacing along the width"),
])
def test_derived_quantities_outside_float32_are_refused(changes, derived):
    data = _full_scene()
    data["cloth"].update(changes)
    with pytest.raises(SceneError) as err:
        parse_scene(data, source="derived.json")
    message = str(err.value)
    assert message.startswith(f"derived.json: {derived}") and "outside [1e-12, 1e12]" in message, message


def test_substep_outside_float32_is_refused():
    data = _full_scene()
    data["simulation"].update(frames_per_sec=1e12, simulation_steps=1000)
    with pytest.raises(SceneError, match=r"derived.json: the substep, .* is 1e-15 s, outside \[1e-12, 1e12\]"):
        parse_scene(data, source="derived.json")


def test_negative_seed_is_refused():
    with pytest.raises(SceneError, match="'simulation.seed' expected an integer >= 0"):
        parse_scene(_set(_full_scene(), ("simulation", "seed"), -1), source="s.json")


def test_plane_normal_is_normalised_without_overflow():
    data = _set(_full_scene(), ("plane", "normal"), [3e11, 4e11, 0.0])
    assert parse_scene(data).plane.normal == pytest.approx((0.6, 0.8, 0.0), rel=1e-15)
    data = _set(_full_scene(), ("plane", "normal"), [1e12, 1e12, 1e12])
    normal = parse_scene(data).plane.normal
    assert all(math.isfinite(c) for c in normal) and math.hypot(*normal) == pytest.approx(1.0, rel=1e-15)
    data = _set(_full_scene(), ("plane", "normal"), [1e-12, 0.0, 0.0])
    assert parse_scene(data).plane.normal == (1.0, 0.0, 0.0)


CORNERS = {  # scenes at the edges of what parse_scene accepts
    "stiff and light": {"cloth": {"ks": 1e12, "density": 1e-6, "width": 1e-2, "height": 1e-2,
                                  "num_width_points": 3, "num_height_points": 3, "pinned": []}},
    "soft and heavy": {"cloth": {"ks": 1e-12, "density": 1e12, "width": 1.0, "height": 1.0}},
    "slow frames": {"simulation": {"frames_per_sec": 1e-11, "simulation_steps": 1}},
    "fast frames": {"simulation": {"frames_per_sec": 1e5, "simulation_steps": 1_000_000}},
    "huge sphere": {"sphere": {"origin": [0.0, -1e12, 0.0], "radius": 1e12, "friction": 1.0}},
}


@pytest.mark.parametrize("name", sorted(CORNERS))
def test_stability_figures_of_extreme_scenes_are_finite(name):
    data = _full_scene()
    for section, changes in CORNERS[name].items():
        data[section].update(changes)
    scene = parse_scene(data, source=name)
    limit = stable_timestep(scene)
    assert limit > 0.0 and not math.isnan(limit)
    assert grid_spacing(scene) > 0.0
    for warning in scene_warnings(scene):
        assert "nan" not in warning.lower() and "inf" not in warning.lower(), warning


# --- the command line ------------------------------------------------------------------------------------------

CLI_CASES = {
    "latin1": (PINNED2.replace('"damping": 0.2', '"damping": 0.2, "caf\u00e9": 1').encode("latin-1"), "not UTF-8"),
    "duplicate": (PINNED2.replace('"ks": 5000.0', '"ks": 5000.0, "ks": 50.0').encode(), "duplicate key 'ks'"),
    "huge ks": (PINNED2.replace('"ks": 5000.0', '"ks": 1e308').encode(), "'cloth.ks'"),
}


@pytest.mark.parametrize("case", sorted(CLI_CASES))
def test_cli_names_the_file_in_one_error_line(tmp_path, case):
    content, expected = CLI_CASES[case]
    path = _write(tmp_path, "bad.json", content)
    out = tmp_path / "o.usda"
    run = subprocess.run([sys.executable, "-m", "warpcloth", "simulate", str(path), "--frames", "2", "--out", str(out)],
                         check=False, capture_output=True, text=True, timeout=120, cwd=tmp_path,
                         env={**os.environ, "PYTHONIOENCODING": "utf-8"})
    assert run.returncode == 2, run.stderr
    errors = [line for line in run.stderr.splitlines() if line.startswith("warpcloth: error:")]
    assert len(errors) == 1 and str(path) in errors[0] and expected in errors[0], run.stderr
    assert "Traceback" not in run.stderr and not out.exists()


# --- USD stages ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_scene():
    return load_scene(SCENES / "pinned2.json").with_cloth(num_width_points=6, num_height_points=6, pinned=[[0, 0]])


def _trajectory(scene, frames=3):
    rest = build_grid(scene).rest_positions
    return np.stack([rest - [0.0, 0.01 * k, 0.0] for k in range(frames)])


@pytest.fixture
def stage(tmp_path, small_scene):
    path = tmp_path / "cloth.usda"
    write_usd(path, small_scene, _trajectory(small_scene))
    return path


def _read_refused(path, *expected, num_points=None):
    from warpcloth.usd import read_trajectory

    with pytest.raises(SceneError) as err:
        read_trajectory(path, num_points=num_points)
    message = str(err.value)
    assert message.startswith(f"{path}"), message
    for text in expected:
        assert text in message, message
    return message


def test_a_good_stage_reads_back(stage, small_scene):
    from warpcloth.usd import read_trajectory

    traj = read_trajectory(stage, num_points=36)
    assert traj.points.shape == (3, 36, 3) and traj.frames == [0, 1, 2] and traj.scene == parse_scene(
        small_scene.to_dict(), source=f"{stage} (customData)")


@pytest.mark.parametrize("ext", [".usda", ".usdc"])
def test_truncated_stage_is_refused(tmp_path, small_scene, ext):
    whole = tmp_path / f"whole{ext}"
    write_usd(whole, small_scene, _trajectory(small_scene))
    raw = whole.read_bytes()
    cut = _write(tmp_path, f"cut{ext}", raw[: len(raw) // 2])
    _read_refused(cut, "cannot open as a USD stage")


@pytest.mark.parametrize("ext", [".usda", ".usdc", ".usd"])
def test_empty_and_random_byte_stages_are_refused(tmp_path, ext):
    _read_refused(_write(tmp_path, f"empty{ext}", b""), "the file is empty")
    noise = np.random.default_rng(7).integers(0, 256, size=4096, dtype=np.uint8).tobytes()
    _read_refused(_write(tmp_path, f"noise{ext}", noise), "cannot open as a USD stage")


def test_json_under_a_usda_name_is_refused(tmp_path):
    _read_refused(_write(tmp_path, "scene.usda", PINNED2), "holds JSON (a scene file?), not a USD stage")


def test_missing_stage_and_folder_are_refused(tmp_path):
    _read_refused(tmp_path / "absent.usda", "no such stage")
    (tmp_path / "dir.usda").mkdir()
    _read_refused(tmp_path / "dir.usda", "a folder, not a USD stage")


def _edit_points(path, frame, values):
    from pxr import Usd, UsdGeom, Vt

    stage = Usd.Stage.Open(str(path))
    attr = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth")).GetPointsAttr()
    attr.Set(Vt.Vec3fArray.FromNumpy(np.asarray(values, dtype=np.float32)), frame)
    stage.GetRootLayer().Save()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_stage_with_non_finite_points_is_refused(stage, small_scene, bad):
    points = _trajectory(small_scene)[1].copy()
    points[4, 1] = bad
    _edit_points(stage, 1, points)
    _read_refused(stage, "non-finite points (NaN or infinity)", "first at frame 1", "/World/Cloth")


def test_stage_whose_point_count_changes_is_refused(stage, small_scene):
    _edit_points(stage, 2, _trajectory(small_scene)[2][:30])
    _read_refused(stage, "changes its point count between frames (30 to 36)")


def test_stage_that_does_not_match_the_scene_is_refused(stage):
    _read_refused(stage, "has 36 points, expected 2500", num_points=2500)


def test_stage_whose_own_scene_does_not_match_its_mesh_is_refused(stage):
    from pxr import Usd

    usd = Usd.Stage.Open(str(stage))
    layer = usd.GetRootLayer()
    data = dict(layer.customLayerData)
    scene = json.loads(data["warpcloth:scene"])
    scene["cloth"]["num_width_points"] = 7
    data["warpcloth:scene"] = json.dumps(scene)
    layer.customLayerData = data
    layer.Save()
    _read_refused(stage, "has 36 points, but the stage's own scene", "7 x 6 = 42")


def test_stage_with_a_broken_scene_record_is_refused(stage):
    from pxr import Usd

    usd = Usd.Stage.Open(str(stage))  # held: the layer lives as long as its stage
    layer = usd.GetRootLayer()
    layer.customLayerData = {**dict(layer.customLayerData), "warpcloth:scene": '{"cloth": {'}
    layer.Save()
    _read_refused(stage, "customData warpcloth:scene", "not a valid JSON scene")


def test_stage_with_no_cloth_mesh_is_refused(tmp_path):
    from pxr import Usd, UsdGeom

    path = tmp_path / "empty_world.usda"
    usd = Usd.Stage.CreateNew(str(path))
    UsdGeom.Xform.Define(usd, "/World")
    UsdGeom.Sphere.Define(usd, "/World/Sphere")
    usd.GetRootLayer().Save()
    _read_refused(path, "holds no cloth mesh", "/World/Cloth")


def test_fit_target_from_a_bad_stage_names_the_file(tmp_path):
    from warpcloth.diff.loss import load_target

    path = _write(tmp_path, "target.usdc", b"PXR-USDC" + b"\x00" * 10)
    with pytest.raises(SceneError, match=re.escape(f"{path}: cannot open as a USD stage")):
        load_target(str(path), num_points=36)


def test_write_refuses_positions_beyond_float32(tmp_path, small_scene):
    traj = _trajectory(small_scene)
    traj[1, 3, 0] = 1e39
    with pytest.raises(ValueError, match="beyond the .* float32"):
        write_usd(tmp_path / "big.usda", small_scene, traj)
    assert not (tmp_path / "big.usda").exists()
