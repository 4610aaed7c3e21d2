"""The self-collision stage of a differentiable solver: candidate pairs off the tape, pushes on it.

``Solver(..., differentiable=True)`` builds its self-collision stage as a :class:`PairStage` (its
``self_collision`` attribute). Each call lists
the pairs of its input (hash grid + kernels/diff_self_collision.py, launched with ``record_tape=False``) and then
launches the pair push on the tape. The backward pass of a step must see that step's pairs, so every output state
gets its own pair list, kept as long as the output array lives: a rollout that reuses its arrays (a forward run in
place, or a checkpointed segment replayed into the same buffers) reuses the lists too.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import warp as wp

from ..kernels.diff_self_collision import candidate_pairs_kernel, pair_push_kernel
from ..kernels.self_collision import to_float32_kernel

__all__ = ["PairStage"]

DEFAULT_MAX_PAIRS = 8  # neighbours listed per mass; a cloth in contact with itself rarely has more

@dataclass
class _Pairs:
    pairs: wp.array  # (copies * N, max_pairs) int32: neighbour indices, the first `found` of each row valid
    found: wp.array  # (copies * N,) int32: neighbours within reach (may exceed max_pairs)


class PairStage:
    """``run(material, last, src, dst)`` of the self-collision stage over listed candidate pairs.

    Attributes:
        max_pairs: length of each mass's pair list. A step that finds more neighbours for some mass drops the
            extra ones; :attr:`most_found` tells, and :meth:`grow` rebuilds with room for them.
    """

    def __init__(self, model, max_pairs: int = DEFAULT_MAX_PAIRS):
        self._model = model
        scene, self._dtype, self._device = model.scene, model.dtype, model.device
        self._n = model.num_points
        self._dim = model.copies * self._n
        self._thickness = self._dtype(scene.cloth.thickness)
        self._inv_substeps = self._dtype(1.0 / scene.simulation.simulation_steps)
        reach = 2.0 * scene.cloth.thickness
        self._reach = self._dtype(reach)
        # Cells twice the reach wide, as in the forward CUDA stage (warpcloth/self_collision.py): the same query, and
        # over a grid of the same size the same order and the same sums.
        self._grid = wp.HashGrid(48, 48, 48, device=self._device)
        self._grid.reserve(self._dim)
        self._cell = 2.0 * reach
        self._to32 = to_float32_kernel(self._dtype) if self._dtype != wp.float32 else None
        self._points32 = wp.empty(self._dim, dtype=wp.vec3, device=self._device) if self._to32 else None
        self._most_found = wp.zeros(1, dtype=wp.int32, device=self._device)
        self._lists: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # dst.x -> _Pairs
        self._model_inputs = ()  # what a listing kernel in place of the grid's reads after the reach (a mesh's)
        self.set_max_pairs(max_pairs)

    def set_max_pairs(self, max_pairs: int) -> None:
        """Rebuilds the stage with lists of ``max_pairs`` entries (the lists of earlier steps are dropped)."""
        self.max_pairs = int(max_pairs)
        self._list_pairs = candidate_pairs_kernel(self._dtype, self.max_pairs)
        self._push = pair_push_kernel(self._dtype, self.max_pairs)
        self._lists = weakref.WeakKeyDictionary()

    @property
    def most_found(self) -> int:
        """The most neighbours any mass had in one step since :meth:`reset_count` (a device read)."""
        return int(self._most_found.numpy()[0])

    @property
    def overflowed(self) -> bool:
        return self.most_found > self.max_pairs

    def reset_count(self) -> None:
        self._most_found.zero_()

    def grow(self) -> int:
        """Lengthens the pair lists to hold the most neighbours seen (rounded up to a power of two)."""
        size = self.max_pairs
        while size < self.most_found:
            size *= 2
        if size != self.max_pairs:
            self.set_max_pairs(size)
        self.reset_count()
        return self.max_pairs

    def _lists_for(self, dst) -> _Pairs:
        lists = self._lists.get(dst.x)
        if lists is None:
            lists = _Pairs(
                pairs=wp.empty((self._dim, self.max_pairs), dtype=wp.int32, device=self._device),
                found=wp.empty(self._dim, dtype=wp.int32, device=self._device),
            )
            self._lists[dst.x] = lists
        return lists

    def __call__(self, material, last, src, dst) -> None:
        dev = self._device
        lists = self._lists_for(dst)
        points = src.x
        # The neighbour search is not differentiated: none of these launches goes on the tape.
        if self._to32 is not None:  # the hash grid takes float32 points
            wp.launch(self._to32, self._dim, inputs=[src.x], outputs=[self._points32], device=dev, record_tape=False)
            points = self._points32
        self._grid.build(points, self._cell)
        wp.launch(self._list_pairs, self._dim, device=dev, record_tape=False,
                  inputs=[self._n, self._grid.id, self._model.pinned, self._reach, *self._model_inputs, points, src.x],
                  outputs=[lists.pairs, lists.found, self._most_found])
        wp.launch(self._push, self._dim, device=dev,
                  inputs=[self._thickness, self._inv_substeps, lists.pairs, lists.found, src.x, src.v],
                  outputs=[dst.x, dst.v])
