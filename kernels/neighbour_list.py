"""Neighbour lists for the self-collision of the CPU forward solver (a Verlet list with a skin).

The list holds the pairs of masses of a cloth copy within ``radius = reach + skin`` of each other at the time of
the build, each pair once, at its lower mass index (so that a pass over the masses in index order has every pair
of a mass done when it reaches the mass: kernels/self_collision.py). As long as no two masses have moved relative
to each other by ``skin`` or more since the build, every pair within ``reach`` is in the list (triangle
inequality), so the self-collision looks at the list only, and the list is rebuilt when that check fails
(kernels/self_collision.py, warpcloth/self_collision.py). The two grid neighbours (x + 1, y) and (x, y + 1) are left
out: a flat cloth keeps them within ``radius`` (CS184: spacing 0.0204 against a reach of 0.019), so the
self-collision checks them every step by stencil, without the list's index loads.

The build sorts the masses into cells (a counting sort: count, scan, fill) a little wider than ``radius`` along y
and z and half as wide along x, so that a pair within ``radius`` lies in cells at most one apart in y and z and two
in x. Cells are dense along x (clamped to ``gx`` cells from the lowest mass, which keeps neighbours within two
cells of each other) and hashed over (y, z) into ``cell_rows`` rows per copy, so the five cells x - 2 .. x + 2 of a
row are one contiguous range of the sorted masses (half-width cells, and so ranges 2.5 rather than 3 radii long,
take 17% of the candidates away on the crumpled selfCollision cloth; the ranges stay five). The sort also copies
the positions into that order, so that the candidate loop reads them one after the other, and the list kernel runs
over the masses in that order, so that consecutive threads look at the same cells. Each mass looks only at the
half of its neighbourhood that comes after its own cell (5 ranges, see ``half_shell_range``), so that each pair is
found once; a last pass lays the pairs out as one flat range per grid row (``flatten_list_kernel``). The hash gives
the 3 x 3 rows around a row 9 different hashes; rows farther apart may share one, which only adds candidates that
the distance test drops (a mass that passes it lies in one of the 3 x 3 rows, so it is found in its own row's
range and only there).

Measured on the crumpled selfCollision cloth at 50 x 50 (one CPU core; 24 candidates and 4 pairs within the radius
per mass with cells as wide as the radius, 20 candidates now): the list kernel took 350 us per build when each
thread took a mass in index order and loaded each candidate's index, then its position, and 290 us now; the whole
build (cells, list, flat pairs) 370 us. Most of it is the candidate loop. The flat cloth builds in about 100 us.

None of this is differentiated: it only chooses which pairs the self-collision kernel looks at.
"""

import functools

import warp as wp

from .stencil import vector_type

# Row hash (37 y + z) mod cell_rows (a power of two, at least 128): the 3 x 3 rows around any row get 9 distinct
# hashes (37 > 2 and 2 * 37 + 2 < 128).
ROW_STRIDE = 37

# Pairs a mass's half shell can hold before the build lists them a slower way (one branch per candidate). On the
# crumpled selfCollision cloth no mass has more than 17 masses within the radius in all of its cells.
FOUND_CAPACITY = 24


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
def row_range(cell_start: wp.array(dtype=int), cell: wp.vec4i, dy: int, dz: int, gx: int, cell_rows: int):
    """``[begin, end)`` in the sorted masses of the cells x - 2 .. x + 2 of the row (y + dy, z + dz).

    ``cell``: (x, y, z, copy).
    """
    base = row_base(cell[1] + dy, cell[2] + dz, cell[3], gx, cell_rows)
    return wp.vec2i(cell_start[base + wp.max(cell[0] - 2, 0)], cell_start[base + wp.min(cell[0] + 2, gx - 1) + 1])


@wp.func
def half_shell_range(cell_start: wp.array(dtype=int), cell: wp.vec4i, position: int, k: int, gx: int,
                     cell_rows: int):
    """The k-th (0..4) range of sorted masses after a mass: together, the cells that come after its own.

    k = 0: the masses after it (at ``position`` in the sorted order) in its cell and the next two of its row;
    k = 1: the row (y + 1, z); k = 2 .. 4: the rows (y - 1 .. y + 1, z + 1). Every other pair of adjacent cells is
    one of these seen from the other cell.
    """
    if k == 0:
        base = row_base(cell[1], cell[2], cell[3], gx, cell_rows)
        return wp.vec2i(position + 1, cell_start[base + wp.min(cell[0] + 2, gx - 1) + 1])
    if k == 1:
        return row_range(cell_start, cell, 1, 0, gx, cell_rows)
    return row_range(cell_start, cell, k - 3, 1, gx, cell_rows)


@wp.func
def stencil_pair(a: int, b: int, nw: int):
    """Whether b (> a, the same copy) is (x + 1, y) or (x, y + 1) of a: a pair checked by stencil, not listed.

    b = a + nw in the same copy is always a's neighbour (x, y + 1); b = a + 1 is (x + 1, y) unless a ends a row.
    """
    if b == a + nw:
        return True
    if b == a + 1:
        return b % nw != 0
    return False


@functools.cache
def cell_count_kernel(dtype):
    """One-thread kernel giving each mass its cell and counting bucket b's masses at ``count_out[b + 1]``.

    ``count_out`` (one entry more than the buckets) must start at zero. One thread, without atomics: a launch for
    the lower bound and one for the cells cost more than the work at 50 x 50.
    """
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def cell_count(
        # Model:
        n: int,  # masses per copy
        gx: int,
        cell_rows: int,
        inv_width: vec3,  # 1 / cell width along x, y, z
        # State in:
        x_in: wp.array(dtype=vec3),
        # Out:
        cell_out: wp.array(dtype=wp.vec4i),
        bucket_out: wp.array(dtype=int),
        count_out: wp.array(dtype=int),
    ):
        masses = x_in.shape[0]
        # Cells counted from a lower bound of the positions, so that their indices are never negative.
        lo = x_in[0]
        for i in range(1, masses):
            lo = wp.min(lo, x_in[i])
        copy = int(0)
        copy_end = n
        for i in range(masses):
            if i == copy_end:
                copy += 1
                copy_end += n
            p = wp.cw_mul(x_in[i] - lo, inv_width)
            cx = wp.clamp(int(wp.floor(p[0])), 0, gx - 1)  # clamped: also for non-finite x
            cy = int(wp.floor(p[1]))
            cz = int(wp.floor(p[2]))
            b = row_base(cy, cz, copy, gx, cell_rows) + cx
            cell_out[i] = wp.vec4i(cx, cy, cz, copy)
            bucket_out[i] = b
            count_out[b + 1] += 1

    return cell_count


@functools.cache
def cell_fill_kernel(dtype):
    """One-thread kernel sorting the masses into their buckets, by index within a bucket, and their positions too.

    ``cell_start`` comes in as the exclusive scan of :func:`cell_count_kernel`'s counts, in which entry b + 1 is the
    start of bucket b; used as bucket b's cursor while filling, it ends as the start of bucket b + 1, so it leaves
    as the first sorted mass of each bucket (its last entry: the number of masses).
    """
    vec3 = vector_type(dtype)

    @wp.kernel(module="unique")
    def cell_fill(
        # In:
        x_in: wp.array(dtype=vec3),
        bucket: wp.array(dtype=int),
        # In and out:
        cell_start: wp.array(dtype=int),
        # Out:
        sorted_out: wp.array(dtype=int),
        x_sorted_out: wp.array(dtype=vec3),
    ):
        for i in range(x_in.shape[0]):
            b = bucket[i] + 1
            k = cell_start[b]
            cell_start[b] = k + 1
            sorted_out[k] = i
            x_sorted_out[k] = x_in[i]

    return cell_fill


@functools.cache
def build_list_kernel(dtype, capacity: int, found_capacity: int = FOUND_CAPACITY):
    """Kernel listing the pairs within ``radius`` at their lower mass index, grid neighbours left out.

    One thread per sorted position (see :func:`cell_fill_kernel`); each finds the pairs of its half shell, up to
    ``found_capacity`` of them without a branch per candidate. The first ``capacity`` pairs of a mass are listed;
    ``count_out`` (which must start at zero) counts all of them.
    """
    vec3 = vector_type(dtype)
    found_vec = wp.types.vector(found_capacity + 1, dtype=int)  # one more slot, for the candidates after a full one

    @wp.func
    def add_pair(neighbours_out: wp.array2d(dtype=int), count_out: wp.array(dtype=int), nw: int, i: int, px: int,
                 j: int):
        # Lists the pair (i, j) at its lower mass, unless it is a stencil pair. ``px``: i's column. Without a
        # branch on the stencil test, which a crumpled cloth makes unpredictable: a stencil pair is written to the
        # next free slot too, but not counted, so the next pair takes the slot.
        a = wp.min(i, j)
        stencil = (j == i + nw) or (j == i - nw) or (j == i + 1 and px != nw - 1) or (j == i - 1 and px != 0)
        k = count_out[a]
        if k < wp.static(capacity):
            neighbours_out[a, k] = wp.max(i, j)
        count_out[a] = k + wp.where(stencil, 0, 1)

    @wp.kernel(module="unique")
    def build_list(
        # Model:
        nw: int,
        gx: int,
        cell_rows: int,
        radius: dtype,
        # Cells:
        cell: wp.array(dtype=wp.vec4i),
        cell_start: wp.array(dtype=int),
        cell_sorted: wp.array(dtype=int),
        x_sorted: wp.array(dtype=vec3),
        # Out:
        neighbours_out: wp.array2d(dtype=int),
        count_out: wp.array(dtype=int),  # accumulated; how many there are, which may exceed capacity
    ):
        s = wp.tid()
        i = cell_sorted[s]
        p = x_sorted[s]
        c = cell[i]
        r2 = radius * radius
        # Without branches in the candidate loop: in a crumpled cloth a candidate is within the radius too often
        # and too irregularly for a branch to be predicted (measured 1.4x faster there, the same on a flat cloth).
        # Each candidate is written to the next free slot, which only the ones within the radius take (once the
        # slots are full, candidates go to a spare slot and the count tells that they overflowed).
        found = found_vec()
        count = int(0)
        for r in range(5):
            span = half_shell_range(cell_start, c, s, r, gx, cell_rows)
            k = span[0]
            while k < span[1]:  # a while loop: range() steps either way, which costs instructions here
                d = p - x_sorted[k]
                found[wp.min(count, wp.static(found_capacity))] = k
                count += wp.where(wp.dot(d, d) < r2, 1, 0)
                k += 1
        px = i % nw
        if count <= wp.static(found_capacity):
            q = int(0)
            while q < count:
                add_pair(neighbours_out, count_out, nw, i, px, cell_sorted[found[q]])
                q += 1
        else:  # more pairs than slots: go over the candidates again and list each pair as it is found
            for r in range(5):
                span = half_shell_range(cell_start, c, s, r, gx, cell_rows)
                for k in range(span[0], span[1]):
                    d = p - x_sorted[k]
                    if wp.dot(d, d) < r2:
                        add_pair(neighbours_out, count_out, nw, i, px, cell_sorted[k])

    return build_list


@functools.cache
def flatten_list_kernel(capacity: int):
    """One-thread kernel: the listed pairs (i, j) of each grid row, as one flat range per row, in mass order.

    ``pairs_out[row_start_out[row]:row_start_out[row + 1]]`` are the pairs whose lower mass i lies in the row. A mass
    with more pairs than the list holds gives one entry (i, -1): the self-collision finds its pairs in the cells.
    """

    @wp.kernel(module="unique")
    def flatten_list(
        # Model:
        nw: int,
        # List:
        neighbours: wp.array2d(dtype=int),
        neighbour_count: wp.array(dtype=int),
        # Out:
        pairs_out: wp.array(dtype=wp.vec2i),
        row_start_out: wp.array(dtype=int),
    ):
        rows = row_start_out.shape[0] - 1
        k = int(0)
        for row in range(rows):
            row_start_out[row] = k
            for i in range(row * nw, row * nw + nw):
                count = neighbour_count[i]
                if count <= wp.static(capacity):
                    for q in range(count):
                        pairs_out[k] = wp.vec2i(i, neighbours[i, q])
                        k += 1
                else:
                    pairs_out[k] = wp.vec2i(i, -1)
                    k += 1
        row_start_out[rows] = k

    return flatten_list
