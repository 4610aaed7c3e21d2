"""Scene files: the five CS184 scenes load as CS184 reads them, and every kind of bad input is named clearly."""

import json
import math
from pathlib import Path

import pytest

import warpcloth
from warpcloth import SceneError, load_scene, parse_scene
from warpcloth.scene import shipped_scenes

SCENES = Path(__file__).resolve().parent.parent / "scenes"
CS184 = ["pinned2", "pinned4", "plane", "selfCollision", "sphere"]


@pytest.mark.parametrize("name", CS184)
def test_cs184_scenes_load(name):
    scene = load_scene(SCENES / f"{name}.json")
    c = scene.cloth
    assert (c.num_width_points, c.num_height_points) == (50, 50)
    assert c.mass_per_point == pytest.approx(1.0 * 1.0 * 150.0 / 2500)
    assert scene.simulation.frames_per_sec == 90 and scene.simulation.simulation_steps == 30
    assert scene.simulation.dt == pytest.approx(1 / 2700)
    assert scene.self_collision_active


def test_pins_and_colliders():
    p2 = load_scene(SCENES / "pinned2.json")
    assert p2.cloth.pinned_indices == (0, 49)
    p4 = load_scene(SCENES / "pinned4.json")
    assert sorted(p4.cloth.pinned_indices) == [0, 49, 49 * 50, 49 * 50 + 49]
    sphere = load_scene(SCENES / "sphere.json").sphere
    assert sphere.origin == (0.5, 0.2, 0.5) and sphere.radius == 0.2 and sphere.friction == 0.3
    plane = load_scene(SCENES / "plane.json").plane
    assert plane.normal == (0.0, 1.0, 0.0) and plane.friction == 0.5


def test_plane_normal_is_normalised():
    data = json.loads((SCENES / "plane.json").read_text())
    data["plane"]["normal"] = [0, 3, 4]
    assert parse_scene(data).plane.normal == pytest.approx((0.0, 0.6, 0.8))


def test_simulation_object_defaults_and_overrides():
    data = json.loads((SCENES / "pinned2.json").read_text())
    data["simulation"] = {"frames_per_sec": 60, "simulation_steps": 10, "self_collision": False}
    s = parse_scene(data)
    assert s.simulation.dt == pytest.approx(1 / 600)
    assert s.simulation.gravity == (0.0, -9.8, 0.0)
    assert not s.self_collision_active
    assert not parse_scene(json.loads((SCENES / "pinned2.json").read_text())).with_cloth(thickness=0).self_collision_active


def test_round_trip_through_dict():
    s = load_scene(SCENES / "sphere.json")
    again = parse_scene(json.loads(json.dumps(s.to_dict())), source=s.source)
    assert again == s


def test_per_second_damping_matches_per_step_at_reference_substeps():
    s = load_scene(SCENES / "pinned2.json").with_simulation(damping_mode="per_second")
    assert s.simulation.step_damping(0.2) == pytest.approx(0.002)
    s60 = s.with_simulation(simulation_steps=60)
    # Same decay per second: two steps of the 60-substep factor equal one step of the 30-substep one.
    assert (1 - s60.simulation.step_damping(0.2)) ** 2 == pytest.approx(1 - 0.002)


def _with(mutate):
    data = json.loads((SCENES / "sphere.json").read_text())
    data["plane"] = {"point": [0, 0, 0], "normal": [0, 1, 0], "friction": 0.5}
    mutate(data)
    return data


BAD = {
    "missing cloth key": (lambda d: d["cloth"].pop("ks"), "missing key 'cloth.ks'"),
    "unknown cloth key": (lambda d: d["cloth"].update(kss=1), "unknown key 'cloth.kss'"),
    "unknown top key": (lambda d: d.update(cloth_material={}), "unknown top-level key 'cloth_material'"),
    "no cloth": (lambda d: d.pop("cloth"), "missing top-level key 'cloth'"),
    "string width": (lambda d: d["cloth"].update(width="1"), "'cloth.width' expected a finite number > 0"),
    "zero width": (lambda d: d["cloth"].update(width=0), "'cloth.width' expected a finite number > 0"),
    "negative height": (lambda d: d["cloth"].update(height=-1), "'cloth.height'"),
    "zero points": (lambda d: d["cloth"].update(num_width_points=0), "'cloth.num_width_points' expected an integer"),
    "fractional points": (lambda d: d["cloth"].update(num_height_points=2.5), "'cloth.num_height_points'"),
    "bool points": (lambda d: d["cloth"].update(num_height_points=True), "'cloth.num_height_points'"),
    "zero density": (lambda d: d["cloth"].update(density=0.0), "'cloth.density' expected a finite number > 0"),
    "negative ks": (lambda d: d["cloth"].update(ks=-5), "'cloth.ks' expected a finite number >= 0"),
    "damping above 100": (lambda d: d["cloth"].update(damping=101), "'cloth.damping' expected a finite number in [0, 100]"),
    "negative damping": (lambda d: d["cloth"].update(damping=-0.1), "'cloth.damping'"),
    "orientation 2": (lambda d: d["cloth"].update(orientation=2), "'cloth.orientation' expected 0 (horizontal) or 1"),
    "enable as int": (lambda d: d["cloth"].update(enable_bending=1), "'cloth.enable_bending' expected true or false"),
    "friction above 1": (lambda d: d["sphere"].update(friction=1.5), "'sphere.friction' expected a finite number in [0, 1]"),
    "plane friction": (lambda d: d["plane"].update(friction=-0.5), "'plane.friction'"),
    "zero normal": (lambda d: d["plane"].update(normal=[0, 0, 0]), "'plane.normal' must be a non-zero vector"),
    "short origin": (lambda d: d["sphere"].update(origin=[0, 1]), "'sphere.origin' expected a list of 3 finite numbers"),
    "zero radius": (lambda d: d["sphere"].update(radius=0), "'sphere.radius'"),
    "missing sphere key": (lambda d: d["sphere"].pop("radius"), "missing key 'sphere.radius'"),
    "pin out of range": (lambda d: d["cloth"].update(pinned=[[0, 0], [50, 0]]), "'cloth.pinned[1]' = [50, 0] is outside"),
    "pin negative": (lambda d: d["cloth"].update(pinned=[[-1, 0]]), "'cloth.pinned[0]' = [-1, 0] is outside"),
    "pin not pair": (lambda d: d["cloth"].update(pinned=[[1, 2, 3]]), "'cloth.pinned[0]' expected an [x, y] pair"),
    "pins not list": (lambda d: d["cloth"].update(pinned=5), "'cloth.pinned' expected a list"),
    "cloth not object": (lambda d: d.update(cloth=[1]), "'cloth' must be a JSON object"),
    "bad steps": (lambda d: d.update(simulation={"simulation_steps": 0}), "'simulation.simulation_steps'"),
    "bad fps": (lambda d: d.update(simulation={"frames_per_sec": -90}), "'simulation.frames_per_sec'"),
    "unknown sim key": (lambda d: d.update(simulation={"substeps": 3}), "unknown key 'simulation.substeps'"),
    "bad gravity": (lambda d: d.update(simulation={"gravity": [0, "x", 0]}), "'simulation.gravity'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_names_source_key_and_expectation(case):
    mutate, expected = BAD[case]
    with pytest.raises(SceneError) as err:
        parse_scene(_with(mutate), source="my/scene.json")
    message = str(err.value)
    assert message.startswith("my/scene.json: ")
    assert expected in message


@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan])
def test_non_finite_numbers_are_refused(value):
    # json.loads accepts Infinity and NaN, so a scene file can hold them.
    text = (SCENES / "pinned2.json").read_text().replace('"ks": 5000.0', f'"ks": {json.dumps(value)}')
    with pytest.raises(SceneError, match="'cloth.ks' expected a finite number"):
        parse_scene(json.loads(text))


def test_malformed_json_and_missing_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"cloth": {"width": 1,}}')
    with pytest.raises(SceneError, match=r"bad.json: malformed JSON at line 1, column \d+"):
        load_scene(bad)
    with pytest.raises(SceneError, match="absent.json: no such scene file"):
        load_scene(tmp_path / "absent.json")
    with pytest.raises(SceneError, match="cannot read scene file"):
        load_scene(tmp_path)  # a folder
    top = tmp_path / "top.json"
    top.write_text("[1, 2]")
    with pytest.raises(SceneError, match="the top level must be a JSON object"):
        load_scene(top)


def test_public_api_names():
    for name in ["load_scene", "Simulator", "write_usd", "Scene", "SceneError", "DivergenceError"]:
        assert name in warpcloth.__all__ and hasattr(warpcloth, name)


def test_shipped_scenes_are_the_five_cs184_ones():
    assert shipped_scenes() == tuple(CS184)


@pytest.mark.parametrize("name", CS184)
def test_shipped_scene_by_name_from_any_folder(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scene = load_scene(name)
    assert scene.source == name
    assert scene.to_dict() == load_scene(SCENES / f"{name}.json").to_dict()


def test_a_file_wins_over_a_shipped_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "sphere").write_text((SCENES / "pinned2.json").read_text())
    assert load_scene("sphere").sphere is None  # the file (a pinned cloth), not the shipped sphere scene
    (tmp_path / "plane").mkdir()  # a folder is not a scene file: the shipped scene is read
    assert load_scene("plane").plane is not None


@pytest.mark.parametrize("given, meant", [("sphre", "sphere"), ("Sphere", "sphere"), ("selfcollision", "selfCollision"),
                                          ("pinned2.json", "pinned2"), ("cloth", None)])
def test_unknown_scene_name_lists_the_shipped_ones(given, meant, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SceneError) as err:
        load_scene(given)
    message = str(err.value)
    assert message.startswith(f"{given}: no such scene file, and not the name of a shipped scene")
    assert "shipped scenes: pinned2, pinned4, plane, selfCollision, sphere" in message
    assert (f"did you mean {meant!r}?" in message) if meant else ("did you mean" not in message)
