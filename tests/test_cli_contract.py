"""The command line's exit-code contract, for every command.

0 success; 2 bad input or an unusable resource, with one line ``warpcloth: error: ...`` naming the file or option;
3 diverged; 1 a bug, said in one line; 130 interrupted. Never a traceback unless --debug or WARPCLOTH_DEBUG=1.
What can be known before the work (device, output paths, numbers, memory, disk) is refused before it: an existing
output stays byte for byte as it was and no temporary file is left. Most cases run in-process (a real process costs
seconds of Warp start-up); the few that need one run the real command line.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from warpcloth.apps import errors
from warpcloth.apps.cli import main

REPO = Path(__file__).resolve().parent.parent
SCENES = REPO / "scenes"
OLD = b"an existing output that must survive\n"
COMPILED = re.compile(r"compiled \d+ kernel modules? in [0-9.]+ s \(cached for later runs\)")


def cli_env(**extra: str) -> dict[str, str]:
    # This checkout first on the path, so that `python -m warpcloth` runs it from any folder.
    env = {k: v for k, v in os.environ.items() if k not in ("WARPCLOTH_WARP_LOG", errors.DEBUG_ENV)}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    return {**env, **extra}


def run_cli(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "warpcloth", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=cli_env(), timeout=300, check=False)


def files_in(folder: Path) -> dict[str, bytes]:
    """Every file under ``folder`` (names relative to it) with its bytes: a temporary file left behind shows up."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def error_line(stderr: str) -> str:
    """The one line of an error on stderr (a cold kernel cache may add its compilation report): fails otherwise."""
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip() and not COMPILED.fullmatch(line)]
    assert len(lines) == 1, stderr
    return lines[0]


def run_main(capsys, *args) -> tuple[int, str]:
    """``main(args)`` in-process: (exit code, the one line on stderr). argparse's own errors raise SystemExit."""
    try:
        code = main([str(a) for a in args])
    except SystemExit as e:
        code = e.code
    return code, error_line(capsys.readouterr().err)


@pytest.fixture
def work(tmp_path, monkeypatch):
    """A folder holding a scene file, a target, an image and an existing output, as the current folder."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scene.json").write_text((SCENES / "pinned2.json").read_text())
    (tmp_path / "target.usda").write_bytes(OLD)
    (tmp_path / "texture.png").write_bytes(OLD)
    (tmp_path / "out.usda").write_bytes(OLD)
    (tmp_path / "folder").mkdir()
    (tmp_path / "stage.usda").mkdir()  # a folder with an output's name
    return tmp_path


def assert_untouched(folder: Path, before: dict[str, bytes]) -> None:
    assert files_in(folder) == before  # same files, same bytes: nothing written, nothing left behind


# --- numbers refused while parsing ------------------------------------------------------------------------------

ABSURD = [
    (["simulate", "pinned2", "--out", "o.usda", "--frames", "0"], "--frames", "a frame count from 1 to"),
    (["simulate", "pinned2", "--out", "o.usda", "--frames", "-3"], "--frames", "got -3"),
    (["simulate", "pinned2", "--out", "o.usda", "--frames", "10000000"], "--frames", "got 10000000"),
    (["simulate", "pinned2", "--out", "o.usda", "--frames", "many"], "--frames", "got 'many'"),
    (["simulate", "pinned2", "--out", "o.usda", "--tolerance", "-1"], "--tolerance", "> 0"),
    (["simulate", "pinned2", "--out", "o.usda", "--substeps", "0"], "--substeps", "'auto' or a substep count"),
    (["simulate", "pinned2", "--out", "o.usda", "--substeps", "1000000000"], "--substeps", "got '1000000000'"),
    (["fit", "pinned2", "--target", "target.usda", "--max-iterations", "-1"], "--max-iterations", "got -1"),
    (["fit", "pinned2", "--target", "target.usda", "--time-limit", "-5"], "--time-limit", "> 0"),
    (["fit", "pinned2", "--target", "target.usda", "--frames", "0"], "--frames", "from 1 to"),
    (["render", "pinned2", "--out", "o.png", "--frame", "-1"], "--frame", "got -1"),
    (["render", "pinned2", "--out", "o.png", "--samples", "-4"], "--samples", "got -4"),
    (["study", "--frames", "0"], "--frames", "from 1 to"),
    (["bench", "accuracy", "--jobs", "-2"], "--jobs", "got -2"),
    (["bench", "accuracy", "--jobs", "0"], "--jobs", "got 0"),
    (["bench", "accuracy", "--precisions", "float16"], "--precisions", "float16"),
    (["bench", "accuracy", "--rest-time", "-1"], "--rest-time", "> 0"),
]


@pytest.mark.parametrize(("args", "option", "said"), ABSURD, ids=[f"{i}-{a[0][0]}" for i, a in enumerate(ABSURD)])
def test_absurd_numbers_are_refused_while_parsing(work, capsys, args, option, said):
    before = files_in(work)
    code, line = run_main(capsys, *args)
    assert code == 2
    assert line.startswith(f"warpcloth: error: argument {option}") and said in line, line
    assert "--help" in line  # where to read what is accepted
    assert_untouched(work, before)


# --- devices ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", [
    ["simulate", "pinned2", "--out", "out.usda", "--frames", "2"],
    ["render", "pinned2", "--out", "o.png"],
    ["fit", "pinned2", "--target", "target.usda", "--out", "fitted.json"],
    ["study", "--out", "study"],
    ["bench", "accuracy", "--out", "bench"],
], ids=lambda c: c[0])
def test_a_device_that_is_not_here_is_refused_by_every_command(work, capsys, command):
    before = files_in(work)
    code, line = run_main(capsys, *command, "--device", "gpu7")
    assert code == 2
    assert line.startswith("warpcloth: error: --device gpu7: no such Warp device here (available: cpu"), line
    assert_untouched(work, before)


def test_cuda_without_a_gpu_is_refused_before_the_work(work, capsys):
    import warp as wp

    if wp.get_cuda_device_count() > 0:
        pytest.skip("this machine has a CUDA device")
    before = files_in(work)
    code, line = run_main(capsys, "fit", "scene.json", "--target", "target.usda", "--device", "cuda:0")
    assert code == 2 and "--device cuda:0: no CUDA device is available" in line and "--device cpu" in line
    assert_untouched(work, before)


# --- outputs: writable, not a folder, never an input ------------------------------------------------------------

OUTPUTS = [
    # simulate
    (["simulate", "pinned2", "--frames", "2", "--out", "stage.usda"], "--out stage.usda: the output is a folder"),
    (["simulate", "pinned2", "--frames", "2", "--out", "missing/o.usda"], "folder"),
    (["simulate", "pinned2", "--frames", "2", "--out", "o.obj"], "must end in .usda"),
    # render: a PNG, and never one of its inputs (the texture here)
    (["render", "scene.json", "--out", "o.jpg"], "--out o.jpg: the output must be a .png file"),
    (["render", "scene.json", "--out", "texture.png", "--shader", "texture", "--texture", "texture.png"],
     "--out texture.png is --texture"),
    (["render", "scene.json", "--out", "missing/o.png"], "--out missing/o.png"),
    (["render", "scene.json", "--out", "o.png", "--size", "0x10"], "--size must be WIDTHxHEIGHT"),
    (["render", "scene.json", "--out", "o.png", "--size", "100000x100"], "each 1 to 16384"),
    (["render", "scene.json", "--out", "o.png", "--texture", "absent.png"], "--texture absent.png: no such image"),
    # fit: never its target, its scene, or one output twice
    (["fit", "scene.json", "--target", "target.usda", "--out", "target.usda"], "--out target.usda is --target"),
    (["fit", "scene.json", "--target", "target.usda", "--out", "scene.json"], "--out scene.json is the scene"),
    (["fit", "scene.json", "--target", "target.usda", "--out", "a.json", "--report", "a.json"],
     "--report a.json is also --out"),
    (["fit", "scene.json", "--target", "target.usda", "--report", "folder"], "--report folder: the output is a folder"),
    # study and bench write into a folder
    (["study", "--out", "out.usda"], "--out out.usda: a file, not a folder"),
    (["study", "--out", "missing/study"], "parent folder"),
    (["study", "--out", "study", "--sheets", "ks,colour"], "--sheets: unknown sheet colour"),
    (["bench", "accuracy", "--out", "out.usda"], "--out out.usda: a file, not a folder"),
    (["bench", "accuracy", "--out", "bench", "--substeps", "50", "--reference-substeps", "60"],
     "--reference-substeps 60 must be at least twice"),
]


@pytest.mark.parametrize(("args", "said"), OUTPUTS, ids=[f"{i}-{a[0]}" for i, (a, _) in enumerate(OUTPUTS)])
def test_outputs_that_cannot_or_must_not_be_written_are_refused_first(work, capsys, args, said):
    before = files_in(work)
    code, line = run_main(capsys, *args)
    assert code == 2
    assert line.startswith("warpcloth: error: ") and said in line, line
    assert_untouched(work, before)


def test_a_stage_written_over_its_own_scene_is_refused(work, capsys):
    # A scene file may carry any name: simulating it into itself would destroy it.
    (work / "scene.usda").write_text((SCENES / "pinned2.json").read_text())
    before = files_in(work)
    code, line = run_main(capsys, "simulate", "scene.usda", "--frames", "2", "--out", "scene.usda")
    assert code == 2 and "--out scene.usda is the scene" in line, line
    assert_untouched(work, before)


def test_render_never_overwrites_its_input(work, capsys):
    (work / "in.png").write_text((SCENES / "pinned2.json").read_text())  # a scene file named like the output
    before = files_in(work)
    code, line = run_main(capsys, "render", "in.png", "--out", "in.png")
    assert code == 2 and "--out in.png is the input" in line, line
    assert_untouched(work, before)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes into read-only folders")
def test_a_read_only_folder_is_refused(work, capsys):
    locked = work / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        code, line = run_main(capsys, "simulate", "pinned2", "--frames", "2", "--out", locked / "o.usda")
    finally:
        locked.chmod(0o755)
    assert code == 2 and "not writable" in line, line
    assert list(locked.iterdir()) == []


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
@pytest.mark.parametrize("command", [["simulate", "pinned2", "--frames", "2", "--out", "/proc/o.usda"],
                                     ["render", "pinned2", "--frame", "1", "--out", "/proc/o.png"]])
def test_an_output_on_a_virtual_file_system_is_refused_first(work, capsys, command):
    # /proc reports its folders writable to root and no free space: only creating a file there shows the truth.
    code, line = run_main(capsys, *command)
    assert code == 2 and f"{command[-1]}: cannot create a file in the output's folder /proc" in line, line


# --- unreadable inputs ------------------------------------------------------------------------------------------


def test_a_target_that_is_not_a_stage_is_bad_input(work, capsys):
    pytest.importorskip("pxr")
    before = files_in(work)
    code, line = run_main(capsys, "fit", "scene.json", "--target", "target.usda", "--out", "fitted.json")
    assert code == 2 and line.startswith("warpcloth: error: target.usda: cannot"), line
    assert "USD stage" in line, line
    assert_untouched(work, before)


def test_render_of_a_file_that_is_not_a_stage_is_bad_input(work, capsys):
    pytest.importorskip("pxr")
    before = files_in(work)
    code, line = run_main(capsys, "render", "target.usda", "--out", "o.png")
    assert code == 2 and "target.usda" in line and "USD stage" in line, line
    assert_untouched(work, before)


def test_a_missing_or_bad_npy_target_names_the_file(work, capsys):
    (work / "junk.npy").write_bytes(OLD)
    before = files_in(work)
    code, line = run_main(capsys, "fit", "scene.json", "--target", "absent.npy")
    assert code == 2 and line == "warpcloth: error: --target absent.npy: no such file", line
    code, line = run_main(capsys, "fit", "scene.json", "--target", "junk.npy")
    assert code == 2 and line.startswith("warpcloth: error: --target junk.npy: not a NumPy .npy array"), line
    assert_untouched(work, before)


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no named pipes here")
def test_an_output_that_is_a_pipe_is_refused(work, capsys):
    os.mkfifo(work / "pipe.usda")  # the atomic rename would put a regular file in its place
    code, line = run_main(capsys, "simulate", "pinned2", "--frames", "2", "--out", "pipe.usda")
    assert code == 2 and "--out pipe.usda: not a regular file" in line, line
    assert (work / "pipe.usda").is_fifo()


# --- memory and disk, estimated before the work ------------------------------------------------------------------


def test_not_enough_disk_for_the_stage_is_refused_before_simulating(work, capsys, monkeypatch):
    free = 10_000  # bytes: 2 frames of 2500 masses need far more
    monkeypatch.setattr(errors.shutil, "disk_usage", lambda folder: type("Usage", (), {"free": free})())
    before = files_in(work)
    code, line = run_main(capsys, "simulate", "pinned2", "--frames", "2", "--out", "out.usda")
    assert code == 2
    assert line.startswith("warpcloth: error: --out out.usda: the file will take about") and "10.0 kB is free" in line
    assert_untouched(work, before)


def test_not_enough_memory_is_refused_before_simulating(work, capsys, monkeypatch):
    monkeypatch.setattr(errors, "available_memory", lambda: 50_000)
    before = files_in(work)
    code, line = run_main(capsys, "simulate", "pinned2", "--frames", "2", "--out", "out.usda")
    assert code == 2 and "needs about" in line and "of memory and only 50.0 kB is available" in line, line
    assert_untouched(work, before)


def test_the_estimates_fit_a_real_stage(work, capsys):
    # The disk estimate is of the right size: a written .usda is within a factor 2 of it.
    from warpcloth.apps.cli import USD_BYTES_PER_MASS_FRAME

    assert main(["simulate", "pinned2", "--frames", "4", "--out", "small.usda"]) == 0
    estimate = 5 * 2500 * USD_BYTES_PER_MASS_FRAME[".usda"]
    assert 0.5 < (work / "small.usda").stat().st_size / estimate < 2.0


# --- success, bugs, --debug and interrupts in-process ----------------------------------------------------------


def test_success_replaces_the_output_and_leaves_nothing_else(work, capsys):
    before = files_in(work)
    assert main(["simulate", "pinned2", "--frames", "2", "--out", "out.usda"]) == 0
    assert capsys.readouterr().out.startswith("wrote out.usda: 2 frames")
    after = files_in(work)
    assert after.keys() == before.keys() and after["out.usda"] != OLD and after["out.usda"].startswith(b"#usda")


def _raise(exception: BaseException):
    def run(args):
        args.activity.will_write(args.out)
        args.activity.at("simulating", 12, 90)
        raise exception

    return run


def test_a_bug_exits_1_in_one_line_that_says_how_to_see_more(work, capsys, monkeypatch):
    monkeypatch.setattr("warpcloth.apps.cli._run_simulate", _raise(ZeroDivisionError("division by zero")))
    before = files_in(work)
    code, line = run_main(capsys, "simulate", "pinned2", "--out", "out.usda")
    assert code == 1
    assert line == ("warpcloth: internal error (a bug in warpcloth): ZeroDivisionError: division by zero; run again "
                    "with --debug (or WARPCLOTH_DEBUG=1) to see the traceback")
    assert_untouched(work, before)


@pytest.mark.parametrize("how", ["flag", "env"])
def test_debug_shows_the_traceback(work, capsys, monkeypatch, how):
    monkeypatch.setattr("warpcloth.apps.cli._run_simulate", _raise(ZeroDivisionError("division by zero")))
    args = ["simulate", "pinned2", "--out", "out.usda"]
    if how == "flag":
        args.insert(0, "--debug")
    else:
        monkeypatch.setenv(errors.DEBUG_ENV, "1")
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "ZeroDivisionError" in err
    assert err.splitlines()[-1].endswith("the traceback is above")


def test_bad_input_with_debug_shows_the_traceback_and_still_exits_2(work, capsys):
    assert main(["--debug", "simulate", "absent.json", "--out", "o.usda"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" in err and err.splitlines()[-1].startswith("warpcloth: error: absent.json: no such scene")


@pytest.mark.parametrize(("signal_name", "existing"), [("SIGINT", True), ("SIGTERM", False)])
def test_an_interrupt_says_where_it_stopped_and_what_it_did_not_write(work, capsys, monkeypatch, signal_name,
                                                                      existing):
    monkeypatch.setattr("warpcloth.apps.cli._run_simulate", _raise(KeyboardInterrupt(signal_name)))
    out = "out.usda" if existing else "new.usda"
    before = files_in(work)
    code, line = run_main(capsys, "simulate", "pinned2", "--out", out)
    assert code == 130
    said = f"existing {out} left as it was" if existing else f"{out} not written"
    assert line == f"warpcloth: interrupted ({signal_name}) at frame 12 of 90 (simulating); {said}"
    assert_untouched(work, before)


def test_an_interrupt_names_every_output_it_did_not_write(tmp_path):
    for name in ("a.png", "b.png"):
        (tmp_path / name).write_bytes(OLD)
    activity = errors.Activity()
    paths = [str(tmp_path / name) for name in ("a.png", "b.png", "c.png", "d.png")]
    activity.will_write(*paths)
    activity.wrote(paths[1])  # written, then the interrupt came
    activity.at("simulation 1/3: pinned2", 7, 240)
    a, c, d = paths[0], paths[2], paths[3]
    assert activity.interrupted_message("SIGINT") == (
        f"interrupted (SIGINT) at frame 7 of 240 (simulation 1/3: pinned2); {c}, {d} not written; "
        f"existing {a} left as it was")


# --- progress and the cost of a far-beyond-usual run ------------------------------------------------------------


def test_progress_off_a_terminal_is_a_line_every_interval(monkeypatch):
    import io

    monkeypatch.setenv(errors.PROGRESS_ENV, "0")
    stream = io.StringIO()
    progress = errors.Progress("simulating", stream=stream)
    for k in range(1, 5):
        progress(k, 4)
    lines = stream.getvalue().splitlines()
    assert lines[0] == "simulating: frame 1 of 4 (25%)" and len(lines) == 3  # the last frame says nothing more
    assert re.fullmatch(r"simulating: frame 3 of 4 \(75%\), [0-9.]+ frames/s, about \d+ s left", lines[2]), lines
    monkeypatch.setenv(errors.PROGRESS_ENV, "3600")
    quiet = io.StringIO()
    progress = errors.Progress("simulating", stream=quiet)
    for k in range(1, 5):
        progress(k, 4)
    progress.note("writing out.usda ...")  # said only by a run that has said something already
    assert quiet.getvalue() == ""


def test_a_costly_run_says_what_it_will_cost_then_goes_on(work, capsys):
    # 2500 masses x 2000 substeps = 5 million mass-substeps per frame: beyond the usual 4 million.
    args = ["simulate", "pinned2", "--frames", "2", "--substeps", "2000", "--precision", "float64", "--out", "c.usda"]
    assert main(args) == 0
    lines = [x for x in capsys.readouterr().err.splitlines() if not COMPILED.fullmatch(x)]
    assert len(lines) == 2, lines
    # Said before the first frame, which can itself take minutes, then with the estimate after the second.
    assert lines[0] == ("warpcloth: note: a costly run (2500 masses x 2000 substeps per frame): setting up 2500 "
                        "masses and timing the first frames to estimate the rest")
    assert lines[1].startswith("warpcloth: note: a costly run (2500 masses x 2000 substeps per frame): 2 frames")
    assert re.search(r"a frame takes [0-9.]+ s, so all 2 take about \d+ s$", lines[1]), lines[1]
    assert (work / "c.usda").exists()


def test_a_usual_run_says_nothing_about_its_cost(work, capsys):
    assert main(["simulate", "pinned2", "--frames", "2", "--out", "usual.usda"]) == 0
    assert [x for x in capsys.readouterr().err.splitlines() if not COMPILED.fullmatch(x)] == []


# --- the real command line -------------------------------------------------------------------------------------


def test_the_real_command_line_keeps_the_contract(work):
    # One process for the cases that only a process shows: the exit status itself and a clean stderr.
    before = files_in(work)
    proc = run_cli("fit", "scene.json", "--target", "target.usda", "--out", "target.usda", cwd=work)
    assert proc.returncode == 2, proc.stderr
    assert error_line(proc.stderr) == ("warpcloth: error: --out target.usda is --target, an input of this command: "
                                       "refusing to overwrite it; write to another file")
    assert_untouched(work, before)


def test_a_bug_in_a_real_process_is_one_line(work):
    script = ("import sys, warpcloth.apps.cli as cli\n"
              "def broken(args):\n    raise KeyError('frames')\n"
              "cli._run_simulate = broken\n"
              "sys.exit(cli.main(['simulate', 'pinned2', '--out', 'o.usda']))\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=work, env=cli_env(),
                          timeout=300, check=False)
    assert proc.returncode == 1
    assert error_line(proc.stderr).startswith("warpcloth: internal error (a bug in warpcloth): KeyError: 'frames'")
    assert json.loads((work / "scene.json").read_text())["cloth"]  # inputs untouched too
