"""``pcntf eikonal``: solve the arrival-time field of a scene towards a goal and save it."""

from __future__ import annotations

import math

from .args import device, output_file, positive_float, positive_int

SPEEDS = ("unit", "geo", "eff")


def register(sub) -> None:
    p = sub.add_parser(
        "eikonal",
        help="solve S(x)|grad T(x)| = 1 on a scene's grid (arrival time to a goal)",
        description="Solve the Eikonal equation S(x)|grad T(x)| = 1, T(goal) = 0 on the scene's occupancy grid and "
        "save T [s] as a float32 [ny, nx] array (rows = y, columns = x; unreachable cells are inf). Speeds: "
        "'unit' = 1 m/s in free space without footprint inflation (T is the geodesic distance in metres), "
        "'geo' = obstacle-clearance speed with the robot's footprint (as neural time fields use it), "
        "'eff' = physics-conditioned speed from terrain and payload.",
    )
    p.add_argument("scene", help="scene file (.usda / .usd)")
    p.add_argument("--goal", type=float, nargs=2, required=True, metavar=("X", "Y"), help="goal point [m]")
    p.add_argument("--speed", choices=SPEEDS, default="unit", help="speed model (default: unit)")
    p.add_argument("--out", type=output_file(".npy"), required=True, help="output .npy for T [s]")
    p.add_argument("--png", type=output_file(".png"), default=None, help="also write a picture of T")
    p.add_argument("--query", type=float, nargs="+", default=None, metavar="XY",
                   help="world points X1 Y1 [X2 Y2 ...] [m] whose T goes into the JSON as 'query'")
    p.add_argument("--resolution", type=positive_float, default=None,
                   help="grid cell size [m] (default: the scene's)")
    p.add_argument("--order", type=int, choices=(1, 2), default=2, help="upwind order (default: 2)")
    p.add_argument("--threads", type=positive_int, default=None, help="CPU threads (default: all cores)")
    p.add_argument("--device", type=device, default="cpu", help="Warp device, 'cpu' or 'cuda:N' (default: cpu)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def _speed_grid(kind: str, scene):
    from ..eikonal.speed import geometric_speed, unit_speed

    grid, robot = scene.grid, scene.robot
    if kind == "unit":
        return unit_speed(grid)
    if kind == "geo":
        return geometric_speed(grid, robot.footprint_radius, max_speed=robot.max_speed)
    try:
        from ...sim import effective_speed_grid  # the simulator's physics-conditioned speed
    except ImportError:
        from ..errors import ArgumentError

        raise ArgumentError("--speed eff needs pcntf_warp.sim.effective_speed_grid, which this build lacks") from None
    return effective_speed_grid(grid, robot)


def _finite_or_none(v: float):
    return float(v) if math.isfinite(v) else None


def run(args) -> int:
    import numpy as np

    from ...scenes import load_scene
    from ..eikonal.plot import save_time_field_png
    from ..eikonal.query import sample_time
    from ..eikonal.solver import EikonalConfig, solve_eikonal
    from ..errors import ArgumentError
    from ..io import atomic_paths
    from . import emit

    if args.query is not None and len(args.query) % 2:
        raise ArgumentError(f"--query takes pairs X Y, got {len(args.query)} numbers")
    scene = load_scene(args.scene, resolution=args.resolution)
    speed = _speed_grid(args.speed, scene)
    config = EikonalConfig(order=args.order, threads=args.threads)
    sol = solve_eikonal(scene.grid, tuple(args.goal), speed, config=config, device=args.device)
    T = sol.T
    with atomic_paths(args.out, args.png) as (npy_tmp, png_tmp):  # both or neither
        np.save(npy_tmp, T)
        if png_tmp is not None:
            title = f"T [s] to goal ({args.goal[0]:g}, {args.goal[1]:g}), speed={args.speed}"
            save_time_field_png(sol, png_tmp, title=title)

    reachable = np.isfinite(T)
    result = {
        "scene": str(args.scene),
        "goal": [float(v) for v in args.goal],
        "speed": args.speed,
        "out": str(args.out),
        "png": str(args.png) if args.png else None,
        "grid": sol.grid.to_json(),
        "T_units": "s (m when --speed unit)",
        "T_dtype": "float32",
        "unreachable": "inf in the .npy (obstacles, unknown space, cells cut off from the goal)",
        "free_cells": int(sol.grid.free.sum()),
        "reachable_cells": int(reachable.sum()),
        "T_max": float(T[reachable].max()) if reachable.any() else None,
        "order": config.order,
        "solve_ms": sol.stats.ms,
        "threads": sol.stats.threads,
        "converged": sol.stats.converged,
    }
    if args.query is not None:
        pts = np.asarray(args.query, dtype=np.float64).reshape(-1, 2)
        t, _ = sample_time(sol, pts)
        result["query"] = [{"x": float(x), "y": float(y), "T": _finite_or_none(v)} for (x, y), v in zip(pts, t)]

    def human(r):
        lines = [f"T -> {r['out']}  ({r['reachable_cells']}/{r['free_cells']} free cells reachable, "
                 f"T_max {r['T_max']} s, {r['solve_ms']:.1f} ms)"]
        lines += [f"  T({q['x']:g}, {q['y']:g}) = {q['T']}" for q in r.get("query", [])]
        if r["png"]:
            lines.append(f"picture -> {r['png']}")
        return lines

    emit(result, args.json, human)
    return 0
