"""``pcntf bench wm``: the whole world-model protocol in one command, printing one JSON report.

1. the dataset (``--data``, default ``data/wm``; simulated when absent) with its extrapolation splits;
2. for each of ``--seeds`` seeds: ELWM and the generic world model (``pcntf train wm``'s default preset, bounded by
   steps), the proprioception-only MLP (floor) and the oracle MLP given the true regime (ceiling);
3. :func:`~pcntf_warp._src.wm.benchmark.evaluate_benchmark` on every split, with a randomly initialised ELWM;
4. the report: ``results`` (``{split: {model: {metric, metric_sd}}}``, the shape of ``pcntf eval wm --json``),
   ``discrimination`` (can the splits tell models apart), ``identifiability`` (the probes' ceiling: the R^2 of a
   network trained on the regime labels from the same history, one per seed,
   :func:`~pcntf_warp._src.wm.benchmark.regime_identifiability`), ``targets``, per-stage times and the folders.

Training folders live in ``--out`` (``elwm_seed0``, ``generic_seed0``, ``mlp_seed0``, ...); a folder that already
holds a finished model is reused (so an interrupted benchmark continues where it stopped) if its stored
configuration is the one this run would train (a world model trained under other defaults or overrides is refused,
naming the fields), ``--force`` retrains everything. ``--quick`` uses the quick dataset and presets (a smoke test
in about a minute).
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import replace
from pathlib import Path

#: ``--out`` names the benchmark's folder (training folders and ``bench.json``), not a report file.
OUT_FOLDER = "bench.json"


def stale_settings(folder: Path, model_cfg, train_cfg) -> list[str]:
    """The settings in which the world model stored in ``folder`` differs from ``model_cfg`` / ``train_cfg`` (the
    data-dependent sizes aside, and the training fields that do not alter the optimisation, those a resumed run may
    change; a field the checkpoint predates counts as the value it had before it existed, ``config.LEGACY_VALUES``,
    or else as its default)."""
    from dataclasses import asdict

    from ..wm.checkpoint import CHECKPOINT_NAME, read_checkpoint, train_config_of
    from ..wm.config import ELWMConfig, TrainConfig, config_from_dict
    from ..wm.train import DATA_SIZED_FIELDS, RESUME_OVERRIDES

    data = read_checkpoint(folder / CHECKPOINT_NAME, label="--out")
    stored = (config_from_dict(ELWMConfig, data["config"]), train_config_of(data) or TrainConfig())
    run_only = tuple(f for f in RESUME_OVERRIDES if f != "steps")
    out = []
    for old, new, skip in zip(stored, (model_cfg, train_cfg), (DATA_SIZED_FIELDS, run_only)):
        for key, value in asdict(new).items():
            if key not in skip and getattr(old, key) != value:
                out.append(f"{key}={getattr(old, key)!r} (this run: {value!r})")
    return out


def add_arguments(b) -> None:
    from ..cli.args import add_force, positive_int

    b.add_argument("--seeds", type=positive_int, default=3, help="trained instances per model (default 3)")
    b.add_argument("--data", default=None, help="dataset folder (default data/wm, or data/wm_quick with --quick); "
                   "simulated if absent")
    b.add_argument("--quick", action="store_true", help="quick dataset and presets (smoke test)")
    b.add_argument("--steps", type=positive_int, default=None, help="override the world models' training steps")
    b.add_argument("--reference-steps", type=positive_int, default=None,
                   help="override the reference MLPs' training steps (default 3000; quick 300)")
    b.add_argument("--threads", type=positive_int, default=2, help="torch threads (default 2)")
    b.add_argument("--ablations", default="", help="comma-separated ELWM ablations to train and evaluate as rows "
                   "elwm:<name> (from: paper_objective, no_command_history, sig_all, no_slow, phys_tie, "
                   "one_grad_iter, port_m, regime_id, regime_port_m, payload_affine; 'all' for every one); "
                   "default none")
    b.add_argument("--ablation-seeds", type=positive_int, default=1,
                   help="seeds per ablation (the first N of --seeds; default 1)")
    add_force(b)


def run_benchmark(args) -> dict:
    import torch

    from ..data.paths import DEFAULT_DATA, QUICK_DATA
    from ..data.store import ensure_dataset, load_split
    from ..errors import ArgumentError
    from ..io import output_folder
    from ..wm.benchmark import (
        ABLATIONS,
        aggregate,
        benchmark_targets,
        benchmark_windows,
        discrimination,
        evaluate_from_dirs,
        regime_identifiability,
    )
    from ..wm.checkpoint import CHECKPOINT_NAME
    from ..wm.config import preset
    from ..wm.reference import REFERENCE_NAME, ReferenceConfig, save_reference, train_reference
    from ..wm.train import default_loader, train_from_root

    if not args.out:
        raise ArgumentError("pcntf bench wm needs --out DIR (its training folders and report go there)")
    ablations = [a.strip() for a in args.ablations.split(",") if a.strip()]
    if ablations == ["all"]:
        ablations = list(ABLATIONS)
    bad = [a for a in ablations if a not in ABLATIONS]
    if bad:
        raise ArgumentError(f"--ablations: unknown {bad}; choose from {', '.join(ABLATIONS)} or all")
    out = Path(args.out)
    root = args.data or (QUICK_DATA if args.quick else DEFAULT_DATA)
    previous = torch.get_num_threads()
    torch.set_num_threads(args.threads)
    times, folders = {}, {k: [] for k in ("elwm", "generic", "mlp", "oracle", *(f"elwm:{a}" for a in ablations))}
    start = time.monotonic()
    with contextlib.ExitStack() as restore:
        restore.callback(torch.set_num_threads, previous)
        restore.enter_context(output_folder(out))  # a run stopped before its first model leaves no empty --out
        t0 = time.monotonic()
        ensure_dataset(root, args.quick)
        times["data_s"] = time.monotonic() - t0
        ref_train = None
        for seed in range(args.seeds):
            runs = [("elwm", "elwm", {}, {}), ("generic", "generic", {}, {})]
            if seed < args.ablation_seeds:
                runs += [(f"elwm:{a}", "elwm", *ABLATIONS[a]) for a in ablations]
            for row, kind, model_overrides, train_overrides in runs:
                folder = out / f"{row.replace(':', '_')}_seed{seed}"
                folders[row].append(str(folder))
                overrides = {"seed": seed, "threads": args.threads, **train_overrides}
                if args.steps:
                    overrides["steps"] = args.steps
                if (folder / CHECKPOINT_NAME).is_file() and not args.force:
                    mcfg, tcfg = preset(args.quick)
                    stale = stale_settings(folder, replace(mcfg, **model_overrides), replace(tcfg, **overrides))
                    if stale:
                        raise ArgumentError(f"--out: {str(folder)!r} holds a {row} model trained with other "
                                            f"settings ({'; '.join(stale)}); pass --force to retrain it, or give "
                                            "another --out")
                    continue
                t0 = time.monotonic()
                train_from_root(kind, root, folder, quick=args.quick, force=True, model_overrides=model_overrides,
                                **overrides)
                times[f"train_{folder.name}_s"] = time.monotonic() - t0
            for kind in ("mlp", "oracle"):
                folder = out / f"{kind}_seed{seed}"
                folders[kind].append(str(folder))
                if (folder / REFERENCE_NAME).is_file() and not args.force:
                    continue
                if ref_train is None:
                    ref_train = load_split(root, "train", history=8, horizon=32, stride=2)
                steps = args.reference_steps or (300 if args.quick else 3000)
                t0 = time.monotonic()
                model, record = train_reference(ref_train, ReferenceConfig(kind=kind, seed=seed, steps=steps))
                save_reference(folder, model, record)
                times[f"train_{folder.name}_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        results = evaluate_from_dirs(folders, root)
        times["eval_s"] = time.monotonic() - t0
        t0 = time.monotonic()
        probe_train, probe_val = default_loader(root, "train"), benchmark_windows(root, "val")  # the probes' windows
        identifiability = aggregate([regime_identifiability(probe_train, probe_val, seed=seed,
                                                            steps=300 if args.quick else 3000)
                                     for seed in range(args.seeds)])
        times["identifiability_s"] = time.monotonic() - t0
    times["total_s"] = time.monotonic() - start
    return {"benchmark": "wm", "data": str(root), "seeds": args.seeds, "quick": bool(args.quick),
            "results": results, "discrimination": discrimination(results), "identifiability": identifiability,
            "targets": benchmark_targets(results),
            "times": times, "folders": folders}
