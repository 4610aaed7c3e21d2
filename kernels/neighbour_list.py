"""Neighbour lists for the self-collision of the CPU forward solver (a Verlet list with a skin).

The list holds the pairs of masses of a cloth copy within ``radius = reach + skin`` of each other at the build's
positions (where the masses will be a few steps on, if they keep their displacement per step: see
``sort_cells_kernel``), each pair once, at its lower mass index (so that a pass over the masses in index order has
every pair of a mass done when it reaches the mass: kernels/self_collision.py). As long as no two masses have
moved relative to each other by ``skin`` or more from the build's positions, every pair within ``reach`` is in the
list (triangle inequality), so the self-collision looks at the list only, and the list is rebuilt when that check
fails (kernels/self_collision.py, warpcloth/self_collision.py). The two grid neighbours (x + 1, y) and (x, y + 1)
are left out: a flat cloth keeps them within ``radius`` (CS184: spacing 0.0204 against a reach of 0.019), so the
self-collision checks them every step by stencil, without the list's index loads.

The build sorts the masses into cells (a counting sort, in one launch) a little wider than ``radius`` along y and z and
half as wide along x, so that a pair within ``radius`` lies in cells at most one apart in y and z and two in x. Cells
are dense along x (clamped to ``gx`` cells from the lowest mass, which keeps neighbours within two cells of each other)
and hashed over (y, z) into ``cell_rows`` rows per copy, so the five cells x - 2 .. x + 2 of a row are one contiguous
range of the sorted masses (half-width cells, and so ranges 2.5 rather than 3 radii long, take candidates away on
the crumpled selfCollision cloth; the ranges stay five). The sort also copies the positions into that order, so
that the candidate loop reads them one after the other, and the list kernel runs over the masses in that order, so that
consecutive threads look at the same cells. Each mass looks only at the half of its neighbourhood that comes after its
own cell (5 ranges, see ``half_shell_range``), so that each pair is found once; a last pass lays the pairs out as one
flat range per grid row (``flatten_list_kernel``). The hash gives the 3 x 3 rows around a row 9 different hashes; rows
farther apart may share one, which only adds candidates that the distance test drops (a mass that passes it lies in one
of the 3 x 3 rows, so it is found in its own row's range and only there).

The list kernel takes most of a build: its range lookups, its candidate loops and the listing of the pairs found.
Cutting each range to the cells within the exact reach of a mass puts a square root and a rounding on each range's
critical path, which costs more than the candidates it saves; cells half as wide in y and z would need more range
lookups, and more hashed rows to keep other rows' masses out of the ranges, than their fewer candidates save.
docs/benchmarks.md gives a build's parts and the forms that were tried and dropped.

The sort keeps the lower bound its cells are counted from, so that the self-collision can find a position's cell
in the build (``cell_func``): the masses the staleness check exempts from the list's bound look up their pairs there.

None of this is differentiated: it only chooses which pairs the self-collision kernel looks at.
"""

import functools

import warp as wp

from .stencil import box_funcs, vector_type

# Row hash (37 y + z) mod cell_rows (a power of two, at least 128): the 3 x 3 rows around any row get 9 distinct
# hashes (37 > 2 and 2 * 37 + 2 < 128).
ROW_STRIDE = 37

# Pairs a mass's half shell can hold before the build lists them a slower way (one branch per candidate). On the
# crumpled selfCollision cloth no mass has more than 17 masses within the radius in all of its cells.
FOUND_CAPACITY = 24

# Pairs of a mass that the flat layout copies without a branch on their number (most masses have at most 4): the
# pairs array has this many entries to spare.
FLAT_SLOTS = 4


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
def cell_func(dtype):
    """``cell_of(x, lo, inv_width, gx, copy)``: the cell (x, y, z, copy) of position x in a build.

    ``lo``: the build's lower bound of the positions; ``inv_width``: 1 / cell width along x, y, z. x is clamped to
    ``0 .. gx - 1`` (also for a non-finite coordinate); y and z are not, and are hashed into rows (``row_base``).
    """
    vec3 = vector_type(dtype)

    @wp.func
    def cell_of(x: vec3, lo: vec3, inv_width: vec3, gx: int, copy: int):
        p = wp.cw_mul(x - lo, inv_width)
        return wp.vec4i(wp.clamp(int(wp.floor(p[0])), 0, gx - 1), int(wp.floor(p[1])), int(wp.floor(p[2])), copy)

    return cell_of


@functools.cache
def sort_cells_kernel(dtype):
    """One-thread kernel sorting the masses into their cells (a counting sort), with their positions.

    The positions sorted are the build's, ``x_built_out = x + h * v``: where the masses will be h steps on if each
    keeps its displacement per step v, h at most ``lead`` and small enough that no two masses move farther than
    ``spread_limit`` apart on the way (h * 2 max |v - c_v| <= spread_limit, c_v: the centre of the box of the v).
    The pairs listed are then those near each other halfway through the list's life rather than at its start,
    which a cloth whose parts move apart or together steadily keeps longer (docs/benchmarks.md: fewer builds). With
    ``spread_limit`` below the skin, the list still holds every pair within reach now (``|x_built_i - x_built_j|
    <= |x_i - x_j| + h |v_i - v_j|``). ``centre_out[0]``, ``[1]``: the box centres of the displacements from the
    build that the staleness check would have seen now and a step before, were the cloth moving at c_v (see
    ``stale_list_kernel``). ``lead`` 0: the build at x itself.

    Count, scan and fill in one launch, which also keeps the positions of the build (``x_built_out``) and the lower
    bound its cells are counted from (``lo_out``, for :func:`cell_func`), and clears ``neighbour_count_out`` for
    :func:`build_list_kernel`. ``count`` (one entry per bucket) must be zero on entry
    and is left so: the scan clears it as it goes. Within a bucket the masses keep their index order;
    ``cell_start_out[b]`` is the first sorted mass of bucket b (its last entry: the number of masses). One thread
    and while loops: a ``range()`` loop over an array takes several times as long here, ``wp.utils.array_scan``
    too, and each launch or array operation avoided saves its fixed cost on the CPU (docs/benchmarks.md).
    """
    vec3 = vector_type(dtype)
    cell_of = cell_func(dtype)
    lower, upper = box_funcs(dtype)

    @wp.kernel(module="unique")
    def sort_cells(
        # Model:
        n: int,  # masses per copy
        gx: int,
        cell_rows: int,
        inv_width: vec3,  # 1 / cell width along x, y, z
        lead: dtype,  # steps the build may look ahead
        spread_limit: dtype,  # how far apart looking ahead may move two masses
        # State in:
        x_in: wp.array(dtype=vec3),
        v_in: wp.array(dtype=vec3),  # displacement per step
        # Scratch (zero in, zero out):
        count: wp.array(dtype=int),
        # Scratch:
        bucket: wp.array(dtype=int),
        # Out:
        x_built_out: wp.array(dtype=vec3),
        lo_out: wp.array(dtype=vec3),
        centre_out: wp.array(dtype=vec3),
        cell_out: wp.array(dtype=wp.vec4i),
        cell_start_out: wp.array(dtype=int),
        cell_sorted_out: wp.array(dtype=int),
        x_sorted_out: wp.array(dtype=vec3),
        neighbour_count_out: wp.array(dtype=int),
    ):
        masses = x_in.shape[0]
        buckets = count.shape[0]
        # How far to look ahead: two masses' displacements differ by at most twice the farthest from their box's
        # centre. (A NaN displacement counts in neither; h = lead when all agree.)
        v_lo = vec3(dtype(wp.inf))
        v_hi = vec3(dtype(-wp.inf))
        i = int(0)
        while i < masses:
            v = v_in[i]
            v_lo = lower(v_lo, v)
            v_hi = upper(v_hi, v)
            i += 1
        v_centre = dtype(0.5) * (v_lo + v_hi)
        far_sq = dtype(0.0)
        i = int(0)
        while i < masses:
            e = v_in[i] - v_centre
            far_sq = wp.where(wp.dot(e, e) > far_sq, wp.dot(e, e), far_sq)
            i += 1
        spread = dtype(2.0) * wp.sqrt(far_sq)
        h = wp.where(spread * lead > spread_limit, spread_limit / spread, lead)
        centre_out[0] = -h * v_centre
        centre_out[1] = -(h + dtype(1.0)) * v_centre
        # Cells counted from a lower bound of the positions, so that their indices are never negative.
        lo = vec3(dtype(wp.inf))
        i = int(0)
        while i < masses:
            p = x_in[i] + h * v_in[i]
            x_built_out[i] = p
            neighbour_count_out[i] = 0
            lo = lower(lo, p)
            i += 1
        lo_out[0] = lo
        copy = int(0)
        copy_end = n
        i = int(0)
        while i < masses:
            if i == copy_end:
                copy += 1
                copy_end += n
            c = cell_of(x_built_out[i], lo, inv_width, gx, copy)
            b = row_base(c[1], c[2], copy, gx, cell_rows) + c[0]
            cell_out[i] = c
            bucket[i] = b
            count[b] = count[b] + 1
            i += 1
        # Inclusive scan: each bucket's end, which the fill below counts down to its start.
        total = int(0)
        b = int(0)
        while b < buckets:
            total += count[b]
            count[b] = 0
            cell_start_out[b] = total
            b += 1
        cell_start_out[buckets] = total
        i = masses - 1
        while i >= 0:  # backwards, so that each bucket keeps its masses in index order
            b = bucket[i]
            k = cell_start_out[b] - 1
            cell_start_out[b] = k
            cell_sorted_out[k] = i
            x_sorted_out[k] = x_built_out[i]
            i -= 1

    return sort_cells


@functools.cache
def build_list_kernel(dtype, capacity: int, found_capacity: int = FOUND_CAPACITY):
    """Kernel listing the pairs within ``radius`` at their lower mass index, grid neighbours left out.

    One thread per sorted position (see :func:`sort_cells_kernel`); each finds the pairs of its half shell, up to
    ``found_capacity`` of them without a branch per candidate. The first ``capacity`` pairs of a mass are listed;
    ``count_out`` (which must start at zero) counts all of them.
    """
    vec3 = vector_type(dtype)
    found_vec = wp.types.vector(found_capacity + 1, dtype=int)  # one more slot, for the candidates after a full one
    spans_vec = wp.types.vector(10, dtype=int)  # [begin, end) of the five ranges of the half shell

    @wp.func
    def add_pair(neighbours_out: wp.array2d(dtype=int), count_out: wp.array(dtype=int), i: int, stencil: wp.vec4i,
                 j: int):
        # Lists the pair (i, j) at its lower mass, unless j is one of i's stencil pairs (``stencil``: the masses
        # (x +- 1, y), (x, y +- 1) of i, -1 where there is none). Without a branch on the stencil test, which a
        # crumpled cloth makes unpredictable: a stencil pair is written to the next free slot too, but not
        # counted, so the next pair takes the slot.
        a = wp.min(i, j)
        skip = wp.where(j == stencil[0], 1, 0) | wp.where(j == stencil[1], 1, 0) | wp.where(j == stencil[2], 1, 0)
        skip = skip | wp.where(j == stencil[3], 1, 0)
        k = count_out[a]
        if k < wp.static(capacity):
            neighbours_out[a, k] = wp.max(i, j)
        count_out[a] = k + 1 - skip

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
        # Its stencil pairs, worked out first: the division then overlaps the candidate loops rather than following
        # them.
        px = i % nw
        stencil = wp.vec4i(i + nw, i - nw, wp.where(px != nw - 1, i + 1, -1), wp.where(px != 0, i - 1, -1))
        p = x_sorted[s]
        c = cell[i]
        r2 = radius * radius
        # Without branches in the candidate loop: in a crumpled cloth a candidate is within the radius too often
        # and too irregularly for a branch to be predicted (faster there, and no slower on a flat cloth:
        # docs/benchmarks.md).
        # Each candidate is written to the next free slot, which only the ones within the radius take (once the
        # slots are full, candidates go to a spare slot and the count tells that they overflowed). All five ranges
        # are looked up before the first loop, so that their loads overlap rather than each waiting for the
        # mispredicted end of the loop before it.
        spans = spans_vec()
        for r in range(5):
            span = half_shell_range(cell_start, c, s, r, gx, cell_rows)
            spans[2 * r] = span[0]
            spans[2 * r + 1] = span[1]
        found = found_vec()
        count = int(0)
        for r in range(5):
            k = spans[2 * r]
            end = spans[2 * r + 1]
            while k < end:  # a while loop: range() steps either way, which costs instructions here
                d = p - x_sorted[k]
                found[wp.min(count, wp.static(found_capacity))] = k
                count += wp.where(wp.dot(d, d) < r2, 1, 0)
                k += 1
        if count <= wp.static(found_capacity):
            q = int(0)
            while q < count:
                add_pair(neighbours_out, count_out, i, stencil, cell_sorted[found[q]])
                q += 1
        else:  # more pairs than slots: go over the candidates again and list each pair as it is found
            for r in range(5):
                k = spans[2 * r]
                end = spans[2 * r + 1]
                while k < end:
                    d = p - x_sorted[k]
                    if wp.dot(d, d) < r2:
                        add_pair(neighbours_out, count_out, i, stencil, cell_sorted[k])
                    k += 1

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
        i = int(0)
        row = int(0)
        while row < rows:
            row_start_out[row] = k
            row_end = i + nw
            while i < row_end:
                count = neighbour_count[i]
                over = count > wp.static(capacity)
                listed = wp.where(over, 1, count)
                # The first slots whatever the count (without a branch on it; what lies past the mass's pairs is
                # overwritten by the next mass's, or lies past the end), the rest one by one.
                for q in range(wp.static(min(capacity, FLAT_SLOTS))):
                    pairs_out[k + q] = wp.vec2i(i, wp.where(over, -1, neighbours[i, q]))
                q = int(wp.static(min(capacity, FLAT_SLOTS)))
                while q < listed:
                    pairs_out[k + q] = wp.vec2i(i, neighbours[i, q])
                    q += 1
                k += listed
                i += 1
            row += 1
        row_start_out[rows] = k

    return flatten_list
