"""Warp kernels of the grid Eikonal solver ``S(x) |grad T(x)| = 1`` (see :mod:`pcntf_warp.eikonal`).

Everything here works on *padded, flattened* grids: a field of shape ``[ny, nx]`` is stored as
``[(ny + 2 PAD) * (nx + 2 PAD)]`` with ``PAD`` ghost cells on every side, so the stencil never needs a
bounds check. Cell ``[iy, ix]`` of the scene lives at flat index ``(iy + PAD) * stride + ix + PAD`` with
``stride = nx + 2 PAD``. Ghost cells hold ``T = inf`` and ``cost = inf``.

Two arrays describe a problem:

- ``T`` [s]: arrival time; ``inf`` where not (yet) reached.
- ``cost`` [s]: time to cross one cell, ``h / S`` with ``h`` the cell size [m] and ``S`` the speed [m/s];
  ``inf`` in blocked cells (obstacles, unknown space, ghost cells) and *negative* (``-h / S``) in frozen
  cells, whose ``T`` is set exactly at the source and never updated.

The discretisation is the Godunov upwind scheme of fast marching and fast sweeping: per axis the smaller of the
two neighbours is the upwind one, and the cell's value ``t`` is the largest root of
``sum_k alpha_k^2 (t - b_k)^2 = cost^2`` over the axes with ``b_k < t``. First order uses ``alpha = 1,
b = T[upwind]``; second order uses the one-sided three-point difference ``alpha = 3/2,
b = (4 T[upwind] - T[upwind 2]) / 3`` where the second upwind cell is known and not larger (as in second-order
fast marching), and falls back to first order otherwise.

One addition: cells near a convex obstacle corner (a grid vertex with one blocked cell of four; the fans are
built on the host, :mod:`pcntf_warp._src.eikonal.corners`) may also take the straight path from the corner,
``T(corner) + distance * cost``, with ``T(corner)`` from the corner's three free cells. That is where
shortest paths bend, and where the five-point stencil alone loses most of a cell per corner.

The module is compiled once (one Warp module), without Warp's automatic adjoints: the solver's gradient is
the hand-written :func:`adjoint_sweep` below.
"""

import warp as wp

# The solver differentiates the converged upwind system itself (adjoint_sweep); Warp's generated adjoints of
# these loops are never used, and skipping them halves the compile time.
wp.set_module_options({"enable_backward": False})

#: Ghost cells on each side of a padded grid (the second-order stencil reaches two cells).
PAD = 2

#: Slots per tile in the ``wake [slot, tile]`` array of :func:`sweep_tiles`: slot 0 is set by the tile itself,
#: slot ``1 + d`` by the neighbouring tile in direction ``d`` (see ``DIR_DX``).
WAKE_SLOTS = wp.constant(9)
#: The eight neighbour directions ``d``: -x, +x, -y, +y, (-x,-y), (+x,-y), (-x,+y), (+x,+y).
vec8i = wp.types.vector(length=8, dtype=wp.int32)
DIR_DX = wp.constant(vec8i(-1, 1, 0, 0, -1, 1, -1, 1))
DIR_DY = wp.constant(vec8i(0, 0, -1, 1, -1, -1, 1, 1))
#: Index of the opposite direction.
DIR_OPPOSITE = wp.constant(vec8i(1, 0, 3, 2, 7, 6, 5, 4))
#: ``1 / sqrt(2)``: the rotated stencil at a corner has spacing ``h / sqrt(2)``.
INV_SQRT2 = wp.constant(0.70710678118654752)


@wp.struct
class CornerFans:
    """Convex obstacle corners and the cells that may take the straight path from them (built on the host by
    ``pcntf_warp._src.eikonal.corners``; indices are padded flat cells)."""

    fan: wp.array[wp.int32]  # per cell: (first entry << 4) | entry count, or -1 outside every fan
    fan_corner: wp.array[wp.int32]  # per entry: its corner
    fan_dist: wp.array[wp.float32]  # per entry: distance from the corner [cells]
    corners: wp.array2d[wp.int32]  # per corner: its two side cells and its diagonal cell
    corner_wake: wp.array[wp.uint8]  # per cell: bit d set where the tile in direction d reads it through a fan


@wp.struct
class TileSweep:
    """The tiling and the stopping rule of :func:`sweep_tiles`."""

    nx: int  # grid cells along x
    ny: int
    stride: int  # padded row length
    tile: int  # tile side [cells]
    tiles_x: int
    tiles_y: int
    order: int  # upwind order, 1 or 2
    tol: float  # a change below tol * cost does not count [-]
    max_sweeps: int  # sweeps per visit before the tile re-queues itself


@wp.func
def upwind_axis(T: wp.array[wp.float32], k: int, step: int, order: int):
    """Upwind data of cell ``k`` along the axis whose neighbours are ``k -/+ step``.

    Returns ``(alpha, b, k1, k2, second)``: the stencil coefficient [-], the upwind value ``b`` [s], the flat
    indices of the first and second upwind cells, and 1 if the second-order difference is used.
    """
    t_minus = T[k - step]
    t_plus = T[k + step]
    k1 = k - step
    k2 = k - 2 * step
    m1 = t_minus
    if t_plus < t_minus:
        k1 = k + step
        k2 = k + 2 * step
        m1 = t_plus
    alpha = float(1.0)
    b = m1
    second = int(0)
    if order == 2 and m1 < wp.inf:
        m2 = T[k2]
        # Only a monotone upwind pair (m2 <= m1) gives a consistent one-sided difference.
        if m2 <= m1:
            alpha = 1.5
            b = (4.0 * m1 - m2) / 3.0
            second = 1
    return alpha, b, k1, k2, second


@wp.func
def solve_local(ax: float, bx: float, ay: float, by: float, c: float):
    """Largest root ``t`` of ``sum alpha_k^2 (t - b_k)^2 = c^2`` over the axes with ``b_k < t``.

    Returns ``(t, use_x, use_y)`` with ``use_*`` = 1 where that axis enters the solution. ``alpha`` is 1 or
    3/2, so the divisions are multiplications by constants (they sit on the sweep's critical path).
    """
    a1 = ax
    b1 = bx
    a2 = ay
    b2 = by
    swapped = int(0)
    if by < bx:
        a1 = ay
        b1 = by
        a2 = ax
        b2 = bx
        swapped = 1
    inv_a1 = float(1.0)
    if a1 > 1.0:
        inv_a1 = 2.0 / 3.0
    t = b1 + c * inv_a1
    both = int(0)
    if t > b2:
        # Both axes are upwind. Writing the discriminant as A c^2 - a1^2 a2^2 (b1 - b2)^2 avoids the
        # cancellation of B^2 - A C, and t > b2 guarantees it is positive.
        q1 = a1 * a1
        q2 = a2 * a2
        A = q1 + q2
        inv_A = float(0.5)  # A is 2, 3.25 or 4.5
        if A > 4.0:
            inv_A = 1.0 / 4.5
        elif A > 3.0:
            inv_A = 1.0 / 3.25
        db = b1 - b2
        disc = A * c * c - q1 * q2 * db * db
        t = (q1 * b1 + q2 * b2 + wp.sqrt(wp.max(disc, 0.0))) * inv_A
        both = 1
    use_x = int(1)
    use_y = both
    if swapped == 1:
        use_x = both
        use_y = 1
    return t, use_x, use_y


@wp.func
def corner_time(T: wp.array[wp.float32], cost: wp.array[wp.float32],
                corners: wp.array2d[wp.int32], q: int):
    """Arrival time [s] at the convex obstacle corner ``q`` (a grid vertex with one blocked cell of four).

    ``corners[q]`` holds the padded indices of its two side cells and of the diagonal cell, which sit at
    ``h / sqrt(2)`` from the corner along two orthogonal diagonals (the side cells on one, the diagonal cell
    and the blocked cell on the other): the first-order Godunov update on that rotated stencil, exact for a
    locally planar front. Returns ``(t, k_side, k_diag, use_side, use_diag, c_rot)`` for the adjoint.
    """
    k_side = corners[q, 0]
    t_side = T[k_side]
    k_other = corners[q, 1]
    if T[k_other] < t_side:
        k_side = k_other
        t_side = T[k_other]
    k_diag = corners[q, 2]
    c_rot = wp.abs(cost[k_diag]) * INV_SQRT2
    t, use_side, use_diag = solve_local(1.0, t_side, 1.0, T[k_diag], c_rot)
    return t, k_side, k_diag, use_side, use_diag, c_rot


@wp.func
def local_update(T: wp.array[wp.float32], cost: wp.array[wp.float32], k: int, stride: int, c: float,
                 order: int, fans: CornerFans):
    """New value of cell ``k`` (crossing time ``c`` [s]) from its current neighbours.

    The Godunov update, or, for a cell in the fan of a convex obstacle corner, the straight path from the
    corner if that is earlier: ``T(corner) + distance * c``. Corners are where shortest paths bend; without
    this the cells around a corner inherit an error of most of a cell, which every later corner adds to.
    Returns ``(t, e)`` with ``e`` the winning fan entry, or -1 for the Godunov update.
    """
    ax, bx, kx1, kx2, sx = upwind_axis(T, k, 1, order)
    ay, by, ky1, ky2, sy = upwind_axis(T, k, stride, order)
    t, use_x, use_y = solve_local(ax, bx, ay, by, c)
    best = int(-1)
    f = fans.fan[k]
    if f >= 0:
        start = f >> 4
        for e in range(start, start + (f & 15)):
            tc, k_side, k_diag, use_side, use_diag, c_rot = corner_time(T, cost, fans.corners, fans.fan_corner[e])
            via = tc + fans.fan_dist[e] * c
            if via < t:
                t = via
                best = e
    return t, best


@wp.func
def sweep_flips(s: int, flip_x0: int, flip_y0: int, x_first: int):
    """Sweep direction of sweep ``s`` of a tile visit: ``(flip_x, flip_y)``, 1 meaning decreasing index.

    The first sweep goes in the direction ``(flip_x0, flip_y0)`` the new information came from; the next
    ones cycle through the other three, flipping one axis at a time, ``y`` first when ``x_first`` (the
    information came across an x side, so its x direction is known).
    """
    d = s % 4
    pa = int(0)
    pb = int(0)
    if d == 1 or d == 2:
        pa = 1
    if d >= 2:
        pb = 1
    px = pa
    py = pb
    if x_first == 1:
        px = pb
        py = pa
    return flip_x0 ^ px, flip_y0 ^ py


@wp.func
def wake_neighbour(wake: wp.array2d[wp.float32], tx: int, ty: int, tiles_x: int, tiles_y: int, d: int,
                   t: float):
    """Wake the tile in direction ``d`` of tile ``(tx, ty)`` for a new value ``t`` [s] it may read."""
    nbx = tx + DIR_DX[d]
    nby = ty + DIR_DY[d]
    if nbx >= 0 and nbx < tiles_x and nby >= 0 and nby < tiles_y:
        # The neighbour sees this tile in the opposite direction; only this tile writes that slot.
        slot = 1 + DIR_OPPOSITE[d]
        nb = nby * tiles_x + nbx
        wake[slot, nb] = wp.min(wake[slot, nb], t)


@wp.func
def visit_directions(wake: wp.array2d[wp.float32], t_id: int):
    """Where the new information of a tile visit comes from, read from (and clearing) the tile's wake slots:
    ``(flip_x0, flip_y0, x_first)`` for :func:`sweep_flips`."""
    from_xmin = int(0)
    from_xmax = int(0)
    from_ymin = int(0)
    from_ymax = int(0)
    for d in range(8):
        if wake[1 + d, t_id] < wp.inf:
            if DIR_DX[d] < 0:
                from_xmin = 1
            if DIR_DX[d] > 0:
                from_xmax = 1
            if DIR_DY[d] < 0:
                from_ymin = 1
            if DIR_DY[d] > 0:
                from_ymax = 1
    for w in range(WAKE_SLOTS):
        wake[w, t_id] = wp.inf
    # Information from x-min travels towards +x (no flip), from x-max towards -x.
    flip_x0 = int(0)
    if from_xmax == 1 and from_xmin == 0:
        flip_x0 = 1
    flip_y0 = int(0)
    if from_ymax == 1 and from_ymin == 0:
        flip_y0 = 1
    x_first = int(0)
    if (from_xmin + from_xmax) > 0 and (from_ymin + from_ymax) == 0:
        x_first = 1
    return flip_x0, flip_y0, x_first


@wp.func
def wake_readers(T: wp.array[wp.float32], fans: CornerFans, wake: wp.array2d[wp.float32], sw: TileSweep,
                 k: int, i: int, j: int, wx: int, wy: int, tx: int, ty: int, t: float):
    """After cell ``k`` (tile-local ``(i, j)`` in a ``wx x wy`` tile ``(tx, ty)``) was lowered to ``t`` [s], wake
    the neighbouring tiles that read it: across a side only if ``t`` can be upwind for the cell across it, and
    every tile that reads it through a corner fan."""
    band = sw.order  # how far from a side a cell is still read by the neighbouring tile's stencil
    if i < band:
        if t < T[k - i - 1]:
            wake_neighbour(wake, tx, ty, sw.tiles_x, sw.tiles_y, 0, t)
    if i >= wx - band:
        if t < T[k + wx - i]:
            wake_neighbour(wake, tx, ty, sw.tiles_x, sw.tiles_y, 1, t)
    if j < band:
        if t < T[k - (j + 1) * sw.stride]:
            wake_neighbour(wake, tx, ty, sw.tiles_x, sw.tiles_y, 2, t)
    if j >= wy - band:
        if t < T[k + (wy - j) * sw.stride]:
            wake_neighbour(wake, tx, ty, sw.tiles_x, sw.tiles_y, 3, t)
    cw = int(fans.corner_wake[k])
    if cw != 0:
        for d in range(8):
            if (cw >> d) & 1 != 0:
                wake_neighbour(wake, tx, ty, sw.tiles_x, sw.tiles_y, d, t)


@wp.func
def sweep_tile_once(T: wp.array[wp.float32], cost: wp.array[wp.float32], fans: CornerFans,
                    wake: wp.array2d[wp.float32], sw: TileSweep, tx: int, ty: int, flip_x: int, flip_y: int):
    """One Gauss-Seidel sweep of tile ``(tx, ty)`` in direction ``(flip_x, flip_y)``; returns whether a cell
    changed by more than ``tol * cost`` and the earliest such new value [s]."""
    x0 = tx * sw.tile
    y0 = ty * sw.tile
    wx = wp.min(x0 + sw.tile, sw.nx) - x0
    wy = wp.min(y0 + sw.tile, sw.ny) - y0
    changed = int(0)
    t_last = float(wp.inf)
    # Anti-diagonal order: the cells of one diagonal do not depend on each other, so the CPU can overlap their
    # updates; the result is identical to a row-by-row sweep in the same direction.
    for dd in range(wx + wy - 1):
        for ii in range(wp.max(0, dd - wy + 1), wp.min(dd, wx - 1) + 1):
            i = ii
            if flip_x == 1:
                i = wx - 1 - ii
            j = dd - ii
            if flip_y == 1:
                j = wy - 1 - j
            k = (y0 + j + PAD) * sw.stride + x0 + PAD + i
            c = cost[k]
            if c > 0.0 and c < wp.inf:
                t, e = local_update(T, cost, k, sw.stride, c, sw.order, fans)
                old = T[k]
                if t != old:
                    T[k] = t
                    if wp.abs(old - t) > sw.tol * c:
                        changed = 1
                        t_last = wp.min(t_last, t)
                        wake_readers(T, fans, wake, sw, k, i, j, wx, wy, tx, ty, t)
    return changed, t_last


@wp.kernel
def sweep_tiles(
    T: wp.array[wp.float32],
    cost: wp.array[wp.float32],
    fans: CornerFans,
    tiles: wp.array[wp.int32],
    offset: int,
    wake: wp.array2d[wp.float32],
    sweeps: wp.array[wp.int32],
    sw: TileSweep,
):
    """Gauss-Seidel fast sweeping inside each listed tile, one tile per thread.

    Tile ``tiles[offset + tid]`` covers ``tile x tile`` cells. The thread sweeps it in alternating orders
    until one whole sweep changes no cell by more than ``tol * cost`` (the tile is then at the fixed point of
    the scheme given its neighbours), or ``max_sweeps`` sweeps were made (the tile wakes itself again).

    ``wake[:, tile]`` (``WAKE_SLOTS`` per tile, ``inf`` = no reason) says why and from when a tile is pending:
    slot 0 is set by the tile itself, slot ``1 + d`` by its neighbour in direction ``d``, each holding the
    earliest new value [s] that the writer produced for it. A tile wakes a neighbour when it lowered a cell
    that the neighbour reads below the value of the neighbour's cell across the shared side (so the new value
    can be upwind there), or a corner cell (``corner_wake`` holds, per cell, the directions of the tiles whose
    cells read it through a corner fan). The scheduler uses the times to process tiles roughly in the order
    the front reaches them. The first sweep of a visit goes in the direction the information came from.

    Callers must list tiles of one colour of a 2 x 2 colouring per launch: such tiles are two tiles apart and
    share no stencil (tiles are larger than the corner fans), and every wake slot has a single writer, so
    concurrent launches are race-free and the result does not depend on the thread count. ``sweeps[tile]``
    counts the sweeps made (for the solver's statistics).
    """
    tid = wp.tid()
    t_id = tiles[offset + tid]
    ty = t_id // sw.tiles_x
    tx = t_id - ty * sw.tiles_x
    flip_x0, flip_y0, x_first = visit_directions(wake, t_id)
    converged = int(0)
    t_last = float(wp.inf)  # earliest value changed in the last sweep
    done = int(0)
    for s in range(sw.max_sweeps):
        flip_x, flip_y = sweep_flips(s, flip_x0, flip_y0, x_first)
        done += 1
        changed, t_last = sweep_tile_once(T, cost, fans, wake, sw, tx, ty, flip_x, flip_y)
        if changed == 0:
            converged = 1
            break
    sweeps[t_id] = sweeps[t_id] + done
    if converged == 0:
        wake[0, t_id] = t_last


@wp.kernel
def adjoint_sweep(
    T: wp.array[wp.float32],
    cost: wp.array[wp.float32],
    fans: CornerFans,
    order_desc: wp.array[wp.int32],
    stride: int,
    h: float,
    order: int,
    lam: wp.array[wp.float64],
    grad_speed: wp.array[wp.float64],
):
    """Reverse-mode sweep of the converged upwind system, launched with ``dim = 1``.

    ``lam`` enters holding ``dJ/dT`` and leaves holding the adjoint ``lambda = (I - W^T)^-1 dJ/dT`` of the
    linear system ``dT = W dT + (dT/dS)_local dS`` obtained by differentiating every cell's local equation
    (the Godunov update, or the corner-fan path that won in :func:`local_update`). Cells are visited in
    decreasing ``T`` (``order_desc`` holds padded flat indices): a cell only depends on upwind cells with
    smaller ``T``, so its ``lambda`` is final when it is visited and is pushed to its upwind cells.
    ``grad_speed[k]`` [s^2/m] accumulates ``dJ/dS_k``. Frozen source cells are skipped here (the caller adds
    their exact-initialisation terms).
    """
    for n in range(order_desc.shape[0]):
        k = order_desc[n]
        c = cost[k]
        lk = lam[k]
        if c > 0.0 and c < wp.inf and lk != 0.0:
            tk = T[k]
            s = h / c
            t, e = local_update(T, cost, k, stride, c, order, fans)
            if e >= 0:
                # T_k = T_corner + d c_k: the corner time is a rotated first-order Godunov update.
                tc, k_side, k_diag, use_side, use_diag, c_rot = corner_time(T, cost, fans.corners, fans.fan_corner[e])
                d = fans.fan_dist[e]
                grad_speed[k] = grad_speed[k] + lk * wp.float64(-d * c / s)  # d c_k / d S_k = -c_k / S_k
                g_side = float(0.0)
                g_diag = float(0.0)
                if use_side == 1:
                    g_side = tc - T[k_side]
                if use_diag == 1:
                    g_diag = tc - T[k_diag]
                den = g_side + g_diag
                if den > 0.0:
                    lam[k_side] = lam[k_side] + lk * wp.float64(g_side / den)
                    lam[k_diag] = lam[k_diag] + lk * wp.float64(g_diag / den)
                    # dtc/dc_rot = c_rot / den and dc_rot/dS_diag = -c_rot / S_diag.
                    s_diag = h / wp.abs(cost[k_diag])
                    grad_speed[k_diag] = grad_speed[k_diag] + lk * wp.float64(-(c_rot * c_rot / s_diag) / den)
            else:
                ax, bx, kx1, kx2, sx = upwind_axis(T, k, 1, order)
                ay, by, ky1, ky2, sy = upwind_axis(T, k, stride, order)
                t2, use_x, use_y = solve_local(ax, bx, ay, by, c)
                # F(t) = sum_k alpha_k^2 (t - b_k)^2 - c^2 = 0; dF/dt / 2 = sum_k alpha_k^2 (t - b_k).
                gx = float(0.0)
                gy = float(0.0)
                if use_x == 1:
                    gx = ax * ax * (tk - bx)
                if use_y == 1:
                    gy = ay * ay * (tk - by)
                half_dfdt = gx + gy
                if half_dfdt > 0.0:
                    # dF/dS / 2 = h^2 / S^3 = c^2 / S, so dt/dS = -(c^2 / S) / half_dfdt.
                    grad_speed[k] = grad_speed[k] + lk * wp.float64(-(c * c / s) / half_dfdt)
                    if use_x == 1:
                        wx = lk * wp.float64(gx / half_dfdt)
                        if sx == 1:
                            lam[kx1] = lam[kx1] + wx * wp.float64(4.0 / 3.0)
                            lam[kx2] = lam[kx2] - wx * wp.float64(1.0 / 3.0)
                        else:
                            lam[kx1] = lam[kx1] + wx
                    if use_y == 1:
                        wy = lk * wp.float64(gy / half_dfdt)
                        if sy == 1:
                            lam[ky1] = lam[ky1] + wy * wp.float64(4.0 / 3.0)
                            lam[ky2] = lam[ky2] - wy * wp.float64(1.0 / 3.0)
                        else:
                            lam[ky1] = lam[ky1] + wy


@wp.func
def bilinear_corners(T: wp.array[wp.float32], p: wp.vec2, origin: wp.vec2, h: float, nx: int, ny: int,
                     stride: int):
    """Bilinear stencil of world point ``p`` [m]: ``(k00, tx, ty, inside)``.

    ``k00`` is the padded flat index of the lower-left of the four surrounding cell centres and ``(tx, ty)``
    in [0, 1] the position between them; ``inside`` is 0 when ``p`` lies outside the grid or in a cell with
    ``T = inf`` (blocked or unreachable).
    """
    u = (p[0] - origin[0]) / h
    v = (p[1] - origin[1]) / h
    inside = int(1)
    if u < 0.0 or v < 0.0 or u >= float(nx) or v >= float(ny):
        inside = 0
    cx = wp.clamp(int(wp.floor(u)), 0, nx - 1)
    cy = wp.clamp(int(wp.floor(v)), 0, ny - 1)
    if T[(cy + PAD) * stride + cx + PAD] == wp.inf:
        inside = 0
    fu = u - 0.5
    fv = v - 0.5
    ix0 = int(wp.floor(fu))
    iy0 = int(wp.floor(fv))
    tx = wp.clamp(fu - float(ix0), 0.0, 1.0)
    ty = wp.clamp(fv - float(iy0), 0.0, 1.0)
    # The ghost layer is 2 cells deep, so corners at -1 or n are valid (inf) cells.
    ix0 = wp.clamp(ix0, -1, nx - 1)
    iy0 = wp.clamp(iy0, -1, ny - 1)
    k00 = (iy0 + PAD) * stride + ix0 + PAD
    return k00, tx, ty, inside


@wp.func
def extrapolated(T: wp.array[wp.float32], k_near: int, k_far: int, weight: float, out: wp.array[wp.float64],
                 splat: int):
    """Linear extrapolation ``2 T[near] - T[far]`` one cell past ``near`` (``T[near]`` alone if ``far`` is not
    reached); with ``splat``, adds ``weight`` times its derivative to ``out`` instead of reading it."""
    t_near = T[k_near]
    t_far = T[k_far]
    if t_far < wp.inf:
        if splat == 1:
            wp.atomic_add(out, k_near, wp.float64(2.0 * weight))
            wp.atomic_add(out, k_far, wp.float64(-weight))
        return 2.0 * t_near - t_far
    if splat == 1:
        wp.atomic_add(out, k_near, wp.float64(weight))
    return t_near


@wp.func
def corner_value(T: wp.array[wp.float32], k00: int, c: int, stride: int, weight: float,
                 out: wp.array[wp.float64], splat: int):
    """Value of corner ``c`` (bit 0: +x, bit 1: +y) of the bilinear stencil at ``k00``.

    A reached corner gives its own ``T``. An unreached one (obstacle, unknown, outside) is extrapolated from
    the reached corners next to it, linearly along the row and/or the column (the mean of both where both
    exist), else copied from the diagonal corner: so the interpolant keeps its slope up to a wall instead of
    flattening, and ``-grad T`` does not run along walls. With ``splat``, adds ``weight`` times the
    derivative of the value with respect to each cell to ``out`` instead.
    """
    cx = c % 2
    cy = c // 2
    k = k00 + cy * stride + cx
    if T[k] < wp.inf:
        if splat == 1:
            wp.atomic_add(out, k, wp.float64(weight))
        return T[k]
    sx = 1 - 2 * cx  # step from this corner to its row partner
    sy = (1 - 2 * cy) * stride  # and to its column partner
    row_ok = T[k + sx] < wp.inf
    col_ok = T[k + sy] < wp.inf
    value = float(0.0)
    if row_ok and col_ok:
        value = 0.5 * (extrapolated(T, k + sx, k + 2 * sx, 0.5 * weight, out, splat)
                       + extrapolated(T, k + sy, k + 2 * sy, 0.5 * weight, out, splat))
    elif row_ok:
        value = extrapolated(T, k + sx, k + 2 * sx, weight, out, splat)
    elif col_ok:
        value = extrapolated(T, k + sy, k + 2 * sy, weight, out, splat)
    else:
        value = T[k + sx + sy]
        if splat == 1:
            wp.atomic_add(out, k + sx + sy, wp.float64(weight))
    return value


@wp.func
def bilinear_weight(c: int, tx: float, ty: float):
    """Bilinear weight of corner ``c`` at ``(tx, ty)`` and its derivative with respect to ``(tx, ty)``."""
    wx = 1.0 - tx
    dwx = -1.0
    if c % 2 == 1:
        wx = tx
        dwx = 1.0
    wy = 1.0 - ty
    dwy = -1.0
    if c // 2 == 1:
        wy = ty
        dwy = 1.0
    return wx * wy, wp.vec2(dwx * wy, wx * dwy)


@wp.func
def sample_bilinear(T: wp.array[wp.float32], p: wp.vec2, origin: wp.vec2, h: float, nx: int, ny: int,
                    stride: int, sink: wp.array[wp.float64]):
    """``(T(p), grad T(p))``: the bilinear interpolant of the stencil's corner values (:func:`corner_value`)
    and its exact gradient [s/m]. ``(inf, 0)`` where ``bilinear_corners`` says the point is not inside a
    reached cell. ``sink`` is any float64 array (:func:`corner_value` only writes to it when splatting)."""
    k00, tx, ty, inside = bilinear_corners(T, p, origin, h, nx, ny, stride)
    if inside == 0:
        return float(wp.inf), wp.vec2(0.0, 0.0)
    value = float(0.0)
    grad = wp.vec2(0.0, 0.0)
    for c in range(4):
        v = corner_value(T, k00, c, stride, 0.0, sink, 0)
        w, dw = bilinear_weight(c, tx, ty)
        value += w * v
        grad += dw * (v / h)
    return value, grad


@wp.kernel
def sample_points(
    T: wp.array[wp.float32],
    points: wp.array[wp.vec2],
    origin: wp.vec2,
    h: float,
    nx: int,
    ny: int,
    stride: int,
    sink: wp.array[wp.float64],
    out_t: wp.array[wp.float32],
    out_grad: wp.array[wp.vec2],
):
    """Batched ``T`` [s] and ``grad T`` [s/m] at world points [m] (see :func:`sample_bilinear`)."""
    i = wp.tid()
    value, grad = sample_bilinear(T, points[i], origin, h, nx, ny, stride, sink)
    out_t[i] = value
    out_grad[i] = grad


@wp.kernel
def splat_points(
    T: wp.array[wp.float32],
    points: wp.array[wp.vec2],
    weights: wp.array[wp.float64],
    origin: wp.vec2,
    h: float,
    nx: int,
    ny: int,
    stride: int,
    out: wp.array[wp.float64],
):
    """Transpose of :func:`sample_points` for the values: ``out[k] += weights[i] * dT(points[i]) / dT[k]``."""
    i = wp.tid()
    k00, tx, ty, inside = bilinear_corners(T, points[i], origin, h, nx, ny, stride)
    if inside == 1:
        for c in range(4):
            w, dw = bilinear_weight(c, tx, ty)
            corner_value(T, k00, c, stride, float(weights[i]) * w, out, 1)


@wp.kernel
def trace_paths(
    T: wp.array[wp.float32],
    starts: wp.array[wp.vec2],
    goals: wp.array[wp.vec2],
    origin: wp.vec2,
    h: float,
    nx: int,
    ny: int,
    stride: int,
    step: float,
    max_steps: int,
    sink: wp.array[wp.float64],
    out_points: wp.array2d[wp.vec2],
    out_count: wp.array[wp.int32],
    out_reached: wp.array[wp.int32],
):
    """Follow ``-grad T`` from each start with steps of ``step`` [m] until within one step of a goal.

    ``out_points[i, :out_count[i]]`` is the path (start first, the reached goal last); ``out_reached[i]`` is
    1 on success, 0 if the walk started outside the reached region, stalled on a zero gradient, was cornered
    against obstacles or ran out of steps. A step that would enter a blocked cell slides along the wall.
    """
    i = wp.tid()
    p = starts[i]
    out_points[i, 0] = p
    count = int(1)
    reached = int(0)
    for s in range(max_steps):
        # Done when the nearest goal is within one step.
        best = float(wp.inf)
        best_g = p
        for g in range(goals.shape[0]):
            dist = wp.length(goals[g] - p)
            if dist < best:
                best = dist
                best_g = goals[g]
        if best <= step:
            if best > 0.0:
                out_points[i, count] = best_g
                count += 1
            reached = 1
            break
        value, grad = sample_bilinear(T, p, origin, h, nx, ny, stride, sink)
        gn = wp.length(grad)
        if value == wp.inf or gn == 0.0:
            break
        d = grad * (-step / gn)
        q = p + d
        t_q, g_q = sample_bilinear(T, q, origin, h, nx, ny, stride, sink)
        if t_q == wp.inf:
            # The step would enter a blocked cell (shortest paths graze walls and corners): slide along the
            # wall instead, keeping whichever axis component stays in reached cells and gets earlier.
            qx = p + wp.vec2(d[0], 0.0)
            qy = p + wp.vec2(0.0, d[1])
            t_x, g_x = sample_bilinear(T, qx, origin, h, nx, ny, stride, sink)
            t_y, g_y = sample_bilinear(T, qy, origin, h, nx, ny, stride, sink)
            q = qx
            t_q = t_x
            if t_y < t_x:
                q = qy
                t_q = t_y
            if t_q >= value:
                break  # cornered: no move gets earlier
        p = q
        out_points[i, count] = p
        count += 1
    out_count[i] = count
    out_reached[i] = reached
