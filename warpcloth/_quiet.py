"""Keeps Warp's start-up chatter out of warpcloth's output, unless the user asks for Warp's log.

Importing warpcloth (which imports this module) does two things, both skipped when the environment variable
``WARPCLOTH_WARP_LOG`` is ``1``:

- Warp's log level goes from its default, info, to warnings: no "Warp 1.x initialized" banner and no
  "Module ... load on device" line per kernel module. Another level set before importing warpcloth (debug, say)
  is kept, and one set afterwards wins, as any Warp setting does. Warnings and errors still show.
- Warp is initialised (``wp.init()``) now, with one message of its native library filtered out: "Could not find
  or load the NVIDIA CUDA driver", which every run on a machine without a GPU would otherwise print although it
  asked for the CPU. Everything else written to stderr during initialisation is passed on. Asking for a CUDA
  device on such a machine is still an error (the command line says that no CUDA device is available).

Because Warp is initialised at import, options that Warp reads only in ``wp.init()`` (``wp.config.kernel_cache_dir``,
``wp.config.enable_mempools_at_init``, ...) must be set before ``import warpcloth``; ``WARP_CACHE_PATH`` works too.
"""

from __future__ import annotations

import os
import sys
import tempfile

__all__ = ["WARP_LOG_ENV", "quiet_warp"]

WARP_LOG_ENV = "WARPCLOTH_WARP_LOG"
_DRIVER_MISSING = b"Could not find or load the NVIDIA CUDA driver"  # printed by Warp's native init_cuda_driver()


def quiet_warp() -> None:
    """Lowers Warp's default log level and initialises Warp without the missing-driver warning (see the module)."""
    if os.environ.get(WARP_LOG_ENV) == "1":
        return
    import warp as wp

    if hasattr(wp, "LOG_WARNING"):  # recent Warp: a log level
        if wp.config.log_level == wp.LOG_INFO:  # Warp's default; a level the user chose stays
            wp.config.log_level = wp.LOG_WARNING
    elif not getattr(wp.config, "quiet", True):  # older Warp: one switch
        wp.config.quiet = True
    _init_without_driver_warning(wp)


def _init_without_driver_warning(wp) -> None:
    # The warning comes from C (fprintf to stderr), out of reach of Python's warning filters and of Warp's log
    # level: catch file descriptor 2 during wp.init() (a no-op if Warp is already initialised) and pass on the rest.
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to filter
        wp.init()
        return
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            caught.seek(0)
            kept = [line for line in caught.read().splitlines(keepends=True) if _DRIVER_MISSING not in line]
            if kept:
                os.write(2, b"".join(kept))


quiet_warp()
