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

    def stop(self, signum: int) -> tuple[int, float, list[str]]:
        """Sends ``signum``; returns the exit code, the seconds the process took to end and the rest of stderr."""
        sent = time.monotonic()
        self.proc.send_signal(signum)
        try:
            code = self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            pytest.fail(f"still running 10 s after {signal.Signals(signum).name}")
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
    code, took, rest = running.stop(signal.SIGINT)
    assert code == 130, rest
    assert took < 3.0, f"{took:.1f} s to stop"
    assert rest[-1] == "warpcloth: interrupted (SIGINT) while writing s.usda; existing s.usda left as it was", rest
    assert os.listdir(tmp_path) == ["s.usda"]  # the half-written temporary file is gone
    assert out.read_bytes() == OLD
