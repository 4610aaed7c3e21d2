"""Ctrl-C and SIGTERM on a real ``warpcloth simulate``: exit 130 within seconds, one line saying where it stopped,
an existing output byte for byte as it was and no temporary file, whether the signal comes while simulating or
while the stage is being written."""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(os.name != "posix", reason="POSIX signals")

REPO = Path(__file__).resolve().parent.parent
OLD = b"an existing stage that must survive\n"
COMPILED = re.compile(r"compiled \d+ kernel modules? in [0-9.]+ s \(cached for later runs\)")
FRAMES = 20_000  # minutes of simulation: the signal always comes first


class Running:
    """``python -m warpcloth ARGS`` started in ``cwd``, its stderr read line by line as it comes."""

    def __init__(self, cwd: Path, *args: str, progress_seconds: str = "0.2"):
        env = {k: v for k, v in os.environ.items() if k not in ("WARPCLOTH_WARP_LOG", "WARPCLOTH_DEBUG")}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
        env["WARPCLOTH_PROGRESS_SECONDS"] = progress_seconds  # progress lines come often: the test waits less
        self.proc = subprocess.Popen([sys.executable, "-m", "warpcloth", *args], cwd=cwd, env=env,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.put(line.rstrip("\n"))
        self.lines.put(None)

    def wait_for(self, pattern: str, timeout: float = 120.0) -> str:
        """The first stderr line matching ``pattern``; fails if the process ends or the time runs out first."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                self.proc.kill()
                pytest.fail(f"no line matching {pattern!r} within {timeout} s; stderr so far: {self.seen}")
            if line is None:
                pytest.fail(f"the process ended (exit {self.proc.wait()}) before {pattern!r}: {self.seen}")
            self.seen.append(line)
            if re.search(pattern, line):
                return line

    def stop(self, signum: int, within: float = 10.0) -> tuple[int, float, list[str]]:
        """Sends ``signum``; returns the exit code, the seconds the process took to end and the rest of stderr."""
        sent = time.monotonic()
        self.proc.send_signal(signum)
        try:
            code = self.proc.wait(timeout=within)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            pytest.fail(f"still running {within:g} s after {signal.Signals(signum).name}")
        took = time.monotonic() - sent
        rest = []
        while (line := self.lines.get(timeout=5)) is not None:
            rest.append(line)
        return code, took, [x for x in rest if not COMPILED.fullmatch(x)]


@pytest.mark.parametrize(("signum", "existing"), [(signal.SIGINT, True), (signal.SIGTERM, False)],
                         ids=["SIGINT-existing-output", "SIGTERM-new-output"])
def test_a_signal_while_simulating_exits_130_and_writes_nothing(tmp_path, signum, existing):
    out = tmp_path / "s.usda"
    if existing:
        out.write_bytes(OLD)
    running = Running(tmp_path, "simulate", "pinned2", "--frames", str(FRAMES), "--out", "s.usda")
    first = running.wait_for(r"^simulating: frame \d+ of 20000")  # progress although stderr is a pipe
    assert re.fullmatch(r"simulating: frame \d+ of 20000 \(\d+%\)(, [0-9.]+ frames/s, about .+ left)?", first)
    code, took, rest = running.stop(signum)
    name = signal.Signals(signum).name
    assert code == 130, rest
    assert took < 3.0, f"{took:.1f} s to stop"
    assert not any("Traceback" in line for line in rest), rest
    said = "existing s.usda left as it was" if existing else "s.usda not written"
    expected = rf"warpcloth: interrupted \({name}\) at frame \d+ of 20000 \(simulating\); {said}"
    assert re.fullmatch(expected, rest[-1]), rest
    assert sorted(os.listdir(tmp_path)) == (["s.usda"] if existing else [])  # no temporary file
    if existing:
        assert out.read_bytes() == OLD


def test_a_signal_while_writing_leaves_the_old_stage(tmp_path):
    # The stage is long to write (text, hundreds of frames), and the run says when it starts writing: a signal
    # sent then lands in the middle of the write.
    out = tmp_path / "s.usda"
    out.write_bytes(OLD)
    running = Running(tmp_path, "simulate", "pinned2", "--frames", "300", "--out", "s.usda", progress_seconds="0")
    running.wait_for(r"^writing s\.usda \.\.\.$")
    # usd-core's save of the layer is one C++ call that holds the GIL: a signal that lands during it is answered
    # when it returns, which for this stage is seconds on a busy machine (the suite runs two workers at once).
    # What must hold is the outcome, not the time.
    code, took, rest = running.stop(signal.SIGINT, within=120.0)
    assert code == 130, rest
    assert took < 60.0, f"{took:.1f} s to stop"
    assert rest[-1] == "warpcloth: interrupted (SIGINT) while writing s.usda; existing s.usda left as it was", rest
    assert os.listdir(tmp_path) == ["s.usda"]  # the half-written temporary file is gone
    assert out.read_bytes() == OLD


# A command inside one long C call (a Warp kernel that spins for a minute on the CPU, as one substep of a huge
# cloth would) while it writes an output: Python hears a signal only between bytecodes, so the main thread must
# answer while the work waits in the call, remove the temporary file and end.
STUCK = """
import sys
import warp as wp
from warpcloth.apps.errors import Activity, run_command
from warpcloth.atomic import atomic_output

@wp.kernel
def spin(n: int, out: wp.array(dtype=float)):
    s = float(0.0)
    for i in range(n):
        for j in range(n):
            s = s + wp.sin(float(i + j))
    out[0] = s

def command():
    out = wp.zeros(1, dtype=float, device="cpu")
    wp.launch(spin, 1, inputs=[1, out], device="cpu")  # compiled here, before the write starts
    with atomic_output(sys.argv[1]) as tmp:
        open(tmp, "w").write("half a stage")
        print("writing", flush=True, file=sys.stderr)
        wp.launch(spin, 1, inputs=[200_000, out], device="cpu")
    return 0

activity = Activity()
activity.will_write(sys.argv[1])
sys.exit(run_command(command, activity))
"""


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_a_long_call_is_answered_within_the_grace(tmp_path, signum):
    (tmp_path / "s.usda").write_bytes(OLD)
    script = tmp_path.parent / f"{tmp_path.name}-stuck.py"  # a file: Warp reads a kernel's source from it
    script.write_text(STUCK)
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p))
    proc = subprocess.Popen([sys.executable, str(script), "s.usda"], cwd=tmp_path, env=env, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stderr.readline().strip() == "writing"
    time.sleep(0.5)  # well inside the call
    start = time.monotonic()
    proc.send_signal(signum)
    err = proc.stderr.read()
    code, elapsed = proc.wait(timeout=120), time.monotonic() - start
    assert code == 130, err
    assert elapsed < 3.0  # the grace of one second, then the process ends without waiting for the call
    assert "Traceback" not in err
    assert err.strip() == f"warpcloth: interrupted ({signal.Signals(signum).name}); existing s.usda left as it was"
    assert (tmp_path / "s.usda").read_bytes() == OLD
    assert sorted(os.listdir(tmp_path)) == ["s.usda"]
