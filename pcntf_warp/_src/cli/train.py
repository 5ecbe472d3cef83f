"""``pcntf train wm``: train ELWM or the generic world model on a simulated dataset."""

from __future__ import annotations

from .args import add_force, positive_float, positive_int, seed

DEFAULT_DATA = "data/wm"
QUICK_DATA = "data/wm_quick"


def register(sub) -> None:
    p = sub.add_parser("train", help="train models", description="Train the project's models.")
    ts = p.add_subparsers(dest="train_command", metavar="MODEL", required=True)
    w = ts.add_parser("wm", help="train a world model (ELWM or the generic baseline)",
                      description="Train ELWM or the capacity-matched generic world model on the train/val splits of "
                      "a dataset (simulated first if the folder does not exist or is empty). Writes checkpoint.pt "
                      "(selected), last.pt, config.json, history.json and loss_curves.png to --out, built in a "
                      "temporary sibling folder and swapped in when training ends; an existing training folder is "
                      "replaced only with --force. Training runs its --steps; --max-minutes adds an opt-in "
                      "wall-clock limit, and a run it cuts is marked truncated_by_time_limit.")
    w.add_argument("--model", required=True, choices=["elwm", "generic"])
    w.add_argument("--out", required=True, help="training folder")
    w.add_argument("--data", default=None, help=f"dataset folder (default {DEFAULT_DATA}, or {QUICK_DATA} with "
                   "--quick); generated if it does not exist or is empty")
    w.add_argument("--quick", action="store_true", help="tiny dataset and model, trains in seconds (tests)")
    w.add_argument("--steps", type=positive_int, default=None, help="override the number of optimisation steps")
    w.add_argument("--seed", type=seed, default=None, help="override the training seed, an integer in [0, 2**32)")
    w.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's)")
    w.add_argument("--device", default=None, help="torch device, cpu or cuda:N")
    w.add_argument("--max-minutes", type=positive_float, default=None,
                   help="opt-in wall-clock limit: stop after this many minutes even if --steps are not done (the "
                   "run is then marked truncated_by_time_limit); default: no limit")
    add_force(w)
    w.add_argument("--json", action="store_true", help="print the result summary as JSON")
    w.set_defaults(func=run)


def ensure_dataset(root, quick: bool, progress: bool = True):
    """The dataset at ``root``, simulated first when the folder does not exist or is empty."""
    from pathlib import Path

    from ..data import DatasetConfig, generate_dataset
    from ..errors import DatasetError

    r = Path(root)
    if not (r / "manifest.json").exists():
        if r.is_dir() and any(r.iterdir()):
            raise DatasetError(f"dataset folder {str(root)!r} holds no manifest.json (an incomplete or foreign "
                               f"folder); run `pcntf data generate --out {root} --force` to replace it")
        generate_dataset(root, DatasetConfig.quick() if quick else DatasetConfig(), progress=progress)
    return root


def run(args) -> int:
    import sys

    from ..wm.train import check_training_folder, torch_device, train_from_root
    from . import emit

    check_training_folder(args.out, args.force)  # before any simulation or training
    if args.device is not None:
        torch_device(args.device)
    root = ensure_dataset(args.data or (QUICK_DATA if args.quick else DEFAULT_DATA), args.quick,
                          progress=not args.json)
    overrides = {k: v for k, v in (("steps", args.steps), ("seed", args.seed), ("threads", args.threads),
                                   ("max_minutes", args.max_minutes)) if v is not None}
    if args.json:
        overrides["progress"] = False
    result = train_from_root(args.model, root, args.out, quick=args.quick, device=args.device, force=args.force,
                             **overrides)
    summary = {"model": args.model, "out": str(result.out_dir), "data": str(root), "best_step": result.best_step,
               "best_val": result.best_val, "elapsed_s": result.elapsed_s,
               "params": result.model.num_parameters(), "steps_run": result.steps_run,
               "steps_planned": result.steps_planned, "truncated_by_time_limit": result.truncated_by_time_limit}
    if result.truncated_by_time_limit:
        print(f"pcntf train: note: --max-minutes {args.max_minutes:g} ended training after {result.steps_run} of "
              f"{result.steps_planned} steps; {result.out_dir} is marked truncated_by_time_limit", file=sys.stderr)
    emit(summary, args.json, lambda s: [f"trained {s['model']} ({s['params']} parameters) in {s['elapsed_s']:.0f} s;"
                                         f" best step {s['best_step']}, validation loss "
                                         f"{s['best_val'].get('loss', float('nan')):.4f}; "
                                         + (f"TRUNCATED by the time limit after {s['steps_run']} of "
                                            f"{s['steps_planned']} steps; " if s["truncated_by_time_limit"] else "")
                                         + f"wrote {s['out']}"])
    return 0
