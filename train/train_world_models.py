"""Train ELWM and the generic world model on the default dataset, then evaluate both (the paper's Tables 1-2).

Run: ``.venv/bin/python train/train_world_models.py [--quick] [--out runs/wm] [--force] [--max-minutes M]``

Success looks like: both training folders hold checkpoint.pt and loss_curves.png; ``eval.json`` holds
``{split: {model: {metric: value}}}`` for ``val``, the extrapolation splits and ``heldout_scene``, with ELWM's
energy residual near 1e-7 and its dissipated power non-negative on every step. (One seed and no reference rows:
``pcntf bench wm`` runs the whole benchmark protocol.)

Existing outputs (``OUT/elwm``, ``OUT/generic``, ``OUT/eval.json``) are replaced only with ``--force``; all three are
checked before anything runs. Training is bounded by steps; ``--max-minutes`` is an opt-in per-model time limit,
and a run it cuts is marked ``truncated_by_time_limit`` in its folder and in ``eval.json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from pcntf_warp.data import DEFAULT_DATA, QUICK_DATA, ensure_dataset
from pcntf_warp.errors import PcntfError
from pcntf_warp.wm import (
    benchmark_targets,
    check_training_folder,
    claim_output,
    evaluate_from_dirs,
    format_tables,
    train_from_root,
    write_json,
)


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return value


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny data and models (seconds)")
    parser.add_argument("--out", default="runs/wm", help="output folder (default runs/wm)")
    parser.add_argument("--data", default=None, help="dataset folder")
    parser.add_argument("--max-minutes", type=_positive_float, default=None,
                        help="opt-in wall-clock limit per model (default: none; training runs its steps)")
    parser.add_argument("--force", action="store_true", help="replace existing outputs (atomically)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    try:
        for kind in ("elwm", "generic"):
            check_training_folder(out / kind, args.force)
        claim_output(out / "eval.json", args.force, "results file")
        root = ensure_dataset(args.data or (QUICK_DATA if args.quick else DEFAULT_DATA), args.quick)
        overrides = {"max_minutes": args.max_minutes} if args.max_minutes is not None else {}
        for kind in ("elwm", "generic"):
            r = train_from_root(kind, root, out / kind, quick=args.quick, force=args.force, **overrides)
            if r.truncated_by_time_limit:
                print(f"note: --max-minutes ended {kind} training after {r.steps_run} of {r.steps_planned} steps",
                      file=sys.stderr)
        results = evaluate_from_dirs({"elwm": [out / "elwm"], "generic": [out / "generic"]}, root)
    except PcntfError as exc:
        print(f"train_world_models: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("train_world_models: interrupted; partial outputs were removed", file=sys.stderr)
        return 130
    write_json(out / "eval.json", {"results": results, "targets": benchmark_targets(results)})
    print(format_tables(results))
    print(json.dumps(benchmark_targets(results), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
