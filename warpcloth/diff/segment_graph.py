"""CUDA graphs of a rollout's segments: the taped forward and its backward replayed as one launch.

A fit evaluates the same segments (same horizon, same target frames, same buffers) dozens of times, and on CUDA a
small cloth's substep is bound by launch overhead: a taped substep launches each stage forward and its adjoint
backward. Warp records the backward pass as plain kernel launches, so both can be captured. A segment runs once
as it is, which registers every gradient buffer with the tape (so that the captured ``tape.zero()`` clears them
all); the second time it is captured and launched; from then on it is replayed. Everything a segment reads or
writes lives in buffers the rollout keeps (its chain of states, checkpoints, material, target frames), so the
replays see the current material and checkpoints.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

import warp as wp

__all__ = ["SegmentGraphs"]


class SegmentGraphs:
    """Runs bodies of device work, capturing each as a CUDA graph on its second run and replaying it after.

    Args:
        device: the Warp device; on a CPU device (or with ``enabled`` false) every body simply runs.
        enabled: whether to capture at all.
    """

    def __init__(self, device, enabled: bool):
        self.device = wp.get_device(device)
        self.enabled = bool(enabled) and self.device.is_cuda
        self._graphs: dict[Hashable, wp.Graph] = {}
        self._seen: set[Hashable] = set()

    def run(self, key: Hashable, body: Callable[[], None]) -> None:
        """Runs ``body`` (device work only: no host reads, no allocations after its first run), keyed by ``key``,
        which must change whenever the buffers it touches do."""
        if not self.enabled:
            body()
            return
        graph = self._graphs.get(key)
        if graph is None and key in self._seen:
            with wp.ScopedCapture(device=self.device) as capture:
                body()
            graph = self._graphs[key] = capture.graph
        if graph is None:
            self._seen.add(key)
            body()
        else:
            wp.capture_launch(graph)

    def clear(self) -> None:
        """Forgets every graph (their buffers are about to change)."""
        self._graphs.clear()
        self._seen.clear()

    def __len__(self) -> int:
        return len(self._graphs)
