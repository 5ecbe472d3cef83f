"""``pcntf train wm``: train ELWM or the generic world model on a simulated dataset."""

from __future__ import annotations

from ..data.paths import DEFAULT_DATA, QUICK_DATA
from .args import add_force, nonnegative_int, positive_float, positive_int, seed


def register(sub) -> None:
    p = sub.add_parser("train", help="train models", description="Train the project's models.")
    ts = p.add_subparsers(dest="train_command", metavar="MODEL", required=True)
    w = ts.add_parser("wm", help="train a world model (ELWM or the generic baseline)",
                      description="Train ELWM or the capacity-matched generic world model on the train/val splits of "
                      "a dataset (simulated first if the folder does not exist or is empty). Writes checkpoint.pt "
                      "(selected), last.pt, config.json, history.json and loss_curves.png to --out, built in a "
                      "temporary sibling folder and swapped in when training ends; an existing training folder is "
                      "replaced only with --force. Training runs its --steps; --max-minutes adds an opt-in "
                      "wall-clock limit, and a run it cuts is marked truncated_by_time_limit. --resume DIR "
                      "continues a run. Under torchrun (WORLD_SIZE > 1) it trains with DistributedDataParallel "
                      "(gloo on CPU, nccl on CUDA); only rank 0 writes.")
    w.add_argument("--model", choices=["elwm", "generic"], default=None,
                   help="model to train (required unless --resume, which reads it from the run)")
    w.add_argument("--out", default=None, help="training folder (required unless --resume)")
    w.add_argument("--data", default=None, help=f"dataset folder (default {DEFAULT_DATA}, or {QUICK_DATA} with "
                   "--quick; with --resume, the run's own); generated if it does not exist or is empty")
    w.add_argument("--quick", action="store_true", help="tiny dataset and model, trains in seconds (tests)")
    w.add_argument("--steps", type=positive_int, default=None, help="override the number of optimisation steps "
                   "(with --resume: extend the run to this many steps)")
    w.add_argument("--seed", type=seed, default=None, help="override the training seed, an integer in [0, 2**32)")
    w.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: torch's)")
    w.add_argument("--workers", type=nonnegative_int, default=None,
                   help="DataLoader worker processes cutting the windows (default 0: in the training process)")
    w.add_argument("--device", default=None, help="torch device, cpu or cuda:N (under torchrun: cpu or cuda, "
                   "each rank taking cuda:LOCAL_RANK)")
    w.add_argument("--max-minutes", type=positive_float, default=None,
                   help="opt-in wall-clock limit: stop after this many minutes even if --steps are not done (the "
                   "run is then marked truncated_by_time_limit); default: no limit")
    w.add_argument("--stop-after", type=positive_int, default=None, metavar="N",
                   help="end this invocation after N more optimisation steps, writing a folder that --resume "
                   "continues (the learning-rate schedule stays that of --steps)")
    w.add_argument("--payload-affine", action="store_true",
                   help="the payload reaches the model only as the payload ratio of an inertia and a dissipation "
                   "affine in it (ELWMConfig.payload_affine; the generic model gets the ratio as an input)")
    w.add_argument("--resume", default=None, metavar="DIR",
                   help="continue the run in training folder DIR from its last.pt (optimizer, step, RNG and data "
                   "order restored) and write DIR back when it ends")
    add_force(w)
    w.add_argument("--json", action="store_true", help="print the result summary as JSON")
    w.set_defaults(func=run)

    from .field import register_train as register_field

    register_field(ts)

    from .finetune import register_train as register_finetune

    register_finetune(ts)


def _init_distributed(device):
    """Join the torchrun process group when ``WORLD_SIZE`` > 1 (gloo on CPU, nccl on CUDA); return the device
    of this rank and whether a group was created here."""
    import os

    import torch
    import torch.distributed as dist

    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or dist.is_initialized():
        return device, False
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if device is not None and device.startswith("cuda"):
        device = f"cuda:{local}"
        torch.cuda.set_device(local)
        backend = "nccl"
    else:
        backend = "gloo"
    dist.init_process_group(backend)
    return device, True


def run(args) -> int:
    import os
    import sys

    import torch

    from ..errors import ArgumentError
    from ..wm.train import (
        check_training_folder,
        default_loader,
        read_resume_state,
        resume_training,
        torch_device,
        train_from_root,
    )
    from . import emit

    if args.resume is None and (args.model is None or args.out is None):
        raise ArgumentError("--model and --out are required (unless --resume DIR continues a run)")
    if args.resume is not None:
        if args.out is not None and os.path.abspath(args.out) != os.path.abspath(args.resume):
            raise ArgumentError("--resume writes the run back into its own folder; drop --out")
        for flag, value in (("--seed", args.seed), ("--quick", args.quick or None), ("--force", args.force or None),
                            ("--payload-affine", args.payload_affine or None)):
            if value is not None:
                raise ArgumentError(f"{flag} cannot be combined with --resume (the run keeps its own)")
        resumed = read_resume_state(args.resume)  # verified before any data is read
    elif int(os.environ.get("RANK", "0")) == 0:
        check_training_folder(args.out, args.force)  # before any simulation or training
    if args.device is not None:
        torch_device(args.device.split(":")[0] if os.environ.get("WORLD_SIZE", "1") != "1" else args.device)
    if args.threads is not None:
        torch.set_num_threads(args.threads)  # the CLI process only; library training restores its threads
    device, own_group = _init_distributed(args.device)
    try:
        import torch.distributed as dist

        rank = dist.get_rank() if dist.is_initialized() else 0
        overrides = {k: v for k, v in (("steps", args.steps), ("max_minutes", args.max_minutes),
                                       ("workers", args.workers)) if v is not None}
        if args.json or rank != 0:
            overrides["progress"] = False
        if device is not None:
            overrides["device"] = device
        if args.resume is not None:
            root = args.data or resumed.get("resume", {}).get("data") or DEFAULT_DATA  # never simulated here
            result = resume_training(args.resume, default_loader(root, "train"), default_loader(root, "val"),
                                     stop_after=args.stop_after, model=args.model, data_root=root, **overrides)
            kind, out = resumed["model"], args.resume
        else:
            root = args.data or (QUICK_DATA if args.quick else DEFAULT_DATA)
            if rank == 0:
                from ..data.store import ensure_dataset

                ensure_dataset(root, args.quick, progress=not args.json)
            if own_group:
                dist.barrier()
            if args.seed is not None:
                overrides["seed"] = args.seed
            overrides.pop("device", None)
            result = train_from_root(args.model, root, args.out, quick=args.quick, device=device, force=args.force,
                                     stop_after=args.stop_after,
                                     model_overrides={"payload_affine": True} if args.payload_affine else None,
                                     **overrides)
            kind, out = args.model, args.out
        if own_group:
            dist.barrier()
    finally:
        if own_group:
            dist.destroy_process_group()
    if rank != 0:
        return 0
    summary = {"model": kind, "out": str(out), "data": str(root), "best_step": result.best_step,
               "best_val": result.best_val, "elapsed_s": result.elapsed_s,
               "params": result.model.num_parameters(), "steps_run": result.steps_run,
               "steps_planned": result.steps_planned, "truncated_by_time_limit": result.truncated_by_time_limit}
    if result.truncated_by_time_limit:
        print(f"pcntf train: note: --max-minutes {args.max_minutes:g} ended training after {result.steps_run} of "
              f"{result.steps_planned} steps; {out} is marked truncated_by_time_limit", file=sys.stderr)
    emit(summary, args.json, lambda s: [f"trained {s['model']} ({s['params']} parameters) in {s['elapsed_s']:.0f} s;"
                                         f" best step {s['best_step']}, validation loss "
                                         f"{s['best_val'].get('loss', float('nan')):.4f}; "
                                         + (f"TRUNCATED by the time limit after {s['steps_run']} of "
                                            f"{s['steps_planned']} steps; " if s["truncated_by_time_limit"] else "")
                                         + (f"stopped after {s['steps_run']} of {s['steps_planned']} steps "
                                            "(continue with --resume); " if s["steps_run"] < s["steps_planned"]
                                            and not s["truncated_by_time_limit"] else "")
                                         + f"wrote {s['out']}"])
    return 0
