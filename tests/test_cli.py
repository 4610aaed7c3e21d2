"""The warpcloth command line: help, exit codes, bad input, no half-written output, and what it prints."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from warpcloth.apps.cli import main

SCENES = Path(__file__).resolve().parent.parent / "scenes"


REPO = SCENES.parent


def cli_env(**extra: str) -> dict[str, str]:
    # The source tree first on the path, so that `python -m warpcloth` runs this checkout from any folder (an
    # installed copy in the venv may be older); the source tree mounts kernels/, shaders/ and scenes/ itself.
    env = {k: v for k, v in os.environ.items() if k != "WARPCLOTH_WARP_LOG"}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return {**env, **extra}


def run_python(*args, cwd=None, env=None) -> subprocess.CompletedProcess:
    # A real process (a cold kernel cache compiles for a minute or so): its stdout, stderr and exit code.
    return subprocess.run([sys.executable, *map(str, args)], capture_output=True, text=True, cwd=cwd,
                          env=env or cli_env(), timeout=600, check=False)


def run_cli(*args, cwd=None, env=None):
    # The command line as a user runs it: checks its behaviour, stderr and exit code, with no traceback.
    proc = run_python("-m", "warpcloth", *args, cwd=cwd, env=env)
    assert "Traceback" not in proc.stderr, proc.stderr
    return proc


def other_lines(stderr: str) -> list[str]:
    """The lines of stderr other than the report of a kernel compilation (which only a cold cache prints)."""
    return [line for line in stderr.splitlines() if not COMPILED.fullmatch(line)]


COMPILED = re.compile(r"compiled \d+ kernel modules? in [0-9.]+ s \(cached for later runs\)")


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
    assert out.exists() and "wrote" in proc.stdout and "ms per step after the first frame" in proc.stdout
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
    "missing file": (lambda d: None, ["{missing}"], "no such scene file"),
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
def test_bad_scene_exit_2_no_output(tmp_path, case, capsys):
    mutate, scene_arg, expected = BAD_CASES[case]
    path = tmp_path / "scene.json"
    data = json.loads((SCENES / "pinned2.json").read_text())
    result = mutate(data)
    path.write_text(result if isinstance(result, str) else json.dumps(data))
    scene = str(path) if scene_arg is None else str(tmp_path / "missing.json")
    out = tmp_path / "out.usda"
    code = main(["simulate", scene, "--out", str(out), "--frames", "2"])
    assert code == 2
    assert expected in capsys.readouterr().err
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


# --- the front door: shipped scenes by name, nothing from Warp, compilation and --substeps auto said once ------


def test_shipped_scene_by_name_from_any_folder(tmp_path):
    proc = run_cli("simulate", "pinned2", "--frames", "2", "--out", "p.usda", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "p.usda").exists()
    # No Warp banner, module-load line or missing-CUDA-driver warning: the one line is ours.
    assert proc.stdout.splitlines() == [proc.stdout.strip()] and proc.stdout.startswith("wrote p.usda: 2 frames")
    assert other_lines(proc.stderr) == [], proc.stderr


def test_file_in_the_current_folder_wins_over_a_shipped_name(tmp_path, monkeypatch):
    data = json.loads((SCENES / "pinned2.json").read_text())
    (tmp_path / "sphere").write_text(json.dumps(data))  # a pinned cloth, no sphere
    monkeypatch.chdir(tmp_path)
    assert main(["simulate", "sphere", "--frames", "1", "--out", "s.usda"]) == 0
    from warpcloth.usd import read_trajectory

    assert read_trajectory(tmp_path / "s.usda").scene.sphere is None


def test_unknown_scene_name_lists_the_shipped_ones(tmp_path):
    proc = run_cli("simulate", "sphre", "--out", "o.usda", cwd=tmp_path)
    assert proc.returncode == 2
    assert "sphre: no such scene file" in proc.stderr and "did you mean 'sphere'?" in proc.stderr
    for name in ("pinned2", "pinned4", "plane", "selfCollision", "sphere"):
        assert name in proc.stderr
    assert os.listdir(tmp_path) == []


def test_fit_takes_a_shipped_scene_by_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    # The scene is loaded (by name) before the target: a missing target is then the error.
    proc = run_cli("fit", "pinned2", "--target", "absent.usda", cwd=tmp_path)
    assert proc.returncode == 2 and "absent.usda" in proc.stderr and "pinned2" not in proc.stderr


def _cuda_devices() -> int:
    import warp as wp

    return wp.get_cuda_device_count()


@pytest.mark.skipif(_cuda_devices() > 0, reason="this machine has a CUDA device")
def test_cuda_device_without_gpu_is_a_clear_error(tmp_path):
    proc = run_cli("simulate", "pinned2", "--frames", "2", "--out", tmp_path / "o.usda", "--device", "cuda:0")
    assert proc.returncode == 2
    assert proc.stderr.strip() == ("warpcloth: error: --device cuda:0: no CUDA device is available on this machine "
                                   "(Warp could not load the NVIDIA CUDA driver); use --device cpu")
    assert not (tmp_path / "o.usda").exists()


def test_unknown_device_exit_2(tmp_path):
    proc = run_cli("simulate", "pinned2", "--out", tmp_path / "o.usda", "--device", "cuda:99")
    assert proc.returncode == 2 and "--device cuda:99: no" in proc.stderr
    assert main(["fit", "pinned2", "--target", str(tmp_path / "t.usda"), "--device", "tpu"]) == 2


QUIET_SCRIPT = ("import warpcloth; s = warpcloth.load_scene('pinned2'); sim = warpcloth.Simulator(s); "
                "sim.rollout(1)")


def test_the_api_prints_nothing(tmp_path):
    proc = run_python("-c", QUIET_SCRIPT, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (proc.stdout, proc.stderr) == ("", "")


def test_warp_log_on_request(tmp_path):
    proc = run_python("-c", "import warpcloth, warp; warp.init()", cwd=tmp_path, env=cli_env(WARPCLOTH_WARP_LOG="1"))
    assert proc.returncode == 0, proc.stderr
    assert "Warp " in proc.stdout and "initialized" in proc.stdout  # Warp's own banner, as without warpcloth


COMPILE_TWICE = """
import warp as wp
import warpcloth
from warpcloth.apps.cli import KernelCompilation

@wp.kernel
def double(x: wp.array(dtype=float)):
    i = wp.tid()
    x[i] = 2.0 * x[i]

for _ in range(2):
    with KernelCompilation() as compilation:
        wp.launch(double, 4, inputs=[wp.zeros(4, dtype=float)])
    print(compilation.modules)
"""


def test_kernel_compilation_is_reported_once_then_cached(tmp_path):
    # A kernel cache of its own, so that the first process compiles and the second loads from it.
    env = cli_env(WARP_CACHE_PATH=str(tmp_path / "cache"))
    script = tmp_path / "compile_twice.py"  # Warp reads a kernel's source from its file
    script.write_text(COMPILE_TWICE)
    runs = [run_python(script, cwd=tmp_path, env=env) for _ in range(2)]
    for proc in runs:
        assert proc.returncode == 0, proc.stderr
    assert runs[0].stdout.split() == ["1", "0"] and COMPILED.fullmatch(runs[0].stderr.strip()), runs[0].stderr
    assert runs[1].stdout.split() == ["0", "0"] and runs[1].stderr == ""


@pytest.mark.slow
def test_first_run_says_it_compiles_later_runs_do_not(tmp_path):
    env = cli_env(WARP_CACHE_PATH=str(tmp_path / "cache"))  # cold: every kernel of the scene compiles
    first = run_cli("simulate", "pinned2", "--frames", "2", "--out", "a.usda", cwd=tmp_path, env=env)
    again = run_cli("simulate", "pinned2", "--frames", "2", "--out", "a.usda", cwd=tmp_path, env=env)
    assert first.returncode == 0 and again.returncode == 0, first.stderr + again.stderr
    assert COMPILED.fullmatch(first.stderr.strip()), first.stderr
    assert again.stderr == ""
    assert "ms per step after the first frame" in first.stdout


def test_one_frame_reports_no_ms_per_step(tmp_path):
    proc = run_cli("simulate", "pinned2", "--frames", "1", "--out", "a.usda", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "wrote a.usda: 1 frame of 2500 masses" in proc.stdout and "ms per step" not in proc.stdout


def test_substeps_auto_says_what_it_tries(tmp_path):
    proc = run_cli("simulate", "pinned2", "--frames", "2", "--out", "a.usda", "--substeps", "auto", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    lines = other_lines(proc.stderr)
    assert lines[0].startswith("choosing substeps: pilot runs of the first")
    assert any(re.match(r"choosing substeps: \d+ against \d+ substeps: error at \d+ about \S+ <= 0.01$", x)
               for x in lines), lines
    chosen = re.fullmatch(r"--substeps auto: (\d+) substeps per frame keep the error under 0.01", lines[-1])
    assert chosen, lines
    from warpcloth.usd import read_trajectory

    assert read_trajectory(tmp_path / "a.usda").scene.simulation.simulation_steps == int(chosen.group(1))
