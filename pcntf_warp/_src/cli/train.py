"""``pcntf train wm``: train ELWM or the generic world model on a simulated dataset."""

from __future__ import annotations

DEFAULT_DATA = "data/wm"
QUICK_DATA = "data/wm_quick"


def register(sub) -> None:
    p = sub.add_parser("train", help="train models", description="Train the project's models.")
    ts = p.add_subparsers(dest="train_command", metavar="MODEL", required=True)
    w = ts.add_parser("wm", help="train a world model (ELWM or the generic baseline)",
                      description="Train ELWM or the capacity-matched generic world model on the train/val splits of "
                      "a dataset (simulated first if the folder has none). Writes checkpoint.pt (selected), last.pt, "
                      "config.json, history.json and loss_curves.png to --out.")
    w.add_argument("--model", required=True, choices=["elwm", "generic"])
    w.add_argument("--out", required=True, help="training folder")
    w.add_argument("--data", default=None, help=f"dataset folder (default {DEFAULT_DATA}, or {QUICK_DATA} with "
                   "--quick); generated if it holds no dataset")
    w.add_argument("--quick", action="store_true", help="tiny dataset and model, trains in seconds (tests)")
    w.add_argument("--steps", type=int, default=None, help="override the number of optimisation steps")
    w.add_argument("--seed", type=int, default=None, help="override the training seed")
    w.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    w.add_argument("--device", default=None, help="torch device, cpu or cuda:N")
    w.add_argument("--json", action="store_true", help="print the result summary as JSON")
    w.set_defaults(func=run)


def ensure_dataset(root, quick: bool, progress: bool = True):
    """The dataset at ``root``, simulated first when the folder holds none."""
    from pathlib import Path

    from ..data import DatasetConfig, generate_dataset

    if not (Path(root) / "manifest.json").exists():
        generate_dataset(root, DatasetConfig.quick() if quick else DatasetConfig(), progress=progress)
    return root


def run(args) -> int:
    from ..wm.train import train_from_root
    from . import emit

    root = ensure_dataset(args.data or (QUICK_DATA if args.quick else DEFAULT_DATA), args.quick,
                          progress=not args.json)
    overrides = {k: v for k, v in (("steps", args.steps), ("seed", args.seed), ("threads", args.threads))
                 if v is not None}
    if args.json:
        overrides["progress"] = False
    result = train_from_root(args.model, root, args.out, quick=args.quick, device=args.device, **overrides)
    summary = {"model": args.model, "out": str(result.out_dir), "data": str(root), "best_step": result.best_step,
               "best_val": result.best_val, "elapsed_s": result.elapsed_s,
               "params": result.model.num_parameters(), "steps_run": result.history[-1]["step"] if result.history
               else 0}
    emit(summary, args.json, lambda s: [f"trained {s['model']} ({s['params']} parameters) in {s['elapsed_s']:.0f} s;"
                                         f" best step {s['best_step']}, validation loss "
                                         f"{s['best_val'].get('loss', float('nan')):.4f}; wrote {s['out']}"])
    return 0
