"""Seeded procedural scene suites, written as USD by ``pcntf scene generate``.

- ``rooms``: cluttered multi-room indoor layouts (a grid of rooms joined by doors, furniture, per-room floors).
- ``heldout``: other topologies for a held-out scene split: long corridors with side rooms, a loop around a central
  block, or an open hall with pillars.
- ``terrain``: heterogeneous ground and payload changes, built so that the geometrically shortest route is
  physically slow or unsafe: a short cut over gravel, a low-friction patch before a sharp turn, a heavy payload
  through a tight passage by a wall.

Every generator is a pure function of its seed (``numpy.random.default_rng(seed)``) and returns a
:class:`~.authoring.SceneDescription` whose episodes have reachable goals for the robot's footprint.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import ArgumentError
from .authoring import Box, Disc, SceneDescription
from .grid import FREE
from .loader import Footprints, rasterize
from .materials import MATERIALS
from .robot import RobotSpec

WALL_THICKNESS = 0.10  # [m]
WALL_HEIGHT = 2.5  # [m]
WALL_COLOR = (0.78, 0.76, 0.72)
FURNITURE_COLORS = ((0.45, 0.30, 0.20), (0.30, 0.32, 0.40), (0.55, 0.52, 0.48), (0.25, 0.40, 0.30))


def generate(suite: str, seed: int, episodes: int = 8, robot: RobotSpec | None = None) -> SceneDescription:
    """Generate scene ``seed`` of ``suite`` (``rooms``, ``heldout`` or ``terrain``) with ``episodes`` queries."""
    if suite not in SUITES:
        raise ArgumentError(f"unknown suite {suite!r}; choose one of {sorted(SUITES)}")
    if not 0 <= episodes <= MAX_EPISODES:
        raise ArgumentError(f"episodes must lie in [0, {MAX_EPISODES}] per scene, got {episodes}")
    rng = np.random.default_rng([int(seed), _SUITE_SALT[suite]])
    desc = SceneDescription(robot=robot or RobotSpec(), suite=suite, seed=int(seed))
    SUITES[suite](desc, rng, episodes)
    return desc


# --- building blocks -----------------------------------------------------------------------------------------------


def add_wall(desc: SceneDescription, name: str, a, b, doors=()) -> None:
    """A straight wall from ``a`` to ``b`` [m] with door gaps ``(position along the wall [m], width [m])``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    length = float(np.linalg.norm(b - a))
    direction = (b - a) / length
    yaw = math.atan2(direction[1], direction[0])
    cuts = sorted((p - w / 2, p + w / 2) for p, w in doors)
    start, pieces = 0.0, []
    for lo, hi in cuts:
        pieces.append((start, max(start, lo)))
        start = max(start, hi)
    pieces.append((start, length))
    for i, (lo, hi) in enumerate(p for p in pieces if p[1] - p[0] > 1e-3):
        # extend by half a thickness so that walls meeting at corners close the gap
        lo_e, hi_e = lo - (WALL_THICKNESS / 2 if lo <= 0 else 0), hi + (WALL_THICKNESS / 2 if hi >= length else 0)
        mid = a + direction * (lo_e + hi_e) / 2
        desc.add_obstacle(f"{name}_{i}", Box((mid[0], mid[1]), (hi_e - lo_e, WALL_THICKNESS), yaw), WALL_HEIGHT,
                          WALL_COLOR)


def add_ground(desc: SceneDescription, width: float, height: float, material) -> None:
    """The base terrain patch over ``[0, width] x [0, height]``, reaching under the outer walls."""
    m = WALL_THICKNESS
    desc.add_terrain("ground", Box((width / 2, height / 2), (width + 2 * m, height + 2 * m)), material)


def add_outer_walls(desc: SceneDescription, width: float, height: float) -> None:
    corners = [(0, 0), (width, 0), (width, height), (0, height)]
    for i in range(4):
        add_wall(desc, f"outer{i}", corners[i], corners[(i + 1) % 4])


def add_furniture(desc: SceneDescription, rng, name: str, lo, hi, count: int, keep_clear=()) -> None:
    """Scatter ``count`` tables, cabinets and round items inside the box ``lo..hi``, away from ``keep_clear``
    points (doors) by 1.2 m."""
    placed = 0
    for _ in range(count * 20):
        if placed >= count:
            break
        round_item = rng.random() < 0.3
        size = rng.uniform([0.4, 0.4], [1.4, 0.9])
        radius = float(rng.uniform(0.15, 0.45))
        margin = (radius if round_item else float(np.hypot(*size)) / 2) + 0.15
        if np.any(np.asarray(hi) - np.asarray(lo) <= 2 * margin):
            return
        c = rng.uniform(np.asarray(lo) + margin, np.asarray(hi) - margin)
        if any(np.hypot(*(c - np.asarray(k))) < 1.2 + margin for k in keep_clear):
            continue
        color = FURNITURE_COLORS[int(rng.integers(len(FURNITURE_COLORS)))]
        if round_item:
            desc.add_obstacle(f"{name}_{placed}", Disc((c[0], c[1]), radius), float(rng.uniform(0.4, 1.0)), color)
        else:
            desc.add_obstacle(f"{name}_{placed}", Box((c[0], c[1]), tuple(size), float(rng.uniform(-0.4, 0.4))),
                              float(rng.uniform(0.4, 1.8)), color)
        keep_clear = (*keep_clear, tuple(c))
        placed += 1


def description_grid(desc: SceneDescription, resolution: float | None = None):
    """Rasterise a description directly (without writing USD), for sampling episodes while generating."""
    def rows(items, with_material):
        out = []
        for it in items:
            shape = it.shape if hasattr(it, "shape") else it
            row = dict(kind=0 if isinstance(shape, Box) else 1, center=shape.center,
                       yaw=getattr(shape, "yaw", 0.0),
                       half=(shape.size[0] / 2, shape.size[1] / 2) if isinstance(shape, Box) else (shape.radius, 0.0),
                       height=getattr(it, "height", 0.0))
            if with_material:
                row.update(material=list(desc.materials).index(it.material))
            out.append(row)
        return Footprints.stack(out)

    return rasterize(rows(desc.obstacles, False), rows(desc.terrain, True), rows(desc.unknown, False),
                     tuple(desc.materials.values()), resolution or desc.resolution)


def reachable_components(grid, clearance: float) -> np.ndarray:
    """Label the 4-connected components of free cells with at least ``clearance`` [m] to obstacles (-1 elsewhere);
    a component's label is the smallest flat index ``iy * nx + ix`` among its cells."""
    return connected_components((grid.occupancy == FREE) & (grid.sdf >= clearance))


def connected_components(mask: np.ndarray) -> np.ndarray:
    """4-connected components of a boolean ``[ny, nx]`` mask, labelled by their smallest flat index (-1 outside).

    Union by hooking the larger root under the smaller one along every edge, then pointer jumping until each
    cell points at its root: a handful of vectorised rounds, linear in the cells (a 4000^2 map in seconds), where
    propagating labels cell by cell would take as many passes as the widest component is long.
    """
    ny, nx = mask.shape
    flat = mask.ravel()
    k = np.arange(flat.size).reshape(ny, nx)
    right = (mask[:, :-1] & mask[:, 1:])
    down = (mask[:-1, :] & mask[1:, :])
    eu = np.concatenate([k[:, :-1][right], k[:-1, :][down]])
    ev = np.concatenate([k[:, 1:][right], k[1:, :][down]])
    parent = np.arange(flat.size)
    while eu.size:
        pu, pv = parent[eu], parent[ev]
        differ = pu != pv
        if not differ.any():
            break
        eu, ev, pu, pv = eu[differ], ev[differ], pu[differ], pv[differ]
        np.minimum.at(parent, np.maximum(pu, pv), np.minimum(pu, pv))
        while True:  # pointer jumping: every cell ends pointing at its current root
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped
    return np.where(flat, parent, -1).reshape(ny, nx)


#: The most navigation queries a scene file carries; benchmarks draw more episodes from a scene's free space.
MAX_EPISODES = 1000


def sample_episodes(desc: SceneDescription, rng, count: int, min_distance: float = 3.0, payloads=(None,),
                    start_region=None, goal_region=None) -> None:
    """Add ``count`` episodes with start and goal in the same reachable component, ``min_distance`` [m] apart,
    each with a payload drawn from ``payloads``; optional regions ``(lo, hi)`` restrict starts and goals."""
    if not 0 <= count <= MAX_EPISODES:
        raise ArgumentError(f"episodes must lie in [0, {MAX_EPISODES}] per scene, got {count}")
    grid = description_grid(desc)
    clearance = desc.robot.footprint_radius + 0.1
    labels = reachable_components(grid, clearance)
    xs, ys = grid.cell_centers()
    iy, ix = np.nonzero(labels >= 0)
    pts = np.stack([xs[ix], ys[iy]], axis=1)

    def in_region(region):
        if region is None:
            return np.ones(len(pts), bool)
        lo, hi = np.asarray(region[0]), np.asarray(region[1])
        return np.all((pts >= lo) & (pts <= hi), axis=1)

    starts, goals = np.nonzero(in_region(start_region))[0], np.nonzero(in_region(goal_region))[0]
    if len(starts) == 0 or len(goals) == 0:
        raise ArgumentError(f"suite {desc.suite!r} seed {desc.seed}: no free space for episodes")
    added = 0
    for _ in range(count * 200):
        if added >= count:
            break
        s, g = int(rng.choice(starts)), int(rng.choice(goals))
        if labels[iy[s], ix[s]] != labels[iy[g], ix[g]] or np.hypot(*(pts[s] - pts[g])) < min_distance:
            continue
        heading = math.atan2(*(pts[g] - pts[s])[::-1]) + rng.uniform(-math.pi / 2, math.pi / 2)
        payload = payloads[int(rng.integers(len(payloads)))]
        desc.add_episode((pts[s][0], pts[s][1], heading), tuple(pts[g]),
                         payload_mass=None if payload is None else float(payload))
        added += 1
    if added < count:
        raise ArgumentError(f"suite {desc.suite!r} seed {desc.seed}: found only {added} of {count} episodes")


def _place_robot(desc: SceneDescription) -> None:
    if desc.episodes:
        desc.robot_pose = desc.episodes[0].start


# --- rooms ---------------------------------------------------------------------------------------------------------


def _rooms(desc: SceneDescription, rng, episodes: int) -> None:
    cols, rows = int(rng.integers(2, 4)), 2
    cell_w, cell_h = rng.uniform(3.2, 4.5, cols), rng.uniform(3.2, 4.5, rows)
    width, height = float(cell_w.sum()), float(cell_h.sum())
    xs, ys = np.concatenate([[0], np.cumsum(cell_w)]), np.concatenate([[0], np.cumsum(cell_h)])
    desc.description = f"{cols}x{rows} rooms, {width:.1f} x {height:.1f} m"
    floors = [MATERIALS["tile"], MATERIALS["wood"], MATERIALS["carpet"]]
    add_ground(desc, width, height, MATERIALS["tile"])
    for i in range(cols):
        for j in range(rows):
            m = floors[int(rng.integers(len(floors)))]
            desc.add_terrain(f"floor_{i}_{j}", Box(((xs[i] + xs[i + 1]) / 2, (ys[j] + ys[j + 1]) / 2),
                                                  (cell_w[i], cell_h[j])), m)
            if rng.random() < 0.35:  # a rug
                c = rng.uniform([xs[i] + 1, ys[j] + 1], [xs[i + 1] - 1, ys[j + 1] - 1])
                desc.add_terrain(f"rug_{i}_{j}", Box(tuple(c), tuple(rng.uniform(0.8, 1.6, 2))), MATERIALS["carpet"])
    add_outer_walls(desc, width, height)
    doors = []
    for i in range(1, cols):  # vertical interior walls with one door per room boundary
        gaps = []
        for j in range(rows):
            pos = ys[j] + rng.uniform(0.9, cell_h[j] - 0.9)
            gaps.append((pos, rng.uniform(0.9, 1.2)))
            doors.append((xs[i], pos))
        add_wall(desc, f"vwall{i}", (xs[i], 0), (xs[i], height), gaps)
    for j in range(1, rows):
        gaps = []
        for i in range(cols):
            if rng.random() < 0.7 or i == 0:
                pos = xs[i] + rng.uniform(0.9, cell_w[i] - 0.9)
                gaps.append((pos, rng.uniform(0.9, 1.2)))
                doors.append((pos, ys[j]))
        add_wall(desc, f"hwall{j}", (0, ys[j]), (width, ys[j]), gaps)
    for i in range(cols):
        for j in range(rows):
            lo, hi = (xs[i] + 0.1, ys[j] + 0.1), (xs[i + 1] - 0.1, ys[j + 1] - 0.1)
            add_furniture(desc, rng, f"furn_{i}_{j}", lo, hi, int(rng.integers(1, 4)), doors)
    sample_episodes(desc, rng, episodes, min_distance=3.0, payloads=(None, 5.0, 10.0))
    _place_robot(desc)


# --- heldout topologies --------------------------------------------------------------------------------------------


def _heldout(desc: SceneDescription, rng, episodes: int) -> None:
    kind = ("corridors", "loop", "hall")[int(rng.integers(3))]
    if kind == "corridors":
        length, width = rng.uniform(10, 14), rng.uniform(1.4, 1.9)
        side = rng.uniform(2.5, 3.5)
        total_h = 2 * side + width
        desc.description = f"corridor {length:.1f} m with side rooms"
        add_ground(desc, length, total_h, MATERIALS["tile"])
        desc.add_terrain("corridor", Box((length / 2, side + width / 2), (length, width)), MATERIALS["carpet"])
        add_outer_walls(desc, length, total_h)
        n_rooms = int(rng.integers(3, 5))
        edges = np.linspace(0, length, n_rooms + 1)
        for k, y in enumerate((side, side + width)):
            gaps = [((edges[i] + edges[i + 1]) / 2 + rng.uniform(-0.5, 0.5), 1.0) for i in range(n_rooms)]
            add_wall(desc, f"cwall{k}", (0, y), (length, y), gaps)
            for i in range(1, n_rooms):
                y0, y1 = (0, side) if k == 0 else (side + width, total_h)
                add_wall(desc, f"rwall{k}_{i}", (edges[i], y0), (edges[i], y1))
            for i in range(n_rooms):
                y0, y1 = (0, side) if k == 0 else (side + width, total_h)
                add_furniture(desc, rng, f"furn{k}_{i}", (edges[i] + 0.1, y0 + 0.1), (edges[i + 1] - 0.1, y1 - 0.1),
                              int(rng.integers(0, 3)), [((edges[i] + edges[i + 1]) / 2, side + width / 2)])
    elif kind == "loop":
        w, h = rng.uniform(9, 12), rng.uniform(7, 10)
        lane = rng.uniform(1.4, 2.0)
        desc.description = f"loop corridor around a {w - 2 * lane:.1f} x {h - 2 * lane:.1f} m block"
        add_ground(desc, w, h, MATERIALS["wood"])
        add_outer_walls(desc, w, h)
        desc.add_obstacle("block", Box((w / 2, h / 2), (w - 2 * lane, h - 2 * lane)), WALL_HEIGHT, WALL_COLOR)
        for i in range(int(rng.integers(2, 5))):  # clutter along the loop
            side = int(rng.integers(4))
            t = rng.uniform(0.2, 0.8)
            c = [(t * w, lane / 2), (w - lane / 2, t * h), (t * w, h - lane / 2), (lane / 2, t * h)][side]
            desc.add_obstacle(f"clutter{i}", Disc(c, float(rng.uniform(0.12, 0.25))), 0.8,
                              FURNITURE_COLORS[i % len(FURNITURE_COLORS)])
    else:
        w, h = rng.uniform(10, 14), rng.uniform(8, 11)
        desc.description = f"open hall {w:.1f} x {h:.1f} m with pillars"
        add_ground(desc, w, h, MATERIALS["tile"])
        add_outer_walls(desc, w, h)
        nx_, ny_ = int(rng.integers(3, 5)), int(rng.integers(2, 4))
        for i in range(nx_):
            for j in range(ny_):
                c = ((i + 1) * w / (nx_ + 1) + rng.uniform(-0.4, 0.4), (j + 1) * h / (ny_ + 1) + rng.uniform(-0.4, 0.4))
                shape = Disc(c, float(rng.uniform(0.2, 0.4))) if rng.random() < 0.6 else Box(c, (0.6, 0.6))
                desc.add_obstacle(f"pillar_{i}_{j}", shape, WALL_HEIGHT, WALL_COLOR)
        for i in range(int(rng.integers(1, 3))):
            c = rng.uniform([2, 2], [w - 2, h - 2])
            desc.add_terrain(f"carpet{i}", Box(tuple(c), tuple(rng.uniform(1.5, 3.0, 2))), MATERIALS["carpet"])
    sample_episodes(desc, rng, episodes, min_distance=4.0, payloads=(None, 5.0, 10.0))
    _place_robot(desc)


# --- terrain -------------------------------------------------------------------------------------------------------


def _terrain(desc: SceneDescription, rng, episodes: int) -> None:
    """An arena of three bays separated by internal walls, one hazard per bay:

    - gravel bay: a gravel field lies on the straight line between the bay's two ends; a tile lane runs around it;
    - ice bay: an L-shaped route whose corner is wet tile, with a wider dry detour;
    - narrow bay: a gap by a wall that is short but tight, next to a wider gap farther away; heavy payloads here.
    """
    bay_w, bay_h = rng.uniform(6.0, 8.0), rng.uniform(4.5, 6.0)
    width, height = bay_w, 3 * bay_h
    desc.description = f"terrain arena {width:.1f} x {height:.1f} m: gravel short cut, wet corner, narrow passage"
    add_ground(desc, width, height, MATERIALS["tile"])
    add_outer_walls(desc, width, height)
    door = 1.6
    add_wall(desc, "bay_wall1", (0, bay_h), (width, bay_h), [(rng.uniform(1.0, width - 1.0), door)])
    add_wall(desc, "bay_wall2", (0, 2 * bay_h), (width, 2 * bay_h), [(rng.uniform(1.0, width - 1.0), door)])

    # gravel bay (bottom): the field covers the middle, leaving tile lanes along the walls
    lane = rng.uniform(0.9, 1.3)
    field = Box((width / 2, bay_h / 2), (width - 2 * lane - 1.0, bay_h - 2 * lane * 0.9))
    desc.add_terrain("gravel_field", field, MATERIALS["gravel" if rng.random() < 0.7 else "grass"])

    # ice bay (middle): an internal wall makes an L route; the corner of the short route is wet tile
    y0 = bay_h
    split = rng.uniform(0.45, 0.6) * width
    add_wall(desc, "ice_divider", (split, y0 + 1.4), (split, y0 + bay_h))
    desc.add_terrain("wet_corner", Box((split, y0 + 0.7), (2.2, 1.4)), MATERIALS["wet_tile"])
    desc.add_terrain("wet_strip", Box((split / 2, y0 + 0.5), (split * 0.8, 0.8)), MATERIALS["wet_tile"])

    # narrow bay (top): a partition with a tight gap by the outer wall and a wide gap in the middle
    y1 = 2 * bay_h
    tight = desc.robot.footprint_radius * 2 + rng.uniform(0.18, 0.3)
    ymid = y1 + bay_h / 2
    add_wall(desc, "partition", (0, ymid), (width, ymid), [(0.05 + tight / 2, tight), (width * 0.7, 1.4)])
    add_furniture(desc, rng, "crates", (width * 0.3, y1 + 0.3), (width - 0.3, ymid - 0.6), 2, [(width * 0.7, ymid)])
    for i in range(2):
        c = rng.uniform([1.0, 1.0], [width - 1.0, bay_h - 1.0])
        desc.add_obstacle(f"cone{i}", Disc(tuple(c), 0.15), 0.5, (0.9, 0.45, 0.1))

    per_bay = [episodes // 3 + (1 if i < episodes % 3 else 0) for i in range(3)]
    heavy = (None, 15.0, 25.0, 35.0)
    # gravel: start and goal at the two ends of the bay, so the straight line crosses the field
    sample_episodes(desc, rng, per_bay[0], min_distance=bay_w * 0.6, payloads=heavy,
                    start_region=((0.3, 0.3), (lane, bay_h - 0.3)),
                    goal_region=((width - lane, 0.3), (width - 0.3, bay_h - 0.3)))
    # ice: from left of the divider to right of it, around the wet corner
    sample_episodes(desc, rng, per_bay[1], min_distance=2.0, payloads=(None, 10.0, 20.0),
                    start_region=((0.3, y0 + 1.5), (split - 0.4, y0 + bay_h - 0.3)),
                    goal_region=((split + 0.4, y0 + 1.5), (width - 0.3, y0 + bay_h - 0.3)))
    # narrow: from below the partition to above it
    sample_episodes(desc, rng, per_bay[2], min_distance=1.5, payloads=(15.0, 25.0, 35.0),
                    start_region=((0.3, y1 + 0.3), (width * 0.4, ymid - 0.4)),
                    goal_region=((0.3, ymid + 0.4), (width * 0.4, y1 + bay_h - 0.3)))
    _place_robot(desc)


SUITES = {"rooms": _rooms, "heldout": _heldout, "terrain": _terrain}
_SUITE_SALT = {"rooms": 101, "heldout": 202, "terrain": 303}
