"""How every ``warpcloth`` command ends: its exit code, one line on stderr, and never a traceback unless asked.

Exit codes: 0 success; 1 an unexpected exception (a bug: one line says so and how to see the traceback); 2 bad
input or an unusable resource (a scene, an option, a device, an output that cannot be written, not enough memory or
disk); 3 the simulation diverged; 130 interrupted (SIGINT or SIGTERM). ``--debug`` or ``WARPCLOTH_DEBUG=1`` prints
the traceback of any error as well. Outputs are written whole or not at all (:mod:`warpcloth.atomic`), so an error
or an interrupt at any moment leaves an existing output as it was and no temporary file behind.

The module also holds what every command shares to get there: argument types that refuse absurd numbers while
argparse parses, checks of the output paths and of the memory and disk a run needs, and the progress lines.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import math
import os
import shutil
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator

__all__ = [
    "DEBUG_ENV",
    "EXIT_BAD_INPUT",
    "EXIT_BUG",
    "EXIT_DIVERGED",
    "EXIT_INTERRUPTED",
    "EXIT_OK",
    "MAX_FRAMES",
    "PROGRESS_ENV",
    "Activity",
    "BadInput",
    "Progress",
    "check_disk",
    "check_memory",
    "check_out_folder",
    "check_outputs",
    "debug_requested",
    "fail",
    "integer",
    "interrupts_raise",
    "number",
    "run_command",
]

EXIT_OK = 0
EXIT_BUG = 1
EXIT_BAD_INPUT = 2
EXIT_DIVERGED = 3
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report a process ended by Ctrl-C
DEBUG_ENV = "WARPCLOTH_DEBUG"
PROGRESS_ENV = "WARPCLOTH_PROGRESS_SECONDS"  # seconds between progress lines when stderr is not a terminal
PROGRESS_SECONDS = 5.0

# More frames than anyone means: 1e6 frames are over 3 hours of simulated time at 90 fps. A larger count is a typo
# (or a unit mix-up), and refusing it while parsing is kinder than an allocation failing minutes later.
MAX_FRAMES = 1_000_000


class BadInput(Exception):
    """A command's input is wrong or a resource it needs is unusable; :func:`run_command` prints it and exits 2."""


# --- arguments -------------------------------------------------------------------------------------------------


def integer(minimum: int, maximum: int | None = None, what: str = "an integer") -> Callable[[str], int]:
    """An argparse ``type`` accepting integers in ``[minimum, maximum]``; anything else is a one-line parse error."""

    def parse(text: str) -> int:
        bounds = f">= {minimum}" if maximum is None else f"from {minimum} to {maximum}"
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} {bounds}, got {text!r}") from None
        if value < minimum or (maximum is not None and value > maximum):
            raise argparse.ArgumentTypeError(f"expected {what} {bounds}, got {value}")
        return value

    parse.__name__ = "integer"  # argparse names the type in some of its own messages
    return parse


def number(minimum: float = 0.0, strict: bool = False, what: str = "a number") -> Callable[[str], float]:
    """An argparse ``type`` accepting finite numbers ``>= minimum`` (``> minimum`` if ``strict``)."""

    def parse(text: str) -> float:
        bounds = f"> {minimum:g}" if strict else f">= {minimum:g}"
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} {bounds}, got {text!r}") from None
        if not math.isfinite(value) or value < minimum or (strict and value == minimum):
            raise argparse.ArgumentTypeError(f"expected {what} {bounds}, got {text}")
        return value

    parse.__name__ = "number"
    return parse


# --- outputs, memory and disk, checked before the work ---------------------------------------------------------


def _same_file(a: str, b: str) -> bool:
    if os.path.exists(a) and os.path.exists(b):
        return os.path.samefile(a, b)  # also through links and differently spelt paths
    return os.path.realpath(a) == os.path.realpath(b)


def check_outputs(outputs: dict[str, str | os.PathLike | None], inputs: dict[str, str | os.PathLike | None]) -> None:
    """Refuses, before any work, outputs that cannot be written or that would overwrite an input or each other.

    Args:
        outputs: option (``"--out"``) -> path; None entries are skipped.
        inputs: what the command reads (``"the scene"``, ``"--target"``) -> path; None entries are skipped.

    Raises:
        BadInput: a folder, a missing or read-only folder, a read-only file, an input, or one file twice.
    """
    from ..atomic import check_writable

    seen: dict[str, str] = {}
    for option, path in outputs.items():
        if path is None:
            continue
        path = os.fspath(path)
        if os.path.exists(path) and not os.path.isdir(path) and not os.path.isfile(path):
            # A device or a pipe: the atomic rename would replace it with a regular file.
            raise BadInput(f"{option} {path}: not a regular file (a device or a pipe); "
                           "give a file in a writable folder")
        try:
            check_writable(path, what="output")
        except OSError as e:
            raise BadInput(f"{option} {e}; give a file in a writable folder") from None
        for what, source in inputs.items():
            if source is not None and _same_file(path, os.fspath(source)):
                raise BadInput(f"{option} {path} is {what}, an input of this command: refusing to overwrite it; "
                               "write to another file")
        for other, other_path in seen.items():
            if _same_file(path, other_path):
                raise BadInput(f"{option} {path} is also {other}: give each output its own file")
        seen[option] = path


def format_size(n: float) -> str:
    for unit in ("bytes", "kB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def available_memory() -> int | None:
    """Bytes of memory a new allocation can use without swapping (Linux's MemAvailable), or None if unknown."""
    with contextlib.suppress(OSError, ValueError), open("/proc/meminfo", encoding="ascii") as f:
        for line in f:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    with contextlib.suppress(ValueError, OSError, AttributeError):
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return None


def check_memory(needed: float, what: str) -> None:
    """Raises BadInput when ``needed`` bytes (the estimate of ``what``) exceed the memory available now."""
    free = available_memory()
    if free is not None and needed > free:
        raise BadInput(f"{what} needs about {format_size(needed)} of memory and only {format_size(free)} is available; "
                       "use fewer frames or a smaller cloth")


def check_disk(path: str | os.PathLike, needed: float, option: str) -> None:
    """Raises BadInput when the folder of ``path`` has less free space than the ``needed`` bytes of its file."""
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    free = shutil.disk_usage(folder).free
    if needed > free:
        raise BadInput(f"{option} {os.fspath(path)}: the file will take about {format_size(needed)} and only "
                       f"{format_size(free)} is free in {folder}; use fewer frames, a binary .usdc stage or "
                       "another disk")


# --- progress and where an interrupt stopped -------------------------------------------------------------------


class Activity:
    """What a running command is doing, so that an interrupt can say where it stopped and what it did not write.

    Attributes:
        stage: what is running ("simulating", "writing s.usda", ...), or None before the work starts.
        done: frames (or steps) of ``stage`` done so far, or None where it does not count.
        total: frames (or steps) ``stage`` will do, or None if not known.
        unit: what ``done`` counts ("frame", "step").
        outputs: files the command will write and has not written yet, each with whether it existed before.
    """

    def __init__(self) -> None:
        self.stage: str | None = None
        self.done: int | None = None
        self.total: int | None = None
        self.unit = "frame"
        self.outputs: dict[str, bool] = {}
        self._started = time.time()

    def at(self, stage: str, done: int | None = None, total: int | None = None, unit: str = "frame") -> None:
        """Records progress: ``done`` of ``total`` ``unit``s of ``stage``."""
        self.stage, self.done, self.total, self.unit = stage, done, total, unit

    def will_write(self, *paths: str | os.PathLike | None) -> None:
        """Records outputs the command is going to write (None entries are skipped)."""
        for p in paths:
            if p is not None:
                self.outputs[os.fspath(p)] = os.path.exists(p)

    def wrote(self, path: str | os.PathLike) -> None:
        """Records that ``path`` has been written."""
        self.outputs.pop(os.fspath(path), None)

    def interrupted_message(self, signal_name: str = "") -> str:
        """``interrupted (SIGTERM) at frame 37 of 500 (simulating); out.usda not written``."""
        how = f" ({signal_name})" if signal_name else ""
        where = ""
        if self.stage is not None and self.done is not None:
            of = f" of {self.total}" if self.total is not None else ""
            where = f" at {self.unit} {self.done}{of} ({self.stage})"
        elif self.stage is not None:
            where = f" while {self.stage}"
        # A signal that came after the final rename but before wrote() was called: that file is complete.
        unwritten = [(p, existed) for p, existed in self.outputs.items() if not _modified_since(p, self._started)]
        new = [p for p, existed in unwritten if not existed]
        kept = [p for p, existed in unwritten if existed]
        said = [f"interrupted{how}{where}"]
        if new:
            said.append(f"{', '.join(new)} not written")
        if kept:
            said.append(f"existing {', '.join(kept)} left as {'it was' if len(kept) == 1 else 'they were'}")
        return "; ".join(said)


def _modified_since(path: str, since: float) -> bool:
    try:
        return os.stat(path).st_mtime >= since
    except OSError:
        return False


def progress_seconds() -> float:
    """Seconds between progress lines on a non-terminal stderr (``WARPCLOTH_PROGRESS_SECONDS``, default 5)."""
    try:
        value = float(os.environ.get(PROGRESS_ENV, PROGRESS_SECONDS))
    except ValueError:
        return PROGRESS_SECONDS
    return value if value >= 0 else PROGRESS_SECONDS


class Progress:
    """A ``(done, total)`` progress callback for frames of one stage of a command.

    On a terminal it draws a bar in place. Elsewhere (a log file, a pipe, CI) it prints a line every few seconds,
    so that a long run is never silent and a short one prints nothing. Either way it keeps ``activity`` up to date
    for the message of an interrupt. The rate counts from the first call on, so that the first frame's kernel
    compilation does not drag it down.
    """

    def __init__(self, label: str, activity: Activity | None = None, stream=None, unit: str = "frame"):
        self.label, self.activity, self.unit = label, activity, unit
        self.stream = stream or sys.stderr
        self.tty = _isatty(self.stream)
        self.interval = progress_seconds()
        self.printed = False  # whether a line has been printed: long runs say what comes next too
        self._first: tuple[int, float] | None = None
        self._last_line = time.perf_counter()

    def __call__(self, done: int, total: int) -> None:
        now = time.perf_counter()
        if self.activity is not None:
            self.activity.at(self.label, done, total, self.unit)
        self._first = self._first or (done, now)
        rate = (done - self._first[0]) / max(now - self._first[1], 1e-9) if done > self._first[0] else None
        if self.tty:
            self._bar(done, total, rate)
        elif now - self._last_line >= self.interval and done < total:
            self._line(done, total, rate)
            self._last_line = now

    def note(self, line: str) -> None:
        """Says ``line`` (what comes next, e.g. writing a large file) if this run has already said something."""
        if self.printed:
            self.stream.write(f"{line}\n")
            self.stream.flush()

    def _bar(self, done: int, total: int, rate: float | None) -> None:
        width = 30
        filled = int(width * done / max(total, 1))
        speed = f", {rate:.1f} {self.unit}s/s" if rate is not None else ""
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {done}/{total} {self.unit}s{speed}")
        if done == total:
            self.stream.write("\n")
        self.stream.flush()
        self.printed = True

    def _line(self, done: int, total: int, rate: float | None) -> None:
        left = ""
        if rate:
            left = f", {rate:.1f} {self.unit}s/s, about {format_duration((total - done) / rate)} left"
        self.stream.write(f"{self.label}: {self.unit} {done} of {total} ({100 * done / max(total, 1):.0f}%){left}\n")
        self.stream.flush()
        self.printed = True


def _isatty(stream) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # a closed or unusual stream: treat it as a file
        return False


def format_duration(seconds: float) -> str:
    if seconds < 90:
        return f"{seconds:.0f} s"
    if seconds < 5400:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


# --- running a command -----------------------------------------------------------------------------------------


def debug_requested(argv: list[str]) -> tuple[bool, list[str]]:
    """Whether ``--debug`` (anywhere before a ``--``) or ``WARPCLOTH_DEBUG=1`` asks for tracebacks, and ``argv``
    without ``--debug``."""
    end = argv.index("--") if "--" in argv else len(argv)
    flag = "--debug" in argv[:end]
    rest = [a for i, a in enumerate(argv) if not (a == "--debug" and i < end)]
    return flag or os.environ.get(DEBUG_ENV, "") not in ("", "0"), rest


@contextlib.contextmanager
def interrupts_raise() -> Iterator[None]:
    """A block in which SIGINT and SIGTERM raise ``KeyboardInterrupt`` once, so that one path cleans up after both.

    The exception's argument is the signal's name. A second signal while that exception unwinds (removing a
    temporary file, say) is ignored, so that the clean-up finishes; a signal that the parent process set to be
    ignored (``nohup``, a background job) stays ignored.
    """
    received = False

    def handler(signum, frame):
        nonlocal received
        if received:
            return
        received = True
        raise KeyboardInterrupt(signal.Signals(signum).name)

    previous = {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(ValueError, OSError):  # not the main thread, or no such signal here
            if signal.getsignal(signum) is not signal.SIG_IGN:
                previous[signum] = signal.signal(signum, handler)
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def one_line(text: str) -> str:
    """``text`` on one line: line breaks become spaces."""
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def error_message(e: BaseException) -> str:
    """The user-facing sentence of an error of bad input or of an unusable resource."""
    if isinstance(e, MemoryError):
        return f"not enough memory for this run ({e or 'the allocation failed'}); use fewer frames or masses"
    if isinstance(e, ModuleNotFoundError) and e.name:
        return f"this command needs the Python package {e.name!r}, which is not installed here"
    if isinstance(e, OSError) and e.strerror and e.filename is not None:  # "[Errno 13] ..." said plainly
        return f"{os.fspath(e.filename)}: {e.strerror}"
    return one_line(str(e)) or type(e).__name__


def say(line: str) -> None:
    """Prints ``warpcloth: line`` on stderr, after whatever stdout holds, so that the two stay in order."""
    with contextlib.suppress(OSError, ValueError):
        sys.stdout.flush()
    print(f"warpcloth: {line}", file=sys.stderr, flush=True)


def fail(message: str) -> int:
    """Prints ``warpcloth: error: message`` and returns exit code 2: for commands run without :func:`run_command`."""
    say(f"error: {one_line(message)}")
    return EXIT_BAD_INPUT


# How long an interrupted command may take to unwind (remove its temporary files) once its current C call returns.
STOP_GRACE_S = 1.0


class _StuckInterrupt(KeyboardInterrupt):
    """An interrupt whose command did not unwind within :data:`STOP_GRACE_S`: it is inside one long C call."""

    def __init__(self, signal_name: str) -> None:
        super().__init__(signal_name)
        self.signal_name = signal_name


def _in_worker(command: Callable[[], int]) -> int:
    """Runs ``command`` in a worker thread while this (the main) thread waits for it.

    Python runs signal handlers in the main thread between bytecodes only, and one Warp launch on a large cloth
    (a substep of a 1000 x 1000 cloth with self-collision) is a single C call of many seconds: work in the main
    thread would hear Ctrl-C only when that call returns. Waiting here instead, the main thread hears it at once,
    raises ``KeyboardInterrupt`` in the worker (where it lands as soon as the worker is back in Python, so that the
    work unwinds as it would in the main thread), and gives it :data:`STOP_GRACE_S` to do so.
    """
    outcome: dict[str, object] = {}
    # An event, not Thread.join: a join that an interrupt breaks can leave is_alive() False (CPython 3.11).
    done = threading.Event()

    def work() -> None:
        try:
            outcome["value"] = command()
        except BaseException as e:  # noqa: BLE001  handed to the main thread, which reports it
            outcome["error"] = e
        finally:
            done.set()

    worker = threading.Thread(target=work, name="warpcloth-command", daemon=True)
    worker.start()
    try:
        while not done.wait(0.1):
            pass
    except KeyboardInterrupt as e:
        signal_name = e.args[0] if e.args else "SIGINT"
        ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(worker.ident),
                                                   ctypes.py_object(KeyboardInterrupt))
        if not done.wait(STOP_GRACE_S):
            raise _StuckInterrupt(signal_name) from None
        raise
    if "error" in outcome:
        raise outcome["error"]
    return outcome["value"]


def run_command(command: Callable[[], int], activity: Activity, debug: bool = False) -> int:
    """Runs ``command`` with SIGINT and SIGTERM raising ``KeyboardInterrupt`` and maps its outcome to an exit code.

    Bad input (``BadInput``, ``SceneError``, ``PrecisionError`` and other ``ValueError``), an unusable resource
    (``OSError``, ``MemoryError``, a package that is not installed): 2. ``DivergenceError``: 3. An interrupt: 130.
    Anything else is a bug: 1. Each prints one line on stderr; with ``debug`` the traceback comes first.
    ``SystemExit`` (argparse's own errors and ``--help``) passes through.
    """
    from ..stability import DivergenceError

    def report(line: str, code: int) -> int:
        if debug:
            traceback.print_exc()
        say(line)
        return code

    try:
        with interrupts_raise():
            return _in_worker(command)
    except _StuckInterrupt as e:
        # The work is still inside one long C call: say where it stopped, remove what it was writing, and end
        # the process now, before Python's exit handlers (Warp's among them) run beside that call.
        from ..atomic import remove_unfinished

        remove_unfinished()
        report(activity.interrupted_message(e.signal_name), EXIT_INTERRUPTED)
        os._exit(EXIT_INTERRUPTED)
    except KeyboardInterrupt as e:
        return report(activity.interrupted_message(e.args[0] if e.args else "SIGINT"), EXIT_INTERRUPTED)
    except DivergenceError as e:
        return report(f"error: {one_line(str(e))}", EXIT_DIVERGED)
    except (BadInput, ValueError, OSError, MemoryError, ModuleNotFoundError) as e:
        return report(f"error: {error_message(e)}", EXIT_BAD_INPUT)
    except Exception as e:  # noqa: BLE001  a bug: say so in one line, and how to see where
        how = "the traceback is above" if debug else f"run again with --debug (or {DEBUG_ENV}=1) to see the traceback"
        return report(f"internal error (a bug in warpcloth): {type(e).__name__}: {one_line(str(e))}; {how}", EXIT_BUG)


def check_out_folder(folder: str, outputs: dict[str, str]) -> None:
    """Refuses, before any work, an output folder that is a file or cannot be created, and outputs in it that cannot
    be written (``outputs``: label -> path, as :func:`check_outputs` takes them).

    Raises:
        BadInput: the message names the folder or the file.
    """
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise BadInput(f"--out {folder}: a file, not a folder; give a folder (created if it does not exist)")
    if os.path.isdir(folder):
        check_outputs(outputs, {})
        return
    parent = os.path.dirname(os.path.abspath(folder))
    if not os.path.isdir(parent):
        raise BadInput(f"--out {folder}: its parent folder {parent} does not exist; create it first")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BadInput(f"--out {folder}: cannot create it, its parent folder {parent} is not writable")
