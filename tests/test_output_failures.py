"""A write that fails part-way (a file-size limit, as a full disk would) leaves the old output and no stray file.

Each command runs in a real process under ``RLIMIT_FSIZE``, so its output's write fails with EFBIG in the middle,
as it would with ENOSPC on a full disk: the command must exit 2 with one line that names the output and the
system's reason, keep the existing file byte for byte, and leave no temporary file in the folder.
"""

from __future__ import annotations

import os
import resource
import subprocess
import sys

import pytest

COMMANDS = [
    (("simulate", "pinned2", "--frames", "2", "--out"), "old.usda"),
    (("simulate", "pinned2", "--frames", "2", "--out"), "old.usdc"),
    (("render", "pinned2", "--frame", "1", "--size", "320x240", "--out"), "old.png"),
]


def run(folder, *args, limit_bytes=None):
    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, limit_bytes))

    env = dict(os.environ, WARPCLOTH_DEBUG="")
    return subprocess.run([sys.executable, "-m", "warpcloth", *map(str, args)], cwd=folder, env=env,
                          preexec_fn=None if limit_bytes is None else limit, capture_output=True, text=True,
                          timeout=300, check=False)


@pytest.fixture(scope="module")
def compiled(tmp_path_factory):
    """Each command once without a limit: Warp's kernel cache is then written, so that the limited runs below write
    nothing but their output (a cold cache would itself hit the limit). Returns each output's whole size."""
    folder = tmp_path_factory.mktemp("unlimited")
    sizes = {}
    for command, output in COMMANDS:
        proc = run(folder, *command, output)
        assert proc.returncode == 0, proc.stderr
        sizes[output] = (folder / output).stat().st_size
    return sizes


@pytest.mark.parametrize("command, output", COMMANDS)
def test_a_write_cut_short_keeps_the_old_file(compiled, tmp_path, command, output):
    old = b"an earlier output, to be kept whole\n" * 10
    (tmp_path / output).write_bytes(old)
    proc = run(tmp_path, *command, output, limit_bytes=compiled[output] // 2)  # the write fails half-way
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert "Traceback" not in proc.stderr
    assert len(lines) == 1 and lines[0].startswith("warpcloth: error: ") and output in lines[0], proc.stderr
    assert "File too large" in lines[0]
    assert (tmp_path / output).read_bytes() == old
    assert sorted(os.listdir(tmp_path)) == [output]
