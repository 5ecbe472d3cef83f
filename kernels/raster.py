"""Rasterise a scene's 2-D footprints onto a grid.

Each footprint is a box (``kind = 0``: centre, yaw, half extents) or a disc (``kind = 1``: centre, radius in
``half[0]``), all in metres. Cell ``[iy, ix]`` has its centre at ``origin + (ix + 0.5, iy + 0.5) * res``.
"""

import warp as wp

FOOTPRINT_BOX = wp.constant(0)
FOOTPRINT_DISC = wp.constant(1)


@wp.func
def footprint_sdf(kind: int, center: wp.vec2, yaw: float, half: wp.vec2, p: wp.vec2) -> float:
    """Signed distance [m] from point ``p`` to a footprint's boundary (negative inside)."""
    d = p - center
    if kind == FOOTPRINT_DISC:
        return wp.length(d) - half[0]
    c = wp.cos(yaw)
    s = wp.sin(yaw)
    local = wp.vec2(c * d[0] + s * d[1], -s * d[0] + c * d[1])
    q = wp.vec2(wp.abs(local[0]) - half[0], wp.abs(local[1]) - half[1])
    outside = wp.length(wp.vec2(wp.max(q[0], 0.0), wp.max(q[1], 0.0)))
    return outside + wp.min(wp.max(q[0], q[1]), 0.0)


@wp.func
def cell_center(origin: wp.vec2, res: float, ix: int, iy: int) -> wp.vec2:
    return wp.vec2(origin[0] + (float(ix) + 0.5) * res, origin[1] + (float(iy) + 0.5) * res)


@wp.kernel
def union_sdf(
    origin: wp.vec2,
    res: float,
    kind: wp.array(dtype=int),
    center: wp.array(dtype=wp.vec2),
    yaw: wp.array(dtype=float),
    half: wp.array(dtype=wp.vec2),
    empty_value: float,
    sdf: wp.array2d(dtype=float),
):
    """Signed distance [m] of each cell centre to the union of all footprints (``empty_value`` if none)."""
    iy, ix = wp.tid()
    p = cell_center(origin, res, ix, iy)
    best = empty_value
    for k in range(kind.shape[0]):
        best = wp.min(best, footprint_sdf(kind[k], center[k], yaw[k], half[k], p))
    sdf[iy, ix] = best


@wp.kernel
def paint_layers(
    origin: wp.vec2,
    res: float,
    kind: wp.array(dtype=int),
    center: wp.array(dtype=wp.vec2),
    yaw: wp.array(dtype=float),
    half: wp.array(dtype=wp.vec2),
    label: wp.array(dtype=int),
    friction: wp.array(dtype=float),
    rolling_resistance: wp.array(dtype=float),
    out_label: wp.array2d(dtype=int),
    out_friction: wp.array2d(dtype=float),
    out_rolling_resistance: wp.array2d(dtype=float),
):
    """Painter's algorithm: each cell takes the values of the last footprint (in array order) containing its
    centre; cells covered by none get label -1 and zero coefficients."""
    iy, ix = wp.tid()
    p = cell_center(origin, res, ix, iy)
    hit = int(-1)
    for k in range(kind.shape[0]):
        if footprint_sdf(kind[k], center[k], yaw[k], half[k], p) <= 0.0:
            hit = k
    if hit >= 0:
        out_label[iy, ix] = label[hit]
        out_friction[iy, ix] = friction[hit]
        out_rolling_resistance[iy, ix] = rolling_resistance[hit]
    else:
        out_label[iy, ix] = -1
        out_friction[iy, ix] = 0.0
        out_rolling_resistance[iy, ix] = 0.0
