"""Files written whole or not at all: every output warpcloth writes goes through :func:`atomic_output`.

The content is written to a temporary file in the destination's own folder (so that the final rename stays on one
file system and is atomic) and renamed over the destination only once it is complete. A failure at any point
(an exception, a full disk, a file-size limit, Ctrl-C or SIGTERM raised as an exception) removes the temporary file
and leaves an existing destination as it was. A replaced file keeps its permissions; a new one gets those of a
file created normally (the umask applied to 0o666).
"""

from __future__ import annotations

import contextlib
import os
import stat
import tempfile
from collections.abc import Iterator

__all__ = ["atomic_output", "check_writable", "remove_unfinished"]

# The temporary files of the writes under way in this process, for remove_unfinished.
_UNFINISHED: set[str] = set()


def check_writable(path: str | os.PathLike, what: str = "output") -> str:
    """Raises ``OSError`` with a message that names ``path`` unless a file can be written there: its folder exists
    and is writable, and ``path`` is not a folder. Returns the path as a string."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path}: the {what} is a folder, not a file")
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"{path}: the {what}'s folder {folder} does not exist")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise PermissionError(f"{path}: the {what}'s folder {folder} is not writable")
    if os.path.exists(path) and not os.access(path, os.W_OK):
        raise PermissionError(f"{path}: the {what} exists and is not writable")
    _probe(folder, path, what)
    return path


def _probe(folder: str, path: str, what: str) -> None:
    """Creates and removes a file in ``folder``: the one test a read-only mount, a virtual file system (/proc,
    /sys) or a full inode table cannot pass by permission bits alone."""
    try:
        fd, probe = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".probe", dir=folder)
    except OSError as e:
        named = type(e)(f"{path}: cannot create a file in the {what}'s folder {folder} ({e.strerror or e})")
        named.errno = e.errno
        raise named from None
    os.close(fd)
    os.remove(probe)


@contextlib.contextmanager
def atomic_output(path: str | os.PathLike, suffix: str | None = None) -> Iterator[str]:
    """``with atomic_output(path) as tmp:`` write the whole file to ``tmp``; on a clean exit it replaces ``path``.

    ``suffix``: the temporary file's extension (default: ``path``'s), for writers that choose a format by it.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    suffix = os.path.splitext(path)[1] if suffix is None else suffix
    fd, tmp = tempfile.mkstemp(suffix=suffix, prefix=f".{os.path.basename(path)}.", dir=folder)
    os.close(fd)
    _UNFINISHED.add(tmp)
    try:
        yield tmp
        try:
            mode = stat.S_IMODE(os.stat(path).st_mode)  # a replaced file keeps its permissions
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask  # mkstemp makes the file private; give a new file a normal file's permissions
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException as e:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        if isinstance(e, OSError) and path not in str(e):
            raise _naming(e, path) from None
        raise
    finally:
        _UNFINISHED.discard(tmp)


def remove_unfinished() -> None:
    """Removes the temporary files of the writes still under way, for a process that must end while one of its
    threads is inside a write (the command line, interrupted in a long C call): the destinations stay as they were."""
    for tmp in list(_UNFINISHED):
        with contextlib.suppress(OSError):
            os.remove(tmp)


def _naming(error: OSError, path: str) -> OSError:
    """``error`` (of the same type and errno) with a message that names the destination: a writer's own message
    names the temporary file or nothing ("[Errno 28] No space left on device"), neither of which the user knows."""
    named = type(error)(f"{path}: could not write it: {error.strerror or error}")
    named.errno = error.errno
    return named
