"""Train ELWM and the generic world model on the default dataset, then evaluate both (the paper's Tables 1-2).

Run: ``.venv/bin/python train/train_world_models.py [--quick] [--out runs/wm]``

Success looks like: both training folders hold checkpoint.pt and loss_curves.png; ``eval.json`` holds
``{split: {model: {metric: value}}}`` for ``heldout_regime`` and ``heldout_scene``, with ELWM's energy residual
near 1e-7 and its dissipated power non-negative on every step.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pcntf_warp._src.cli.train import DEFAULT_DATA, QUICK_DATA, ensure_dataset
from pcntf_warp._src.io import write_json
from pcntf_warp._src.wm.evaluate import check_targets, evaluate_from_dirs, format_tables
from pcntf_warp._src.wm.train import train_from_root


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny data and models (seconds)")
    parser.add_argument("--out", default="runs/wm", help="output folder (default runs/wm)")
    parser.add_argument("--data", default=None, help="dataset folder")
    args = parser.parse_args(argv)
    root = ensure_dataset(args.data or (QUICK_DATA if args.quick else DEFAULT_DATA), args.quick)
    out = Path(args.out)
    for kind in ("elwm", "generic"):
        train_from_root(kind, root, out / kind, quick=args.quick)
    results = evaluate_from_dirs(out / "elwm", out / "generic", root)
    write_json(out / "eval.json", {"results": results, "targets": check_targets(results)})
    print(format_tables(results))
    print(json.dumps(check_targets(results), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
