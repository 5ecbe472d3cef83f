"""``pcntf bench``: benchmarks that print JSON and compare against reference implementations in the same run."""

from __future__ import annotations

import importlib

BENCHMARKS = {
    "rollout": "differentiable rollouts: Warp vs NumPy (forward) and torch autograd (forward+backward)",
    "eikonal": "grid Eikonal solver vs scikit-fmm",
    "scene": "map import and scene load at 500^2..4000^2 cells vs the quadratic reference rasteriser",
    "planner": "ELWM's planner-time latent rollout (32 candidates x 8 steps) vs the reference integrator",
    "field": "the time field's query with gradients (32 x 9 points): the planner's reverse pass vs autograd",
    "wm": "world models: data, ELWM and generic x seeds, floor/oracle MLPs, every split (about 40-70 min on 2 cores)",
}


def register(sub) -> None:
    p = sub.add_parser("bench", help="run a benchmark (JSON)", description="Benchmarks; ratios against reference "
                       "implementations measured in the same run (absolute times depend on the machine).")
    bs = p.add_subparsers(dest="bench_command", metavar="BENCHMARK", required=True)
    for name, text in BENCHMARKS.items():
        b = bs.add_parser(name, help=text, description=text)
        b.add_argument("--json", action="store_true", help="accepted for uniformity: the report is always JSON")
        module = importlib.import_module(f"..bench.{name}", __package__)
        if hasattr(module, "OUT_FOLDER"):
            b.add_argument("--out", default=None, help=f"the benchmark's folder (its models and {module.OUT_FOLDER})")
        else:
            b.add_argument("--out", default=None, help="also write the JSON report to this file")
        if hasattr(module, "add_arguments"):
            module.add_arguments(b)
        b.set_defaults(func=run, bench_module=module)


def run(args) -> int:
    import json
    from pathlib import Path

    from ..io import _json_default, write_json

    report = args.bench_module.run_benchmark(args)
    if args.out:
        folder_report = getattr(args.bench_module, "OUT_FOLDER", None)
        write_json(Path(args.out) / folder_report if folder_report else args.out, report)
    print(json.dumps(report, indent=2, default=_json_default))
    return 0
