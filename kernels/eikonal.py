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

The module is compiled once (one Warp module), without Warp's automatic adjoints: the solver's gradient is
the hand-written :func:`adjoint_sweep` below.
"""

import warp as wp

# The solver differentiates the converged upwind system itself (adjoint_sweep); Warp's generated adjoints of
# these loops are never used, and skipping them halves the compile time.
wp.set_module_options({"enable_backward": False})

#: Ghost cells on each side of a padded grid (the second-order stencil reaches two cells).
PAD = 2

#: Bytes of a tile's row in the ``wake`` array of :func:`sweep_tiles` (8, so a row reads as one uint64).
WAKE_BYTES = wp.constant(8)
WAKE_SELF = wp.constant(0)
WAKE_FROM_XMIN = wp.constant(1)
WAKE_FROM_XMAX = wp.constant(2)
WAKE_FROM_YMIN = wp.constant(3)
WAKE_FROM_YMAX = wp.constant(4)


@wp.func
def upwind_axis(T: wp.array(dtype=wp.float32), k: int, step: int, order: int):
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
def local_update(T: wp.array(dtype=wp.float32), k: int, stride: int, c: float, order: int):
    """Godunov update of cell ``k`` from its current neighbours, for crossing time ``c`` [s]."""
    ax, bx, kx1, kx2, sx = upwind_axis(T, k, 1, order)
    ay, by, ky1, ky2, sy = upwind_axis(T, k, stride, order)
    t, use_x, use_y = solve_local(ax, bx, ay, by, c)
    return t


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


@wp.kernel
def sweep_tiles(
    T: wp.array(dtype=wp.float32),
    cost: wp.array(dtype=wp.float32),
    tiles: wp.array(dtype=wp.int32),
    offset: int,
    wake: wp.array2d(dtype=wp.uint8),
    nx: int,
    ny: int,
    stride: int,
    tile: int,
    tiles_x: int,
    tiles_y: int,
    order: int,
    tol: float,
    max_sweeps: int,
):
    """Gauss-Seidel fast sweeping inside each listed tile, one tile per thread.

    Tile ``tiles[offset + tid]`` covers ``tile x tile`` cells. The thread sweeps it in alternating orders
    until one whole sweep changes no cell by more than ``tol * cost`` (the tile is then at the fixed point of
    the scheme given its neighbours), or ``max_sweeps`` sweeps were made (the tile wakes itself again).

    ``wake[tile, :]`` says why a tile is pending: byte ``WAKE_SELF`` (set by the tile itself) or
    ``WAKE_FROM_XMIN`` ... ``WAKE_FROM_YMAX`` (set by the neighbour on that side, when it lowered a cell
    within the stencil's reach below the value of the cell across the shared side, i.e. when the
    neighbour's new value can be upwind for this tile). One writer per byte keeps concurrent launches
    race-free; the first sweep of a visit goes in the direction the information came from.

    Callers must only list tiles of one checkerboard colour per launch: such tiles share no stencil, so
    concurrent launches are race-free and the result does not depend on the thread count.
    """
    tid = wp.tid()
    t_id = tiles[offset + tid]
    ty = t_id // tiles_x
    tx = t_id - ty * tiles_x
    x0 = tx * tile
    y0 = ty * tile
    wx = wp.min(x0 + tile, nx) - x0
    wy = wp.min(y0 + tile, ny) - y0
    band = order  # how far from a side a cell is still read by the neighbouring tile

    from_xmin = int(wake[t_id, WAKE_FROM_XMIN])
    from_xmax = int(wake[t_id, WAKE_FROM_XMAX])
    from_ymin = int(wake[t_id, WAKE_FROM_YMIN])
    from_ymax = int(wake[t_id, WAKE_FROM_YMAX])
    for w in range(WAKE_BYTES):
        wake[t_id, w] = wp.uint8(0)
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

    wake_xmin = int(0)
    wake_xmax = int(0)
    wake_ymin = int(0)
    wake_ymax = int(0)
    converged = int(0)
    for s in range(max_sweeps):
        flip_x, flip_y = sweep_flips(s, flip_x0, flip_y0, x_first)
        changed = int(0)
        # Anti-diagonal order: the cells of one diagonal do not depend on each other, so the CPU can overlap
        # their updates; the result is identical to a row-by-row sweep in the same direction.
        for dd in range(wx + wy - 1):
            for ii in range(wp.max(0, dd - wy + 1), wp.min(dd, wx - 1) + 1):
                i = ii
                if flip_x == 1:
                    i = wx - 1 - ii
                j = dd - ii
                if flip_y == 1:
                    j = wy - 1 - j
                k = (y0 + j + PAD) * stride + x0 + PAD + i
                c = cost[k]
                if c > 0.0 and c < wp.inf:
                    t = local_update(T, k, stride, c, order)
                    old = T[k]
                    if t != old:
                        T[k] = t
                        if wp.abs(old - t) > tol * c:
                            changed = 1
                            # Wake a neighbour only if this value can be upwind for the cell across the side.
                            if i < band:
                                if t < T[k - i - 1]:
                                    wake_xmin = 1
                            if i >= wx - band:
                                if t < T[k + wx - i]:
                                    wake_xmax = 1
                            if j < band:
                                if t < T[k - (j + 1) * stride]:
                                    wake_ymin = 1
                            if j >= wy - band:
                                if t < T[k + (wy - j) * stride]:
                                    wake_ymax = 1
        if changed == 0:
            converged = 1
            break
    if converged == 0:
        wake[t_id, WAKE_SELF] = wp.uint8(1)
    if wake_xmin == 1 and tx > 0:
        wake[t_id - 1, WAKE_FROM_XMAX] = wp.uint8(1)
    if wake_xmax == 1 and tx < tiles_x - 1:
        wake[t_id + 1, WAKE_FROM_XMIN] = wp.uint8(1)
    if wake_ymin == 1 and ty > 0:
        wake[t_id - tiles_x, WAKE_FROM_YMAX] = wp.uint8(1)
    if wake_ymax == 1 and ty < tiles_y - 1:
        wake[t_id + tiles_x, WAKE_FROM_YMIN] = wp.uint8(1)


@wp.kernel
def adjoint_sweep(
    T: wp.array(dtype=wp.float32),
    cost: wp.array(dtype=wp.float32),
    order_desc: wp.array(dtype=wp.int32),
    stride: int,
    h: float,
    order: int,
    lam: wp.array(dtype=wp.float64),
    grad_speed: wp.array(dtype=wp.float64),
):
    """Reverse-mode sweep of the converged upwind system, launched with ``dim = 1``.

    ``lam`` enters holding ``dJ/dT`` and leaves holding the adjoint ``lambda = (I - W^T)^-1 dJ/dT`` of the
    linear system ``dT = W dT + (dT/dS)_local dS`` obtained by differentiating every cell's local equation.
    Cells are visited in decreasing ``T`` (``order_desc`` holds padded flat indices): a cell only depends on
    upwind cells with smaller ``T``, so its ``lambda`` is final when it is visited and is pushed to its upwind
    cells. ``grad_speed[k]`` [s^2/m] receives ``lambda_k dT_k/dS_k``. Frozen source cells are skipped here
    (their speed dependence is applied by the caller).
    """
    for n in range(order_desc.shape[0]):
        k = order_desc[n]
        c = cost[k]
        lk = lam[k]
        if c > 0.0 and c < wp.inf and lk != 0.0:
            ax, bx, kx1, kx2, sx = upwind_axis(T, k, 1, order)
            ay, by, ky1, ky2, sy = upwind_axis(T, k, stride, order)
            t, use_x, use_y = solve_local(ax, bx, ay, by, c)
            tk = T[k]
            # F(t) = sum_k alpha_k^2 (t - b_k)^2 - c^2 = 0; dF/dt / 2 = sum_k alpha_k^2 (t - b_k).
            gx = float(0.0)
            gy = float(0.0)
            if use_x == 1:
                gx = ax * ax * (tk - bx)
            if use_y == 1:
                gy = ay * ay * (tk - by)
            half_dfdt = gx + gy
            if half_dfdt > 0.0:
                s = h / c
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
def bilinear_corners(T: wp.array(dtype=wp.float32), p: wp.vec2, origin: wp.vec2, h: float, nx: int, ny: int, stride: int):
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
def sample_bilinear(T: wp.array(dtype=wp.float32), p: wp.vec2, origin: wp.vec2, h: float, nx: int, ny: int, stride: int):
    """``(T(p), grad T(p))`` of the bilinear interpolant over the *finite* corners, renormalised.

    Corners with ``T = inf`` (obstacles, unknown, outside) get weight 0 and the remaining weights are
    rescaled to sum to 1; the gradient [s/m] is the exact derivative of that interpolant. Returns
    ``(inf, 0)`` where ``bilinear_corners`` says the point is not inside a reached cell.
    """
    k00, tx, ty, inside = bilinear_corners(T, p, origin, h, nx, ny, stride)
    if inside == 0:
        return float(wp.inf), wp.vec2(0.0, 0.0)
    num = float(0.0)
    den = float(0.0)
    dnum = wp.vec2(0.0, 0.0)
    dden = wp.vec2(0.0, 0.0)
    for c in range(4):
        cx = c % 2
        cy = c // 2
        tv = T[k00 + cy * stride + cx]
        if tv < wp.inf:
            wx = 1.0 - tx
            dwx = -1.0
            if cx == 1:
                wx = tx
                dwx = 1.0
            wy = 1.0 - ty
            dwy = -1.0
            if cy == 1:
                wy = ty
                dwy = 1.0
            w = wx * wy
            dw = wp.vec2(dwx * wy, wx * dwy) / h
            num += w * tv
            den += w
            dnum += dw * tv
            dden += dw
    value = num / den
    grad = (dnum - dden * value) / den
    return value, grad


@wp.kernel
def sample_points(
    T: wp.array(dtype=wp.float32),
    points: wp.array(dtype=wp.vec2),
    origin: wp.vec2,
    h: float,
    nx: int,
    ny: int,
    stride: int,
    out_t: wp.array(dtype=wp.float32),
    out_grad: wp.array(dtype=wp.vec2),
):
    """Batched ``T`` [s] and ``grad T`` [s/m] at world points [m] (see :func:`sample_bilinear`)."""
    i = wp.tid()
    value, grad = sample_bilinear(T, points[i], origin, h, nx, ny, stride)
    out_t[i] = value
    out_grad[i] = grad


@wp.kernel
def splat_points(
    T: wp.array(dtype=wp.float32),
    points: wp.array(dtype=wp.vec2),
    weights: wp.array(dtype=wp.float64),
    origin: wp.vec2,
    h: float,
    nx: int,
    ny: int,
    stride: int,
    out: wp.array(dtype=wp.float64),
):
    """Transpose of :func:`sample_points` for the values: ``out[k] += weights[i] * dT(points[i]) / dT[k]``."""
    i = wp.tid()
    p = points[i]
    k00, tx, ty, inside = bilinear_corners(T, p, origin, h, nx, ny, stride)
    if inside == 1:
        den = float(0.0)
        for c in range(4):
            if T[k00 + (c // 2) * stride + c % 2] < wp.inf:
                wx = 1.0 - tx
                if c % 2 == 1:
                    wx = tx
                wy = 1.0 - ty
                if c // 2 == 1:
                    wy = ty
                den += wx * wy
        for c in range(4):
            kc = k00 + (c // 2) * stride + c % 2
            if T[kc] < wp.inf:
                wx = 1.0 - tx
                if c % 2 == 1:
                    wx = tx
                wy = 1.0 - ty
                if c // 2 == 1:
                    wy = ty
                wp.atomic_add(out, kc, weights[i] * wp.float64(wx * wy / den))


@wp.kernel
def trace_paths(
    T: wp.array(dtype=wp.float32),
    starts: wp.array(dtype=wp.vec2),
    goals: wp.array(dtype=wp.vec2),
    origin: wp.vec2,
    h: float,
    nx: int,
    ny: int,
    stride: int,
    step: float,
    max_steps: int,
    out_points: wp.array2d(dtype=wp.vec2),
    out_count: wp.array(dtype=wp.int32),
    out_reached: wp.array(dtype=wp.int32),
):
    """Follow ``-grad T`` from each start with steps of ``step`` [m] until within one step of a goal.

    ``out_points[i, :out_count[i]]`` is the path (start first, the reached goal last); ``out_reached[i]`` is
    1 on success, 0 if the walk left the reached region, stalled on a zero gradient or ran out of steps.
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
        value, grad = sample_bilinear(T, p, origin, h, nx, ny, stride)
        gn = wp.length(grad)
        if value == wp.inf or gn == 0.0:
            break
        p = p - grad * (step / gn)
        out_points[i, count] = p
        count += 1
    out_count[i] = count
    out_reached[i] = reached
