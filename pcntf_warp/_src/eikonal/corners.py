"""Convex obstacle corners and their fans: where shortest paths bend, and the cells that see each corner.

A convex corner is a grid vertex with exactly one non-passable cell among the four around it. Shortest paths
around obstacles bend at such vertices, and the arrival time near one is a cone ``T(corner) + |x - corner| / S``
that the five-point upwind stencil resolves poorly: the first cells past the corner come out too late by most
of a cell, and every corner on the way adds its share. The solver therefore also offers every cell within
``radius`` cells of a corner, on a side where paths bend round it, and visible from it, the straight path from
the corner (:func:`kernels.eikonal.local_update`); the corner's own time comes from its three free cells.

All arrays here are host-side (NumPy) and depend on the passable mask only, so they are cached per geometry.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections import OrderedDict
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache

import numpy as np

#: Most corner entries kept per cell (the nearest ones); packed into 4 bits of ``fan``.
MAX_FANS_PER_CELL = 8

_CACHE: OrderedDict = OrderedDict()
_CACHE_SIZE = 8
_CACHE_LOCK = threading.Lock()


@dataclass(frozen=True)
class CornerFans:
    """Corner fans of a passable mask, in the padded flat indexing of the device grids.

    Attributes:
        corners: ``[K, 3]`` int32 padded indices of each corner's two side cells and its diagonal cell.
        fan: ``[padded cells]`` int32, ``-1`` or ``(first entry << 4) | entry count`` for the cell.
        fan_corner: ``[E]`` int32 corner of each entry.
        fan_dist: ``[E]`` float32 distance [cells] from the corner to the cell centre.
        corner_wake: ``[padded cells]`` uint8; bit ``d`` set where a change of this (corner) cell must wake the
            neighbouring tile in direction ``d`` (``kernels.eikonal.DIR_DX/DIR_DY``), which holds fan cells
            of a corner it belongs to.
    """

    corners: np.ndarray
    fan: np.ndarray
    fan_corner: np.ndarray
    fan_dist: np.ndarray
    corner_wake: np.ndarray


def _find_corners(passable: np.ndarray):
    """Convex corners: ``(vy, vx, blocked, side_a, side_b, diag)`` with the cells as ``(iy, ix)`` arrays and
    ``blocked = 2 dy + dx`` the quadrant of the blocked cell.

    Vertex ``(vy, vx)`` is the lower-left corner of cell ``(vy, vx)``; interior vertices only.
    """
    q = {  # the four cells around vertex (vy, vx), vy in 1..ny-1, vx in 1..nx-1
        (0, 0): passable[:-1, :-1], (0, 1): passable[:-1, 1:], (1, 0): passable[1:, :-1], (1, 1): passable[1:, 1:],
    }
    count = sum(v.astype(np.int8) for v in q.values())
    vy_all, vx_all, blocked_all = [], [], []
    for (dy, dx), free in q.items():
        vy, vx = np.nonzero((count == 3) & ~free)
        vy_all.append(vy + 1)
        vx_all.append(vx + 1)
        blocked_all.append(np.full(vy.size, dy * 2 + dx))
    vy, vx, blocked = (np.concatenate(a) for a in (vy_all, vx_all, blocked_all))
    by, bx = blocked // 2, blocked % 2
    # Cell (vy - 1 + dy, vx - 1 + dx) for the quadrant (dy, dx); the diagonal one is opposite the blocked one.
    diag = (vy - by, vx - bx)
    side_a = (vy - 1 + by, vx - bx)
    side_b = (vy - by, vx - 1 + bx)
    return vy, vx, blocked, side_a, side_b, diag


@lru_cache(maxsize=64)
def _segment_cells(ox: int, oy: int) -> tuple[tuple, tuple]:
    """Cells the open segment from a grid vertex to the centre of the cell ``(vertex + (ox, oy))`` passes
    through, and the pairs of cells beside each further vertex it passes exactly through (a path may graze one
    of them but not squeeze between two). Offsets are relative to the vertex; exact rational arithmetic."""
    end_x, end_y = Fraction(2 * ox + 1, 2), Fraction(2 * oy + 1, 2)
    ts = {Fraction(0), Fraction(1)}
    for end in (end_x, end_y):
        lo, hi = sorted((0, end))
        for k in range(math.floor(lo), math.ceil(hi) + 1):
            if end != 0 and 0 < Fraction(k) / end < 1:
                ts.add(Fraction(k) / end)
    ts = sorted(ts)
    crossed, pinches = [], []
    for t0, t1 in zip(ts[:-1], ts[1:]):
        tm = (t0 + t1) / 2
        crossed.append((math.floor(tm * end_x), math.floor(tm * end_y)))
    for t in ts[1:-1]:
        x, y = t * end_x, t * end_y
        if x.denominator == 1 and y.denominator == 1:  # through a vertex: the two cells not on the path
            around = {(int(x) - 1, int(y) - 1), (int(x), int(y) - 1), (int(x) - 1, int(y)), (int(x), int(y))}
            before = next(c for (t0, t1), c in zip(zip(ts[:-1], ts[1:]), crossed) if t1 == t)
            after = next(c for (t0, t1), c in zip(zip(ts[:-1], ts[1:]), crossed) if t0 == t)
            pinches.append(tuple(sorted(around - {before, after})))
    return tuple(crossed), tuple(pinches)


def _fan_entries(passable: np.ndarray, vy, vx, blocked, radius: float):
    """All (corner, cell) pairs with the cell within ``radius`` cells of the corner, in one of the two quadrants
    beside the blocked one, and visible from the corner: ``(corner index, iy, ix, distance [cells])``.

    A shortest path reaches a convex corner along one of its two faces and bends round it into the quadrant
    beside the blocked one on the far side; the diagonal quadrant sees both faces and never needs the corner.
    Visible means the straight segment crosses passable cells only and squeezes through no diagonal pinch
    (:func:`_segment_cells`), so fans never connect cells the five-point stencil cannot.
    """
    ny, nx = passable.shape
    padded = np.zeros((ny + 2, nx + 2), dtype=bool)  # the border counts as blocked
    padded[1:-1, 1:-1] = passable
    r = int(math.ceil(radius))
    bx, by = blocked % 2, blocked // 2
    out = []
    for oy in range(-r - 1, r + 1):
        for ox in range(-r - 1, r + 1):
            dist = math.hypot(ox + 0.5, oy + 0.5)
            if dist > radius:
                continue
            sx, sy = (1 if ox >= 0 else -1), (1 if oy >= 0 else -1)
            q = np.flatnonzero(sx * sy == -(2 * bx - 1) * (2 * by - 1))  # corners whose side quadrant this is
            crossed, pinches = _segment_cells(ox, oy)
            ok = np.ones(q.size, dtype=bool)
            for cx, cy in crossed:  # (+1: padded indices)
                ok &= padded[np.clip(vy[q] + cy + 1, 0, ny + 1), np.clip(vx[q] + cx + 1, 0, nx + 1)]
            for (ax, ay), (bx2, by2) in pinches:
                a_free = padded[np.clip(vy[q] + ay + 1, 0, ny + 1), np.clip(vx[q] + ax + 1, 0, nx + 1)]
                b_free = padded[np.clip(vy[q] + by2 + 1, 0, ny + 1), np.clip(vx[q] + bx2 + 1, 0, nx + 1)]
                ok &= a_free | b_free
            q = q[ok]
            out.append((q, vy[q] + oy, vx[q] + ox, np.full(q.size, dist)))
    q, iy, ix, d = (np.concatenate([o[i] for o in out]) for i in range(4))
    return q, iy, ix, d


def corner_fans(passable: np.ndarray, radius: float, tile: int, pad: int) -> CornerFans:
    """The :class:`CornerFans` of ``passable`` for fans of ``radius`` cells (0: none), tiles of ``tile`` cells
    and grids padded by ``pad`` cells. Cached per geometry."""
    passable = np.ascontiguousarray(passable, dtype=bool)
    key = (passable.shape, hashlib.blake2b(np.packbits(passable).tobytes(), digest_size=16).digest(), radius, tile,
           pad)
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE.move_to_end(key)
            return _CACHE[key]
    fans = _build(passable, radius, tile, pad)
    with _CACHE_LOCK:
        _CACHE[key] = fans
        if len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return fans


def _build(passable: np.ndarray, radius: float, tile: int, pad: int) -> CornerFans:
    ny, nx = passable.shape
    stride = nx + 2 * pad
    n_padded = (ny + 2 * pad) * stride
    flat = lambda iy, ix: (np.asarray(iy) + pad) * stride + np.asarray(ix) + pad  # noqa: E731
    empty = CornerFans(corners=np.zeros((1, 3), np.int32), fan=np.full(n_padded, -1, np.int32),
                       fan_corner=np.zeros(1, np.int32), fan_dist=np.zeros(1, np.float32),
                       corner_wake=np.zeros(n_padded, np.uint8))
    if radius <= 0.0 or ny < 2 or nx < 2:
        return empty
    vy, vx, blocked, side_a, side_b, diag = _find_corners(passable)
    if vy.size == 0:
        return empty
    q, iy, ix, d = _fan_entries(passable, vy, vx, blocked, radius)
    cell = flat(iy, ix)
    order = np.lexsort((d, cell))  # by cell, nearest corner first
    q, iy, ix, d, cell = q[order], iy[order], ix[order], d[order], cell[order]
    first = np.r_[True, cell[1:] != cell[:-1]]
    rank = np.arange(cell.size) - np.maximum.accumulate(np.where(first, np.arange(cell.size), 0))
    keep = rank < MAX_FANS_PER_CELL
    q, iy, ix, d, cell = q[keep], iy[keep], ix[keep], d[keep], cell[keep]
    starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
    counts = np.diff(np.r_[starts, cell.size])
    fan = np.full(n_padded, -1, np.int32)
    fan[cell[starts]] = (starts << 4) | counts

    # Which neighbouring tiles read each corner cell through a fan.
    wake = np.zeros(n_padded, np.uint8)
    fan_tx, fan_ty = ix // tile, iy // tile
    for cy, cx in (side_a, side_b, diag):
        dx = np.sign(fan_tx - cx[q] // tile)
        dy = np.sign(fan_ty - cy[q] // tile)
        for bit, (ddx, ddy) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (1, -1), (-1, 1), (1, 1))):
            hit = (dx == ddx) & (dy == ddy)
            np.bitwise_or.at(wake, flat(cy[q][hit], cx[q][hit]), np.uint8(1 << bit))
    corners = np.stack([flat(*side_a), flat(*side_b), flat(*diag)], axis=1).astype(np.int32)
    return CornerFans(corners=corners, fan=fan, fan_corner=q.astype(np.int32), fan_dist=d.astype(np.float32),
                      corner_wake=wake)
