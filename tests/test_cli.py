"""The warpcloth command line: help, exit codes, bad input, and no half-written output."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from warpcloth.apps.cli import main

SCENES = Path(__file__).resolve().parent.parent / "scenes"


def entry_point() -> str:
    # The console script installed beside this interpreter (``python -m`` from the repository root would import the
    # source folder warpcloth/, which lacks the kernels that install as warpcloth.kernels).
    script = Path(sys.executable).with_name("warpcloth")
    found = str(script) if script.exists() else shutil.which("warpcloth")
    assert found, "the warpcloth console script is not installed"
    return found


def run_cli(*args, cwd=None):
    # A real process: checks the installed entry point's behaviour, stderr and exit code, with no traceback.
    proc = subprocess.run([entry_point(), *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=300)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def test_help():
    proc = run_cli("--help")
    assert proc.returncode == 0 and "simulate" in proc.stdout
    proc = run_cli("simulate", "--help")
    assert proc.returncode == 0
    for option in ("--out", "--frames", "--device", "--substeps"):
        assert option in proc.stdout


def test_simulate_writes_stage(tmp_path):
    out = tmp_path / "pinned2.usda"
    proc = run_cli("simulate", SCENES / "pinned2.json", "--out", out, "--frames", "3")
    assert proc.returncode == 0, proc.stderr
    assert out.exists() and "wrote" in proc.stdout and "ms per step" in proc.stdout
    from warpcloth.usd import read_trajectory

    back = read_trajectory(out)
    assert back.frames == [0, 1, 2, 3]
    assert back.scene.simulation.simulation_steps == 30


def test_substeps_option_changes_the_scene(tmp_path):
    out = tmp_path / "p.usdc"
    assert main(["simulate", str(SCENES / "pinned2.json"), "--out", str(out), "--frames", "1", "--substeps", "45"]) == 0
    from warpcloth.usd import read_trajectory

    assert read_trajectory(out).scene.simulation.simulation_steps == 45


BAD_CASES = {
    "missing file": (lambda d: None, ["{missing}"], "cannot read scene file"),
    "malformed": (lambda d: "{", None, "malformed JSON"),
    "missing key": (lambda d: d["cloth"].pop("density"), None, "missing key 'cloth.density'"),
    "unknown key": (lambda d: d.update(wind=1), None, "unknown top-level key 'wind'"),
    "wrong type": (lambda d: d["cloth"].update(ks="stiff"), None, "'cloth.ks' expected a finite number"),
    "out of range": (lambda d: d["cloth"].update(damping=150), None, "'cloth.damping'"),
    "zero normal": (lambda d: d.update(plane={"point": [0, 0, 0], "normal": [0, 0, 0], "friction": 0.1}), None,
                    "'plane.normal' must be a non-zero vector"),
    "pin out of range": (lambda d: d["cloth"].update(pinned=[[0, 99]]), None, "is outside the 50 x 50 grid"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_scene_exit_2_no_output(tmp_path, case):
    mutate, scene_arg, expected = BAD_CASES[case]
    path = tmp_path / "scene.json"
    data = json.loads((SCENES / "pinned2.json").read_text())
    result = mutate(data)
    path.write_text(result if isinstance(result, str) else json.dumps(data))
    scene = str(path) if scene_arg is None else str(tmp_path / "missing.json")
    out = tmp_path / "out.usda"
    code = main(["simulate", scene, "--out", str(out), "--frames", "2"])
    assert code == 2
    assert not out.exists()


def test_bad_input_message_on_stderr(tmp_path):
    path = tmp_path / "s.json"
    path.write_text('{"cloth": {"width": 1}}')
    proc = run_cli("simulate", path, "--out", tmp_path / "o.usda")
    assert proc.returncode == 2
    assert f"{path}: missing key 'cloth.height'" in proc.stderr
    assert os.listdir(tmp_path) == ["s.json"]


@pytest.mark.parametrize("args", [["--frames", "-1"], ["--substeps", "0"], ["--frames", "x"]])
def test_bad_arguments_exit_2(tmp_path, args):
    proc = run_cli("simulate", SCENES / "pinned2.json", "--out", tmp_path / "o.usda", *args)
    assert proc.returncode == 2 and "error" in proc.stderr
    assert not (tmp_path / "o.usda").exists()


def test_bad_output_path_exit_2(tmp_path):
    assert main(["simulate", str(SCENES / "pinned2.json"), "--out", str(tmp_path / "o.obj")]) == 2
    assert main(["simulate", str(SCENES / "pinned2.json"), "--out", str(tmp_path / "no" / "o.usda")]) == 2


def test_divergence_exit_3_keeps_previous_output(tmp_path):
    out = tmp_path / "o.usda"
    out.write_text("earlier result")
    proc = run_cli("simulate", SCENES / "pinned2.json", "--out", out, "--substeps", "2", "--frames", "60")
    assert proc.returncode == 3
    assert "diverged" in proc.stderr and "at frame" in proc.stderr and "stability limit" in proc.stderr
    assert out.read_text() == "earlier result"
    assert sorted(os.listdir(tmp_path)) == ["o.usda"]


def test_precision_refusal_exit_2(tmp_path):
    proc = run_cli("simulate", SCENES / "pinned2.json", "--out", tmp_path / "o.usda", "--substeps", "3000",
                   "--frames", "1")
    assert proc.returncode == 2 and "float32 cannot represent" in proc.stderr
