"""Neighbour lists for the self-collision of the CPU forward solver (a Verlet list with a skin).

The list holds the pairs of masses of a cloth copy within ``radius = reach + skin`` of each other at the time of
the build, each pair once, at one of its two masses. As long as no two masses have moved relative to each other by
``skin`` or more since the build, every pair within ``reach`` is in the list (triangle inequality), so the
self-collision looks at the list only, and the list is rebuilt when that check fails (kernels/self_collision.py,
warpcloth/self_collision.py). The two grid neighbours (x + 1, y) and (x, y + 1) are left out: a flat cloth keeps
them within ``radius`` (CS184: spacing 0.0204 against a reach of 0.019), so the self-collision checks them every
step by stencil, without the list's index loads.

The build sorts the masses into cubic cells a little wider than ``radius`` (a counting sort: count, scan, fill), so
that a pair within ``radius`` lies in the same or in adjacent cells. Cells are dense along x (clamped to ``gx``
cells from the lowest mass, which keeps neighbours within one cell of each other) and hashed over (y, z) into
``cell_rows`` rows per copy, so the three cells x - 1 .. x + 1 of a row are one contiguous range of the sorted
masses. Each mass looks only at the half of its 27 cells that comes after its own (5 ranges, see
``half_shell_range``), so that each pair is found once. The hash gives the 3 x 3 rows around a row 9 different
hashes; rows farther apart may share one, which only adds candidates that the distance test drops (a mass that
passes it lies in one of the 3 x 3 rows, so it is found in its own row's range and only there).

None of this is differentiated: it only chooses which pairs the self-collision kernel looks at.
"""

import functools

import warp as wp

from .stencil import vector_type

# Row hash (37 y + z) mod cell_rows (a power of two, at least 128): the 3 x 3 rows around any row get 9 distinct
# hashes (37 > 2 and 2 * 37 + 2 < 128).
ROW_STRIDE = 37


def cell_row_count(gx: int, masses: int) -> int:
    """Hashed rows per copy: a power of two, several times the rows a cloth of ``masses`` can fill."""
    cell_rows = 128
    while cell_rows < 4 * masses / gx:
        cell_rows *= 2
    return cell_rows


@wp.func
def row_base(cy: int, cz: int, copy: int, gx: int, cell_rows: int):
    """First bucket of the row of cells (*, cy, cz) of a copy."""
    return (copy * cell_rows + ((cy * ROW_STRIDE + cz) & (cell_rows - 1))) * gx  # &: mod, negative values too


@wp.func
def row_range(cell_start: wp.array(dtype=int), cell: wp.vec3i, dy: int, dz: int, copy: int, gx: int,
              cell_rows: int):
    """``[begin, end)`` in the sorted masses of the cells x - 1 .. x + 1 of the row (y + dy, z + dz)."""
    base = row_base(cell[1] + dy, cell[2] + dz, copy, gx, cell_rows)
    return wp.vec2i(cell_start[base + wp.max(cell[0] - 1, 0)], cell_start[base + wp.min(cell[0] + 1, gx - 1) + 1])


@wp.func
def half_shell_range(cell_start: wp.array(dtype=int), cell: wp.vec3i, position: int, k: int, copy: int, gx: int,
                     cell_rows: int):
    """The k-th (0..4) range of sorted masses after a mass: together, the cells that come after its own.

    k = 0: the masses after it (at ``position`` in the sorted order) in its cell and the next cell of its row;
    k = 1: the row (y + 1, z); k = 2 .. 4: the rows (y - 1 .. y + 1, z + 1). Every other pair of adjacent cells is
    one of these seen from the other cell.
    """
    if k == 0:
        base = row_base(cell[1], cell[2], copy, gx, cell_rows)
        return wp.vec2i(position + 1, cell_start[base + wp.min(cell[0] + 1, gx - 1) + 1])
    if k == 1:
        return row_range(cell_start, cell, 1, 0, copy, gx, cell_rows)
    return row_range(cell_start, cell, k - 3, 1, copy, gx, cell_rows)


@functools.cache
def lower_bound_kernels(dtype):
    """Kernels writing a lower bound of all positions: ``seed`` (one thread) then ``lower`` (one per mass)."""
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def seed(x_in: wp.array(dtype=vec3), lo_out: wp.array(dtype=dtype)):
        for k in range(3):
            lo_out[k] = x_in[0][k]

    @wp.kernel(module="unique")
    def lower(x_in: wp.array(dtype=vec3), lo_out: wp.array(dtype=dtype)):
        tid = wp.tid()
        p = x_in[tid]
        for k in range(3):
            wp.atomic_min(lo_out, k, p[k])

    return seed, lower


@wp.func
def grid_neighbours(a: int, b: int, nw: int, nh: int):
    """Whether one of masses a, b is (x + 1, y) or (x, y + 1) of the other: a pair checked by stencil, not listed."""
    i = wp.min(a, b)
    j = wp.max(a, b)
    if j == i + 1:
        return i % nw != nw - 1
    if j == i + nw:
        return (i // nw) % nh != nh - 1
    return False


@functools.cache
def cell_count_kernel(dtype):
    """Kernel giving each mass its cell and counting the masses per bucket (``count_out`` must start at zero)."""
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def cell_count(
        # Model:
        n: int,
        gx: int,
        cell_rows: int,
        inv_width: dtype,  # 1 / cell width
        # State in:
        lo: wp.array(dtype=dtype),
        x_in: wp.array(dtype=vec3),
        # Out:
        cell_out: wp.array(dtype=wp.vec3i),
        bucket_out: wp.array(dtype=int),
        count_out: wp.array(dtype=int),  # accumulated
    ):
        tid = wp.tid()
        p = x_in[tid]
        cx = wp.clamp(int(wp.floor((p[0] - lo[0]) * inv_width)), 0, gx - 1)  # clamped: also for non-finite x
        cy = int(wp.floor((p[1] - lo[1]) * inv_width))
        cz = int(wp.floor((p[2] - lo[2]) * inv_width))
        b = row_base(cy, cz, tid // n, gx, cell_rows) + cx
        cell_out[tid] = wp.vec3i(cx, cy, cz)
        bucket_out[tid] = b
        wp.atomic_add(count_out, b, 1)

    return cell_count


@wp.kernel
def cell_fill(
    # In:
    bucket: wp.array(dtype=int),
    cell_start: wp.array(dtype=int),
    # Out:
    cursor_out: wp.array(dtype=int),  # accumulated, must start at zero
    sorted_out: wp.array(dtype=int),
    position_out: wp.array(dtype=int),  # where each mass is in sorted_out
):
    tid = wp.tid()
    b = bucket[tid]
    k = cell_start[b] + wp.atomic_add(cursor_out, b, 1)
    sorted_out[k] = tid
    position_out[tid] = k


@functools.cache
def build_list_kernel(dtype, capacity: int):
    """Kernel listing, for each mass, the masses of its half shell within ``radius``, grid neighbours left out.

    The first ``capacity`` are listed; the count may be larger.
    """
    vec3 = vector_type(dtype)
    found_vec = wp.types.vector(capacity + 1, dtype=int)  # one more slot, for the candidates after a full list

    @wp.kernel(module="unique")
    def build_list(
        # Model:
        nw: int,
        nh: int,
        gx: int,
        cell_rows: int,
        radius: dtype,
        # Cells:
        cell: wp.array(dtype=wp.vec3i),
        cell_start: wp.array(dtype=int),
        cell_sorted: wp.array(dtype=int),
        cell_position: wp.array(dtype=int),
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out:
        neighbours_out: wp.array2d(dtype=int),
        count_out: wp.array(dtype=int),  # how many there are, which may exceed capacity
    ):
        tid = wp.tid()
        p = x_in[tid]
        c = cell[tid]
        copy = tid // (nw * nh)
        r2 = radius * radius
        # Without branches in the candidate loop: in a crumpled cloth a candidate is within the radius too often
        # and too irregularly for a branch to be predicted (measured 1.4x faster there, the same on a flat cloth).
        # Each candidate is written to the next free slot, which only the ones within the radius take (once the
        # list is full, candidates go to a spare slot and the count tells that the list overflowed).
        found = found_vec()
        count = int(0)
        for r in range(5):
            span = half_shell_range(cell_start, c, cell_position[tid], r, copy, gx, cell_rows)
            for k in range(span[0], span[1]):
                j = cell_sorted[k]
                d = p - x_in[j]
                found[wp.min(count, wp.static(capacity))] = j
                count += wp.where(wp.dot(d, d) < r2, 1, 0)
        # The grid neighbours (x + 1, y) and (x, y + 1) are checked by stencil: drop them from the list.
        if count <= wp.static(capacity):
            listed = int(0)
            for k in range(count):
                j = found[k]
                if not grid_neighbours(tid, j, nw, nh):
                    neighbours_out[tid, listed] = j
                    listed += 1
            count = listed
        count_out[tid] = count

    return build_list
