"""Cheap repeated launches for the forward solver: one recorded ``wp.Launch`` per call site, replayed.

``wp.launch`` packs and checks every argument on each call, which on the CPU takes about as long as a small kernel
takes to run (docs/benchmarks.md). A stage is called with the same arrays step after step (the simulator's state and
scratch), so :class:`CachedLaunch` records the launch once (``record_cmd=True``) and replays it, at a fraction of
that cost, until an argument changes. Replays are recorded by graph capture like plain launches. Not for the
differentiable solver: the tape records only plain ``wp.launch`` calls.
"""

from __future__ import annotations

import warp as wp


class CachedLaunch:
    """``launch(*args)`` runs ``kernel`` over ``dim`` threads with ``args`` (inputs then outputs, in kernel order).

    The recorded launch is kept with the arguments it was made for and reused while the caller passes the same
    ones: the same array objects (``wp.array`` compares by identity) and equal scalars.
    """

    def __init__(self, kernel, dim, device):
        self.kernel = kernel
        self.dim = dim
        self.device = device
        self._args: tuple = ()
        self._launch = None
        self._slots: dict = {}

    def __call__(self, *args) -> None:
        if args != self._args:  # a tuple comparison: identity first, in C, far cheaper than a Python loop
            self._launch = wp.launch(self.kernel, self.dim, inputs=list(args), device=self.device, record_cmd=True)
            self._args = args
        self._launch.launch()

    def at(self, slot, *args) -> None:
        """The call, with a recorded launch kept for each ``slot`` (any key): for a caller that cycles through
        several sets of arrays, such as a rollout's records of each substep."""
        kept = self._slots.get(slot)
        if kept is None or kept[0] != args:
            kept = self._slots[slot] = (args, wp.launch(self.kernel, self.dim, inputs=list(args), device=self.device,
                                                        record_cmd=True))
        kept[1].launch()


class PlainLaunch:
    """The same call as :class:`CachedLaunch` through plain ``wp.launch`` (what the tape records).

    ``block_dim``: threads per CUDA block (Warp's default 256); the GPU pass benchmark varies it.
    """

    def __init__(self, kernel, dim, device, block_dim: int = 256):
        self.kernel = kernel
        self.dim = dim
        self.device = device
        self.block_dim = block_dim

    def __call__(self, *args) -> None:
        wp.launch(self.kernel, self.dim, inputs=list(args), device=self.device, block_dim=self.block_dim)
