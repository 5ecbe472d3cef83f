"""Rasterise a scene's 2-D footprints onto a grid.

Each footprint is a box (``kind = 0``: centre, yaw, half extents) or a disc (``kind = 1``: centre, radius in
``half[0]``), all in metres. Cell ``[iy, ix]`` has its centre at ``origin + (ix + 0.5, iy + 0.5) * res``.

Two implementations of the same results:

- the *reference* kernels :func:`union_sdf` and :func:`paint_layers` loop every cell over every footprint
  (cost cells x footprints), kept as the ground truth of the tests and benchmarks;
- the *binned* kernels run one thread per square tile of ``tile`` x ``tile`` cells. The caller registers each
  footprint in every tile its axis-aligned bounds overlap (a CSR list); :func:`tile_centre_bounds` and
  :func:`propagate_bounds` give each tile an upper bound [m] of the distance from its cells to the nearest
  footprint, and :func:`union_sdf_binned` evaluates, exactly as the reference does, only the footprints whose
  bounds come within that bound, so it returns the reference's floats at every cell; :func:`paint_layers_binned`
  needs only the footprints registered in the tile itself. The cost grows with the cells plus the footprints near
  each tile, not with cells x footprints. They take ``tile_offset`` so that a launch may cover a contiguous shard
  of the tiles (one per CPU thread).

:func:`merge_rectangles` covers the cells of an occupancy map with rectangles (map cells to boxes).
"""

import warp as wp

FOOTPRINT_BOX = wp.constant(0)
FOOTPRINT_DISC = wp.constant(1)
#: Marks a tile with no footprint in its bin (and a grid cell with no candidate) [m].
NO_BOUND = wp.constant(1.0e30)


@wp.func
def footprint_sdf_cs(kind: int, center: wp.vec2, c: float, s: float, half: wp.vec2, p: wp.vec2) -> float:
    """Signed distance [m] from point ``p`` to a footprint's boundary (negative inside), given the cosine ``c``
    and sine ``s`` of its yaw."""
    d = p - center
    if kind == FOOTPRINT_DISC:
        return wp.length(d) - half[0]
    local = wp.vec2(c * d[0] + s * d[1], -s * d[0] + c * d[1])
    q = wp.vec2(wp.abs(local[0]) - half[0], wp.abs(local[1]) - half[1])
    outside = wp.length(wp.vec2(wp.max(q[0], 0.0), wp.max(q[1], 0.0)))
    return outside + wp.min(wp.max(q[0], q[1]), 0.0)


@wp.func
def footprint_sdf(kind: int, center: wp.vec2, yaw: float, half: wp.vec2, p: wp.vec2) -> float:
    """Signed distance [m] from point ``p`` to a footprint's boundary (negative inside)."""
    return footprint_sdf_cs(kind, center, wp.cos(yaw), wp.sin(yaw), half, p)


@wp.func
def cell_center(origin: wp.vec2, res: float, ix: int, iy: int) -> wp.vec2:
    return wp.vec2(origin[0] + (float(ix) + 0.5) * res, origin[1] + (float(iy) + 0.5) * res)


@wp.func
def gap(a0: float, a1: float, b0: float, b1: float) -> float:
    """Distance [m] between the intervals ``[a0, a1]`` and ``[b0, b1]`` (0 if they overlap)."""
    return wp.max(0.0, wp.max(b0 - a1, a0 - b1))


# --- reference: every cell against every footprint -----------------------------------------------------------


@wp.kernel
def union_sdf(
    origin: wp.vec2,
    res: float,
    kind: wp.array[int],
    center: wp.array[wp.vec2],
    yaw: wp.array[float],
    half: wp.array[wp.vec2],
    empty_value: float,
    sdf: wp.array2d[float],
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
    kind: wp.array[int],
    center: wp.array[wp.vec2],
    yaw: wp.array[float],
    half: wp.array[wp.vec2],
    label: wp.array[int],
    out_label: wp.array2d[int],
):
    """Painter's algorithm: each cell takes the material label of the last footprint (in array order) containing
    its centre; cells covered by none get label -1. (Ground properties follow from the label's material.)"""
    iy, ix = wp.tid()
    p = cell_center(origin, res, ix, iy)
    hit = int(-1)
    for k in range(kind.shape[0]):
        if footprint_sdf(kind[k], center[k], yaw[k], half[k], p) <= 0.0:
            hit = k
    if hit >= 0:
        out_label[iy, ix] = label[hit]
    else:
        out_label[iy, ix] = -1


# --- binned: tiles visit only the footprints near them ----------------------------------------------------------


@wp.kernel
def tile_centre_bounds(
    origin: wp.vec2,
    res: float,
    tile: int,
    tiles_x: int,
    kind: wp.array[int],
    center: wp.array[wp.vec2],
    yaw: wp.array[float],
    half: wp.array[wp.vec2],
    bin_start: wp.array[int],
    bin_items: wp.array[int],
    bound: wp.array[float],
    seed: wp.array[int],
):
    """Per tile (one thread each): an upper bound [m] of the distance from the tile's centre to the union of the
    footprints registered in its bin (``NO_BOUND`` if none), and ``seed`` = the tile's own index (-1 if none)."""
    b = wp.tid()
    ty = b // tiles_x
    tx = b - ty * tiles_x
    size = float(tile) * res
    p = wp.vec2(origin[0] + (float(tx) + 0.5) * size, origin[1] + (float(ty) + 0.5) * size)
    best = float(NO_BOUND)
    for j in range(bin_start[b], bin_start[b + 1]):
        k = bin_items[j]
        best = wp.min(best, wp.abs(footprint_sdf(kind[k], center[k], yaw[k], half[k], p)))
    bound[b] = best
    if best < NO_BOUND:
        seed[b] = b
    else:
        seed[b] = -1


@wp.func
def relax(b: int, n: int, tiles_x: int, size: float, bound: wp.array[float], seed: wp.array[int],
          best: wp.array[float]):
    """Offer tile ``n``'s nearest seed to tile ``b``: keep it if it bounds ``b``'s distance more tightly."""
    s = seed[n]
    if s >= 0:
        sy = s // tiles_x
        by = b // tiles_x
        dx = float((s - sy * tiles_x) - (b - by * tiles_x)) * size
        dy = float(sy - by) * size
        value = bound[s] + wp.sqrt(dx * dx + dy * dy)
        if value < best[b]:
            best[b] = value
            seed[b] = s


@wp.kernel
def propagate_bounds(tiles_x: int, tiles_y: int, size: float, bound: wp.array[float],
                     seed: wp.array[int], best: wp.array[float]):
    """One thread: two raster sweeps (8-neighbour vector propagation) give each tile a seed tile ``s`` and
    ``best = bound[s] + |centre - centre_s|`` [m], an upper bound of the distance from the tile's centre to the
    nearest footprint (``size`` is the tile's side [m]). The bound is valid whichever seed is found; the sweeps
    only make it tight."""
    for b in range(tiles_x * tiles_y):
        best[b] = bound[b]
    for ty in range(tiles_y):
        for tx in range(tiles_x):
            b = ty * tiles_x + tx
            if tx > 0:
                relax(b, b - 1, tiles_x, size, bound, seed, best)
            if ty > 0:
                relax(b, b - tiles_x, tiles_x, size, bound, seed, best)
                if tx > 0:
                    relax(b, b - tiles_x - 1, tiles_x, size, bound, seed, best)
                if tx < tiles_x - 1:
                    relax(b, b - tiles_x + 1, tiles_x, size, bound, seed, best)
        for i in range(tiles_x - 1):
            tx = tiles_x - 2 - i
            b = ty * tiles_x + tx
            relax(b, b + 1, tiles_x, size, bound, seed, best)
    for j in range(tiles_y):
        ty = tiles_y - 1 - j
        for i in range(tiles_x):
            tx = tiles_x - 1 - i
            b = ty * tiles_x + tx
            if tx < tiles_x - 1:
                relax(b, b + 1, tiles_x, size, bound, seed, best)
            if ty < tiles_y - 1:
                relax(b, b + tiles_x, tiles_x, size, bound, seed, best)
                if tx < tiles_x - 1:
                    relax(b, b + tiles_x + 1, tiles_x, size, bound, seed, best)
                if tx > 0:
                    relax(b, b + tiles_x - 1, tiles_x, size, bound, seed, best)
        for tx in range(1, tiles_x):
            b = ty * tiles_x + tx
            relax(b, b - 1, tiles_x, size, bound, seed, best)


@wp.kernel
def union_sdf_binned(
    tile_offset: int,
    origin: wp.vec2,
    res: float,
    tile: int,
    tiles_x: int,
    tiles_y: int,
    kind: wp.array[int],
    center: wp.array[wp.vec2],
    yaw: wp.array[float],
    half: wp.array[wp.vec2],
    lo: wp.array[wp.vec2],
    hi: wp.array[wp.vec2],
    first_bin: wp.array[wp.vec2i],
    bin_start: wp.array[int],
    bin_items: wp.array[int],
    next_bin: wp.array2d[int],
    reach: wp.array[float],
    empty_value: float,
    sdf: wp.array2d[float],
    visits: wp.array[int],
):
    """Signed distance [m] of each cell centre to the union of the footprints, one thread per tile.

    ``reach[t]`` [m] bounds the distance from every cell centre of tile ``t`` to its nearest footprint from
    above; the tile evaluates every footprint whose bounds ``lo``/``hi`` [m] come within ``reach`` of its cell
    centres (found through the bins of the tiles around it, each footprint once, at the first of its bins
    ``first_bin`` inside the search block). Cells whose nearest footprint lies within ``reach`` get exactly the
    reference's value; others get a larger one (or ``empty_value``). ``next_bin[ty, tx]`` is the first tile
    ``>= tx`` in row ``ty`` with a registered footprint (``tiles_x`` if none). ``visits[t]`` counts the
    footprint-cell evaluations.
    """
    t = wp.tid() + tile_offset
    ty = t // tiles_x
    tx = t - ty * tiles_x
    ny = sdf.shape[0]
    nx = sdf.shape[1]
    ix0 = tx * tile
    iy0 = ty * tile
    ix1 = wp.min(ix0 + tile, nx)
    iy1 = wp.min(iy0 + tile, ny)
    for iy in range(iy0, iy1):
        for ix in range(ix0, ix1):
            sdf[iy, ix] = empty_value
    r = reach[t]
    count = int(0)
    if r < NO_BOUND:
        # the rectangle spanned by the tile's cell centres [m]
        x0 = origin[0] + (float(ix0) + 0.5) * res
        x1 = origin[0] + (float(ix1) - 0.5) * res
        y0 = origin[1] + (float(iy0) + 0.5) * res
        y1 = origin[1] + (float(iy1) - 0.5) * res
        size = float(tile) * res
        bx0 = wp.clamp(int(wp.floor((x0 - r - origin[0]) / size)) - 1, 0, tiles_x - 1)
        bx1 = wp.clamp(int(wp.floor((x1 + r - origin[0]) / size)) + 1, 0, tiles_x - 1)
        by0 = wp.clamp(int(wp.floor((y0 - r - origin[1]) / size)) - 1, 0, tiles_y - 1)
        by1 = wp.clamp(int(wp.floor((y1 + r - origin[1]) / size)) + 1, 0, tiles_y - 1)
        for by in range(by0, by1 + 1):
            bx = next_bin[by, bx0]
            while bx <= bx1:
                b = by * tiles_x + bx
                for j in range(bin_start[b], bin_start[b + 1]):
                    k = bin_items[j]
                    f = first_bin[k]
                    if wp.max(f[0], bx0) == bx and wp.max(f[1], by0) == by:
                        gx = gap(x0, x1, lo[k][0], hi[k][0])
                        gy = gap(y0, y1, lo[k][1], hi[k][1])
                        if gx * gx + gy * gy <= r * r:
                            kk = kind[k]
                            cc = center[k]
                            c = wp.cos(yaw[k])
                            s = wp.sin(yaw[k])
                            hh = half[k]
                            for iy in range(iy0, iy1):
                                for ix in range(ix0, ix1):
                                    p = cell_center(origin, res, ix, iy)
                                    sdf[iy, ix] = wp.min(sdf[iy, ix], footprint_sdf_cs(kk, cc, c, s, hh, p))
                            count += (iy1 - iy0) * (ix1 - ix0)
                bx = next_bin[by, bx + 1]
    visits[t] = count


@wp.kernel
def paint_layers_binned(
    tile_offset: int,
    origin: wp.vec2,
    res: float,
    tile: int,
    tiles_x: int,
    kind: wp.array[int],
    center: wp.array[wp.vec2],
    yaw: wp.array[float],
    half: wp.array[wp.vec2],
    bin_start: wp.array[int],
    bin_items: wp.array[int],
    label: wp.array[int],
    out_label: wp.array2d[int],
):
    """:func:`paint_layers` one thread per tile, over the footprints registered in the tile's bin (those whose
    bounds overlap it, in ascending order): the last footprint containing a cell centre paints it."""
    t = wp.tid() + tile_offset
    ty = t // tiles_x
    tx = t - ty * tiles_x
    ny = out_label.shape[0]
    nx = out_label.shape[1]
    ix0 = tx * tile
    iy0 = ty * tile
    ix1 = wp.min(ix0 + tile, nx)
    iy1 = wp.min(iy0 + tile, ny)
    for iy in range(iy0, iy1):
        for ix in range(ix0, ix1):
            out_label[iy, ix] = -1
    for j in range(bin_start[t], bin_start[t + 1]):
        k = bin_items[j]
        kk = kind[k]
        cc = center[k]
        c = wp.cos(yaw[k])
        s = wp.sin(yaw[k])
        hh = half[k]
        for iy in range(iy0, iy1):
            for ix in range(ix0, ix1):
                if footprint_sdf_cs(kk, cc, c, s, hh, cell_center(origin, res, ix, iy)) <= 0.0:
                    out_label[iy, ix] = k
    for iy in range(iy0, iy1):
        for ix in range(ix0, ix1):
            hit = out_label[iy, ix]
            if hit >= 0:
                out_label[iy, ix] = label[hit]


# --- occupancy maps: cells to rectangles ---------------------------------------------------------------------


@wp.kernel
def merge_rectangles(mask: wp.array2d[wp.uint8], used: wp.array2d[wp.uint8], capacity: int, limit: int,
                     rects: wp.array[wp.vec4i], count: wp.array[int]):
    """One thread: cover the non-zero cells of ``mask[ny, nx]`` with disjoint rectangles ``(ix0, iy0, ix1, iy1)``
    (half-open, in cells), greedily in row-major order: the maximal run of uncovered cells in a row, extended
    upwards while the rows above hold the whole run uncovered. Writes at most ``capacity`` rectangles, stops
    scanning after the row in which more than ``limit`` were found, and leaves the number found in ``count[0]``.
    ``used`` must start zeroed."""
    ny = mask.shape[0]
    nx = mask.shape[1]
    n = int(0)
    iy = int(0)
    while iy < ny and n <= limit:
        ix = int(0)
        while ix < nx:
            if mask[iy, ix] == wp.uint8(0) or used[iy, ix] != wp.uint8(0):
                ix += 1
                continue
            ix1 = ix
            while ix1 < nx and mask[iy, ix1] != wp.uint8(0) and used[iy, ix1] == wp.uint8(0):
                ix1 += 1
            iy1 = iy + 1
            grow = bool(True)
            while grow and iy1 < ny:
                for jx in range(ix, ix1):
                    if mask[iy1, jx] == wp.uint8(0) or used[iy1, jx] != wp.uint8(0):
                        grow = False
                if grow:
                    iy1 += 1
            for jy in range(iy, iy1):
                for jx in range(ix, ix1):
                    used[jy, jx] = wp.uint8(1)
            if n < capacity:
                rects[n] = wp.vec4i(ix, iy, ix1, iy1)
            n += 1
            ix = ix1
        iy += 1
    count[0] = n
