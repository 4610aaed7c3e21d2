"""The largest of an array's non-negative values, on the device, in tiled passes.

Each block of a pass takes a chunk of ``CHUNK`` values and leaves the largest (Warp's ``tile_max``; a chunk that
overhangs the array is padded with zeros, which no non-negative value is below), the next pass does the same to those,
until one value is left. warpcloth/mesh_passes.py takes the largest displacement of a substep this way.
"""

import functools

import warp as wp

__all__ = ["BLOCK", "CHUNK", "Largest"]

CHUNK = 1024  # values a block reduces
BLOCK = 256  # threads a block


@functools.cache
def chunk_largest_kernel(dtype):
    """Kernel, launched tiled over the chunks: ``out[b]`` the largest of chunk ``b`` of ``values``."""

    @wp.kernel(module="unique", enable_backward=False)
    def chunk_largest(values: wp.array(dtype=dtype), out: wp.array(dtype=dtype)):
        b = wp.tid()
        wp.tile_store(out, wp.tile_max(wp.tile_load(values, shape=CHUNK, offset=b * CHUNK)), offset=b)

    return chunk_largest


class Largest:
    """``largest()`` writes the largest of ``values`` (non-negative, at least one) into :attr:`value` (shape (1,)),
    on the values' device, in ``ceil(log(len / CHUNK) / log(CHUNK)) + 1`` launches.

    Args:
        values: the array whose largest value is wanted, re-read at each call.
    """

    def __init__(self, values: wp.array):
        kernel = chunk_largest_kernel(values.dtype)
        # Each pass is recorded once and replayed (kernels/launch.py: a launch's argument packing would cost more
        # than its kernel at every substep).
        self._launches = []
        src = values
        while True:
            dst = wp.empty(-(-len(src) // CHUNK), dtype=values.dtype, device=values.device)
            self._launches.append(wp.launch_tiled(kernel, dim=[len(dst)], inputs=[src], outputs=[dst],
                                                  block_dim=BLOCK, device=values.device, record_cmd=True))
            if len(dst) == 1:
                break
            src = dst
        self.value = dst

    def __call__(self) -> None:
        for launch in self._launches:
            launch.launch()
