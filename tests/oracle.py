"""Plain-NumPy reference implementation (test oracle) of the CS184 ClothSim semantics.

Independent of Warp on purpose: tests run the Warp kernels and this module on the same inputs and compare.
Everything is float64; positions are (N, 3) arrays with point index i = y * nw + x.

Where CS184 updates masses in place (self-collision, Provot), which makes the result depend on the loop order,
this oracle uses the order-independent form the Warp kernels implement: every correction is computed from one
snapshot of the positions, and a mass corrected several times moves by the mean of its corrections.
"""

from __future__ import annotations

import numpy as np

STRUCTURAL, SHEARING, BENDING = 0, 1, 2
BENDING_KS_SCALE = 0.2  # CS184 bending springs are weaker: ks_eff = 0.2 * ks
SURFACE_OFFSET = 1e-4  # a mass crossing the plane is put this far back on the side it came from
PROVOT_MAX_STRETCH = 1.1  # Provot: a spring may be at most 10% longer than its rest length after a step
PROVOT_WEIGHT_RAMP = 0.005  # a spring counts in the mean of the corrections from 0.5% below its limit

# (dx, dy, kind) of the springs each mass (x, y) gets towards (x + dx, y + dy), in CS184 order.
_SPRING_OFFSETS = (
    (-1, 0, STRUCTURAL),
    (0, -1, STRUCTURAL),
    (-1, -1, SHEARING),
    (1, -1, SHEARING),
    (-2, 0, BENDING),
    (0, -2, BENDING),
)


def _pinned_mask(scene) -> np.ndarray:
    mask = np.zeros(scene.cloth.num_points, dtype=bool)
    mask[list(scene.cloth.pinned_indices)] = True
    return mask


def _unit(v: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Rows of v divided by their lengths; callers only use rows with length > 0."""
    return v / np.where(length > 0, length, 1.0)[:, None]


def grid_positions(scene) -> np.ndarray:
    c = scene.cloth
    nw, nh = c.num_width_points, c.num_height_points
    n = nw * nh
    ys, xs = np.divmod(np.arange(n), nw)
    # A single column (or row) has no spacing; CS184 would divide by zero, we put it at 0.
    u = xs / (nw - 1) * c.width if nw > 1 else np.zeros(n)
    v = ys / (nh - 1) * c.height if nh > 1 else np.zeros(n)
    pos = np.empty((n, 3))
    pos[:, 0] = u
    if c.orientation == 0:  # horizontal: xz-plane at y = 1
        pos[:, 1] = 1.0
        pos[:, 2] = v
    else:  # vertical: xy-plane, with a tiny random z so the cloth can buckle out of the plane
        pos[:, 1] = v
        pos[:, 2] = np.random.default_rng(scene.simulation.seed).uniform(-0.001, 0.001, size=n)
    return pos


def build_springs(scene, positions):
    """All springs (enabled or not: Provot uses them all), in CS184 order; rest length = initial distance."""
    nw, nh = scene.cloth.num_width_points, scene.cloth.num_height_points
    a, b, kind = [], [], []
    for y in range(nh):
        for x in range(nw):
            for dx, dy, k in _SPRING_OFFSETS:
                ox, oy = x + dx, y + dy
                if 0 <= ox < nw and 0 <= oy < nh:
                    a.append(y * nw + x)
                    b.append(oy * nw + ox)
                    kind.append(k)
    a = np.array(a, dtype=np.int64)
    b = np.array(b, dtype=np.int64)
    kind = np.array(kind, dtype=np.int64)
    rest = np.linalg.norm(positions[a] - positions[b], axis=1)
    return a, b, kind, rest


def spring_forces(scene, x, springs) -> np.ndarray:
    c = scene.cloth
    a, b, kind, rest = springs
    m = c.mass_per_point
    forces = np.tile(m * np.asarray(scene.simulation.gravity, dtype=np.float64), (len(x), 1))
    enabled = np.array([c.enable_structural, c.enable_shearing, c.enable_bending])[kind]
    ks = np.where(kind == BENDING, BENDING_KS_SCALE * c.ks, c.ks)
    d = x[b] - x[a]
    length = np.linalg.norm(d, axis=1)
    use = enabled & (length > 0)  # a zero-length spring has no direction
    # Hooke: a stretched spring pulls a towards b, and b towards a with the opposite force.
    fa = (ks * (length - rest))[:, None] * _unit(d, length)
    np.add.at(forces, a[use], fa[use])
    np.add.at(forces, b[use], -fa[use])
    return forces


def verlet(scene, x, x_last, forces) -> np.ndarray:
    keep = 1.0 - scene.cloth.damping / 100.0  # damping is the percent of the velocity removed per step
    dt = scene.simulation.dt
    x_new = x + (keep * (x - x_last) + forces / scene.cloth.mass_per_point * dt * dt)
    pinned = _pinned_mask(scene)
    x_new[pinned] = x[pinned]
    return x_new


def self_collision(scene, x, chunk: int = 512) -> np.ndarray:
    """Brute force over all pairs (CS184 uses a spatial hash, which only limits whom it compares)."""
    if not scene.self_collision_active:
        return x.copy()
    reach = 2.0 * scene.cloth.thickness
    free = ~_pinned_mask(scene)
    total = np.zeros_like(x)
    count = np.zeros(len(x))
    sq = np.einsum("ij,ij->i", x, x)
    slack = 1e-9 + 1e-12 * sq.max()
    for start in range(0, len(x), chunk):
        stop = min(start + chunk, len(x))
        # Cheap (BLAS) squared distances only pick candidate pairs, with slack for rounding;
        # the exact test and push below use the exact differences.
        d2 = sq[start:stop, None] + sq[None, :] - 2.0 * x[start:stop] @ x.T
        ip, iq = np.nonzero(d2 < reach * reach + slack)
        ip += start
        d = x[ip] - x[iq]  # from q to p
        dist = np.linalg.norm(d, axis=1)
        hit = (dist > 0) & (dist < reach)  # dist > 0 also excludes p itself
        ip, d, dist = ip[hit], d[hit], dist[hit]
        # Each close q pushes p away from it by the overlap (reach - dist).
        np.add.at(total, ip, ((reach - dist) / dist)[:, None] * d)
        np.add.at(count, ip, 1.0)
    move = free & (count > 0)
    out = x.copy()
    out[move] += total[move] / count[move, None] / scene.simulation.simulation_steps
    return out


def friction_at(scene, friction: float, depth: np.ndarray) -> np.ndarray:
    """The friction met at penetration ``depth``: CS184's, all of it, unless the scene ramps it in over a depth."""
    ramp = scene.simulation.friction_ramp
    if ramp == 0.0:
        return np.full_like(depth, friction)
    t = np.clip(depth / ramp, 0.0, 1.0)
    return friction * t * t * (3.0 - 2.0 * t)


def collide_sphere(scene, x, x_last) -> np.ndarray:
    s = scene.sphere
    o = np.asarray(s.origin, dtype=np.float64)
    d = x - o
    dist = np.linalg.norm(d, axis=1)
    # dist == 0 (a mass exactly at the centre) has no outward direction: left alone rather than NaN.
    hit = ~_pinned_mask(scene) & (dist < s.radius) & (dist > 0)
    target = o + s.radius * _unit(d, dist)
    out = x.copy()
    keep = 1.0 - friction_at(scene, s.friction, s.radius - dist)
    out[hit] = x_last[hit] + keep[hit, None] * (target[hit] - x_last[hit])
    return out


def collide_plane(scene, x, x_last) -> np.ndarray:
    pl = scene.plane
    point = np.asarray(pl.point, dtype=np.float64)
    n = np.asarray(pl.normal, dtype=np.float64)
    cur = (x - point) @ n
    prev = (x_last - point) @ n
    # A crossing: the signed distance changed sign (or the mass came from exactly on the plane).
    hit = ~_pinned_mask(scene) & (cur != 0) & (cur * prev <= 0)
    # CS184's 1e-4 holds at its own substep of 1/2700 s; warpcloth scales it with dt (see kernels/collide.py).
    offset = SURFACE_OFFSET * scene.simulation.dt * 2700.0
    side = np.where(prev >= 0, offset, -offset)
    target = x - cur[:, None] * n + side[:, None] * n  # projected onto the plane, nudged back to `prev`'s side
    out = x.copy()
    keep = 1.0 - friction_at(scene, pl.friction, np.abs(cur))
    out[hit] = x_last[hit] + keep[hit, None] * (target[hit] - x_last[hit])
    return out


def provot(scene, x, springs) -> np.ndarray:
    a, b, _kind, rest = springs
    pinned = _pinned_mask(scene)
    d = x[b] - x[a]
    length = np.linalg.norm(d, axis=1)
    excess = length - PROVOT_MAX_STRETCH * rest
    over = excess > 0
    u = _unit(d, length)  # from a towards b
    pa, pb = pinned[a], pinned[b]
    # Share of the excess each end takes: half each if both free, all of it for the free end of a pinned pair.
    share_a = np.where(pb, 1.0, 0.5)
    share_b = np.where(pa, 1.0, 0.5)
    # Each spring's weight in the divisor of the mean: 3t^2 - 2t^3 of how far it is into the last 0.5% below its limit.
    t = np.clip(1.0 + excess / (PROVOT_WEIGHT_RAMP * PROVOT_MAX_STRETCH * rest), 0.0, 1.0)
    weight = t * t * (3.0 - 2.0 * t)
    total = np.zeros_like(x)
    weights = np.zeros(len(x))
    excess = np.where(over, excess, 0.0)
    np.add.at(total, a[~pa], (share_a * excess)[~pa, None] * u[~pa])
    np.add.at(weights, a[~pa], weight[~pa])
    np.add.at(total, b[~pb], -(share_b * excess)[~pb, None] * u[~pb])
    np.add.at(weights, b[~pb], weight[~pb])
    # Mean, not sum, of the corrections, its divisor the summed weights but at least 1 (continuous in x).
    return x + total / np.maximum(weights, 1.0)[:, None]


def hold_outside_sphere(scene, x) -> np.ndarray:
    """Free masses inside the sphere moved radially onto it (no friction): what keeps Provot, which runs after the
    contact, from pulling masses into the sphere."""
    s = scene.sphere
    o = np.asarray(s.origin, dtype=np.float64)
    d = x - o
    dist = np.linalg.norm(d, axis=1)
    hit = ~_pinned_mask(scene) & (dist < s.radius) & (dist > 0)
    out = x.copy()
    out[hit] = (o + s.radius * _unit(d, dist))[hit]
    return out


def step(scene, x, x_last, springs):
    """One substep; returns (new positions, new last positions = the pre-step positions)."""
    x_new = verlet(scene, x, x_last, spring_forces(scene, x, springs))
    x_new = self_collision(scene, x_new)
    if scene.plane is not None:
        x_new = collide_plane(scene, x_new, x)
    if scene.sphere is not None:
        x_new = collide_sphere(scene, x_new, x)
    x_new = provot(scene, x_new, springs)
    if scene.sphere is not None:
        x_new = hold_outside_sphere(scene, x_new)
    return x_new, x


def rollout(scene, steps: int) -> np.ndarray:
    x = grid_positions(scene)
    springs = build_springs(scene, x)
    x_last = x.copy()
    for _ in range(steps):
        x, x_last = step(scene, x, x_last, springs)
    return x
