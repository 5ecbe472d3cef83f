"""``pcntf bench field``: the time field's query with gradients, the planner's path against autograd.

One query is ``--points`` starts (default 32 x 9: 32 candidates of 8 steps and their start, the size the time-field
targets are stated for) towards one goal, ``T`` and ``grad_xs T``, the points uniform over the field's landmark grid.
Timed in the same run: autograd through :meth:`~..fields.model.TimeField.forward` (the reference: the path
``time_and_grad`` took before the reverse pass was written out), :meth:`~..fields.model.TimeField.time_and_grad` with
``goal_grad=False`` (the planner's query: the reverse pass by hand), the forward pass alone under ``no_grad`` (the
floor of any gradient path), and a one-point query by both paths (the planner's query at the robot's pose has one
start). Reported beside
them: their ratios, whether ``T`` is bit-identical, and the largest gradient difference per point relative to the
gradient's norm plus 1e-3 s/m. The default field is the shipped one of the demo's scene (``checkpoints/fields``);
without it, an untrained field of the default configuration on that scene (same cost). The ratios are the figures
to compare across machines.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .common import time_call


def add_arguments(parser) -> None:
    parser.add_argument("--field", default=None, help="time-field checkpoint (field.pt) or training folder (default: "
                        "the shipped field of the demo's scene; an untrained default field if it is absent)")
    parser.add_argument("--points", type=int, default=288, help="starts per query (default 288 = 32 x 9)")
    parser.add_argument("--repeats", type=int, default=15, help="timed repeats per measurement (default 15)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as `pcntf eval field`)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the query points")


def _field(path):
    """``(TimeField, description)`` of ``--field`` or the default."""
    from ..fields.checkpoint import CHECKPOINT_NAME, load_field
    from ..nav_demo import CHECKPOINTS, NavDemoConfig
    from ..planning.evaluate import NavConfig, field_cache_name
    from ..scenes.authoring import build_stage
    from ..scenes.loader import load_scene
    from ..scenes.suites import generate

    if path is not None:
        p = Path(path)
        p = p / CHECKPOINT_NAME if p.is_dir() else p
        return load_field(p)[0], str(p)
    demo = NavDemoConfig()
    loaded = load_scene(build_stage(generate(demo.suite, demo.seed, episodes=demo.episodes)))
    shipped = CHECKPOINTS / "fields" / field_cache_name(loaded, NavConfig(field_steps=demo.field_steps))
    if shipped.is_file():
        return load_field(shipped, grid=loaded.grid)[0], str(shipped)
    from ..fields.model import FieldConfig, GeoSpeed
    from ..fields.train import FieldTrainConfig, initial_field, reachable_mask

    speed = GeoSpeed.for_robot(loaded.robot)
    model = initial_field(loaded.grid, FieldConfig(), speed, reachable_mask(loaded.grid, speed),
                          landmark_seed=FieldTrainConfig().seed + 7)
    return model.eval(), "untrained default (the demo scene's landmarks)"


def _query_points(model, n: int, rng) -> np.ndarray:
    """``[n, 2]`` [m] uniform over the landmark grid of a landmark field (where the planner queries), over the
    normalisation box (its longer side spans the scene) otherwise."""
    if model.uses_landmarks:
        ny, nx = model.landmark_times.shape[1:]
        lo = model.landmark_origin.numpy().astype(np.float64)
        return lo + rng.uniform(0.0, 1.0, (n, 2)) * np.array([nx, ny]) * float(model.landmark_resolution)
    centre, half = model.centre.numpy().astype(np.float64), float(model.half_extent)
    return centre + half * rng.uniform(-1.0, 1.0, (n, 2))


def run_benchmark(args) -> dict:
    import torch

    from ..errors import ArgumentError

    for name in ("points", "repeats", "threads"):
        if getattr(args, name) < 1:
            raise ArgumentError(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    model, source = _field(args.field)
    rng = np.random.default_rng(args.seed)
    pts = _query_points(model, args.points + 1, rng)
    xs = torch.as_tensor(pts[:-1], dtype=torch.float32)
    xg = torch.as_tensor(pts[-1:], dtype=torch.float32)

    def reference(x):
        x = x.clone().requires_grad_(True)
        t = model(x, xg)
        (g,) = torch.autograd.grad(t.sum(), x)
        return t.detach(), g

    def planner(x):
        return model.time_and_grad(x, xg, goal_grad=False)[:2]

    def forward():
        with torch.no_grad():
            return model(xs, xg)

    t_ref, g_ref = reference(xs)
    t_fast, g_fast = planner(xs)
    # per point, against the gradient's norm plus 1e-3 s/m (where the gradient nearly vanishes float32 leaves noise)
    err = torch.linalg.vector_norm(g_fast - g_ref, dim=1) / (torch.linalg.vector_norm(g_ref, dim=1) + 1e-3)
    timed = {name: time_call(fn, args.repeats, warmup=3, min_seconds=0.02)["median_s"] * 1e3 for name, fn in (
        ("reference_query_ms", lambda: reference(xs)), ("planner_query_ms", lambda: planner(xs)),
        ("forward_ms", forward), ("reference_one_point_ms", lambda: reference(xs[:1])),
        ("planner_one_point_ms", lambda: planner(xs[:1])))}
    return {
        "field": source, "encoding": model.config.encoding,
        "landmarks": model.config.landmarks if model.uses_landmarks else 0,
        "parameters": model.num_parameters(), "points": args.points, "torch_threads": torch.get_num_threads(),
        **timed,
        "speedup": timed["reference_query_ms"] / timed["planner_query_ms"],
        "planner_over_forward": timed["planner_query_ms"] / timed["forward_ms"],
        "one_point_speedup": timed["reference_one_point_ms"] / timed["planner_one_point_ms"],
        "time_bit_identical": bool(torch.equal(t_fast, t_ref)),
        "max_grad_rel_diff": float(err.max()),
    }
