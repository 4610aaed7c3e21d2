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
from ..kernels.launch import CachedLaunch
from ..kernels.self_collision import stale_list_kernel, to_float32_kernel
from ..options import SolverOptions
from ..self_collision import SKIN, NeighbourList

__all__ = ["ListedPairs", "PairLists", "PairStage"]

DEFAULT_MAX_PAIRS = 8  # neighbours listed per mass; a cloth in contact with itself rarely has more

@dataclass
class PairLists:
    """The pairs of one step: for each mass the other masses within reach.

    Attributes:
        pairs: (copies * N, max_pairs) int32 neighbour indices, the first ``found`` of each row valid.
        found: (copies * N,) int32 neighbours within reach (may exceed max_pairs: the extra ones are not listed).
    """

    pairs: wp.array
    found: wp.array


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
        self._lists: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()  # dst.x -> PairLists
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
    def most_found_array(self) -> wp.array:
        """(1,) int32 on the device: :attr:`most_found`, for kernels that keep it."""
        return self._most_found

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

    def _lists_for(self, dst) -> PairLists:
        lists = self._lists.get(dst.x)
        if lists is None:
            lists = PairLists(
                pairs=wp.empty((self._dim, self.max_pairs), dtype=wp.int32, device=self._device),
                found=wp.empty(self._dim, dtype=wp.int32, device=self._device),
            )
            self._lists[dst.x] = lists
        return lists

    def list_into(self, x: wp.array, lists: PairLists) -> None:
        """Lists the pairs within reach at positions ``x`` into ``lists`` (of :attr:`max_pairs` entries a mass), off
        the tape: the neighbour search is not differentiated."""
        dev = self._device
        points = x
        if self._to32 is not None:  # the hash grid takes float32 points
            wp.launch(self._to32, self._dim, inputs=[x], outputs=[self._points32], device=dev, record_tape=False)
            points = self._points32
        self._grid.build(points, self._cell)
        wp.launch(self._list_pairs, self._dim, device=dev, record_tape=False,
                  inputs=[self._n, self._grid.id, self._model.pinned, self._reach, *self._model_inputs, points, x],
                  outputs=[lists.pairs, lists.found, self._most_found])

    def __call__(self, material, last, src, dst) -> None:
        dev = self._device
        lists = self._lists_for(dst)
        self.list_into(src.x, lists)
        wp.launch(self._push, self._dim, device=dev,
                  inputs=[self._thickness, self._inv_substeps, lists.pairs, lists.found, src.x, src.v],
                  outputs=[dst.x, dst.v])


class ListedPairs:
    """The neighbour list the CPU lists each step's pairs from, for the hand-written adjoint
    (warpcloth/diff/substep_adjoint.py, with kernels/diff_self_collision.py ``listed_push_collide_kernel``), and the
    counts of :class:`PairStage` (:attr:`max_pairs`, :attr:`most_found`, :meth:`grow`).

    The list is the CPU forward stage's (warpcloth/self_collision.py ``NeighbourListStage``: a skin, builds that
    look ahead), checked each step; but its check exempts no fast masses, so that every pair within reach is in the
    list, its stencil or, for a mass with more than the list holds, the build's cells. That rebuilds a little more
    often (docs/gradients.md) and spares a second way of finding pairs.

    Args:
        model: the solver's :class:`~warpcloth.solver.DeviceModel` (a grid cloth on the CPU).
        options: the list's capacity and lead (:class:`~warpcloth.options.SolverOptions`).

    Attributes:
        list_inputs: the listing kernel's arguments that describe the list: the grid's width and height, the pins,
            the reach, the listed neighbours and their counts, and the build's cells.
    """

    def __init__(self, model, options: SolverOptions, max_pairs: int = DEFAULT_MAX_PAIRS):
        dtype, dev = model.dtype, model.device
        reach = 2.0 * model.scene.cloth.thickness
        skin = SKIN * reach
        # A hair more than reach + skin, as the forward stage's list: rounding never loses a pair the bound promises.
        self.list = nl = NeighbourList(model, (reach + skin) * (1.0 + 1e-5), options.neighbour_list_capacity, skin,
                                       options.neighbour_list_lead)
        self._skin = dtype(skin)
        self._fast = wp.zeros(1, dtype=wp.int32, device=dev)  # the check's room for exempted masses: none kept
        self._fast_count = wp.zeros(1, dtype=wp.int32, device=dev)
        self._is_fast = wp.zeros(nl.masses, dtype=wp.int32, device=dev)
        self._stale = wp.zeros(1, dtype=wp.int32, device=dev)
        self._check = CachedLaunch(stale_list_kernel(dtype, 0), 1, dev)
        self._most_found = wp.zeros(1, dtype=wp.int32, device=dev)
        self.max_pairs = int(max_pairs)
        self.list_inputs = (nl.nw, nl.nh, model.pinned, dtype(reach), nl.neighbours, nl.neighbour_count, nl.gx,
                            nl.cell_rows, nl.cell, nl.cell_start, nl.cell_sorted)

    def set_max_pairs(self, max_pairs: int) -> None:
        """Lists of ``max_pairs`` entries from now on (their owner allocates them)."""
        self.max_pairs = int(max_pairs)

    most_found = PairStage.most_found
    most_found_array = PairStage.most_found_array
    overflowed = PairStage.overflowed
    reset_count = PairStage.reset_count
    grow = PairStage.grow

    def refresh(self, x: wp.array, v: wp.array, slot=None) -> None:
        """Keeps the list valid for positions ``x``: rebuilt where the masses may have moved past its skin, looking
        ahead along their displacements per step ``v``; ``slot``: which of the caller's sets of arrays these are
        (the check's launch is recorded once for each, kernels/launch.py)."""
        nl = self.list
        self._check.at(slot, self._skin, nl.x_built, x, nl.centre, self._fast, self._fast_count, self._is_fast,
                       self._stale)
        wp.capture_if(self._stale, on_true=nl.build, x=x, v=v)
