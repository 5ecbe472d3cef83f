"""``pcntf bench wm``: the whole world-model protocol in one command, printing one JSON report.

1. the dataset (``--data``, default ``data/wm``; simulated when absent) with its extrapolation splits;
2. for each of ``--seeds`` seeds: ELWM and the generic world model (``pcntf train wm``'s default preset, bounded by
   steps), the proprioception-only MLP (floor) and the oracle MLP given the true regime (ceiling);
3. :func:`~pcntf_warp._src.wm.benchmark.evaluate_benchmark` on every split, with a randomly initialised ELWM;
4. the report: ``results`` (``{split: {model: {metric, metric_sd}}}``, the shape of ``pcntf eval wm --json``),
   ``discrimination`` (can the splits tell models apart), ``identifiability`` (the probes' ceiling: the R^2 of a
   network trained on the regime labels from the same history, one per seed,
   :func:`~pcntf_warp._src.wm.benchmark.regime_identifiability`), ``targets``, per-stage times and the folders.

The models train in ``--workers`` processes (default: one per core, so two on a 2-core machine), each with
``--threads`` torch threads (default: cores / workers); the longest trainings (ELWM and its ablations) start first.
Every model's seed is fixed, so for the same ``--threads`` the figures do not depend on how many workers trained
them; a different thread count changes torch's rounding (the 3-seed table came out the same to the digits shown
trained with 1 thread two at a time and with 2 threads one at a time). Each worker holds its own copy of the
training windows (about 0.7 GB a process).

Training folders live in ``--out`` (``elwm_seed0``, ``generic_seed0``, ``mlp_seed0``, ...); a folder that already
holds a finished model is reused (so an interrupted benchmark continues where it stopped) if its stored
configuration is the one this run would train (a world model trained under other defaults or overrides is refused,
naming the fields), ``--force`` retrains everything. ``--quick`` uses the quick dataset and presets (a smoke test
in about a minute).
"""

from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

#: ``--out`` names the benchmark's folder (training folders and ``bench.json``), not a report file.
OUT_FOLDER = "bench.json"

#: Training order by expected cost, longest first (an ELWM takes about 3x the generic model or a reference MLP), so
#: the workers finish together.
COST_RANK = {"elwm": 0, "generic": 1, "mlp": 2, "oracle": 2}


@dataclass(frozen=True)
class TrainJob:
    """One model the benchmark trains: its report ``row`` (``elwm``, ``generic``, ``mlp``, ``oracle`` or
    ``elwm:<ablation>``), the model ``kind`` and the folder it is written to."""

    row: str
    kind: str
    seed: int
    folder: str
    model_overrides: dict = field(default_factory=dict)
    train_overrides: dict = field(default_factory=dict)


def schedule(jobs: list[TrainJob]) -> list[TrainJob]:
    """``jobs`` longest first (:data:`COST_RANK`), in their given order within a rank."""
    return sorted(jobs, key=lambda job: COST_RANK[job.kind])


def train_job(job: TrainJob, index: int, root: str, quick: bool, reference_steps: int, threads: int,
              progress: bool) -> float:
    """Train ``job`` on the dataset at ``root`` with ``threads`` torch threads (``progress``: the training's own
    bar, else none); returns its time [s]. A worker function of :func:`~pcntf_warp._src.parallel.map_items`
    (module level, picklable arguments)."""
    from ..data.store import load_split
    from ..runtime import torch_threads
    from ..wm.reference import ReferenceConfig, save_reference, train_reference
    from ..wm.train import train_from_root

    t0 = time.monotonic()
    with torch_threads(threads):
        if job.kind in ("elwm", "generic"):
            quiet = {} if progress else {"progress": False}
            train_from_root(job.kind, root, job.folder, quick=quick, force=True,
                            model_overrides=job.model_overrides, threads=threads, **{**job.train_overrides, **quiet})
        else:
            cfg = ReferenceConfig(kind=job.kind, seed=job.seed, steps=reference_steps)
            # loaded per model (1-2 s, under 1% of its training), never cached by path: a dataset regenerated
            # in place must not be trained on stale windows
            windows = load_split(root, "train", history=cfg.history, horizon=cfg.horizon, stride=2)
            model, record = train_reference(windows, cfg, progress=progress)
            save_reference(Path(job.folder), model, record)
    return time.monotonic() - t0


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


def clean_after_stop(jobs: list[TrainJob]) -> None:
    """Remove what ``jobs`` stopped mid-way left behind: a worker ended by ``terminate()`` skips its own clean-up,
    so its training folder's temporary (and a reference MLP's half-written file) would stay in ``--out``."""
    from ..io import recover_and_clean
    from ..wm.reference import REFERENCE_NAME

    for job in jobs:
        folder = Path(os.path.abspath(job.folder))
        if job.kind in ("elwm", "generic"):
            recover_and_clean(folder)  # written as a whole folder (atomic_folder)
        else:
            recover_and_clean(folder / REFERENCE_NAME)  # one file in the folder (atomic_path)
            with contextlib.suppress(OSError):
                folder.rmdir()  # only when nothing else is in it


def add_arguments(b) -> None:
    from ..cli.args import add_force, positive_int

    b.add_argument("--seeds", type=positive_int, default=3, help="trained instances per model (default 3)")
    b.add_argument("--data", default=None, help="dataset folder (default data/wm, or data/wm_quick with --quick); "
                   "simulated if absent")
    b.add_argument("--quick", action="store_true", help="quick dataset and presets (smoke test)")
    b.add_argument("--steps", type=positive_int, default=None, help="override the world models' training steps")
    b.add_argument("--reference-steps", type=positive_int, default=None,
                   help="override the reference MLPs' training steps (default 3000; quick 300)")
    b.add_argument("--workers", type=positive_int, default=None, metavar="N",
                   help="train the models in N processes (default: one per core, at most one per model; each holds "
                   "its own copy of the training windows, about 0.7 GB)")
    b.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads per training process, and of the data, evaluation and probe stages (default: "
                   "cores / workers for training, at least 1; every core for the rest)")
    b.add_argument("--ablations", default="", help="comma-separated ELWM ablations to train and evaluate as rows "
                   "elwm:<name> (from: paper_objective, no_command_history, sig_all, no_slow, phys_tie, "
                   "one_grad_iter, port_m, regime_id, regime_port_m, payload_affine; 'all' for every one); "
                   "default none")
    b.add_argument("--ablation-seeds", type=positive_int, default=1,
                   help="seeds per ablation (the first N of --seeds; default 1)")
    add_force(b)


def run_benchmark(args) -> dict:
    import sys

    from tqdm import tqdm

    from ..data.paths import DEFAULT_DATA, QUICK_DATA
    from ..data.store import ensure_dataset
    from ..errors import ArgumentError
    from ..io import output_folder
    from ..parallel import map_items
    from ..runtime import default_threads, torch_threads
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
    from ..wm.reference import REFERENCE_NAME
    from ..wm.train import default_loader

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
    cores = default_threads()
    times, folders = {}, {k: [] for k in ("elwm", "generic", "mlp", "oracle", *(f"elwm:{a}" for a in ablations))}
    start = time.monotonic()
    with contextlib.ExitStack() as restore:
        restore.enter_context(torch_threads(args.threads or cores))  # the data, the evaluation and the probes run here
        restore.enter_context(output_folder(out))  # a run stopped before its first model leaves no empty --out
        t0 = time.monotonic()
        ensure_dataset(root, args.quick)
        times["data_s"] = time.monotonic() - t0
        jobs = []
        for seed in range(args.seeds):
            runs = [("elwm", "elwm", {}, {}), ("generic", "generic", {}, {})]
            if seed < args.ablation_seeds:
                runs += [(f"elwm:{a}", "elwm", *ABLATIONS[a]) for a in ablations]
            for row, kind, model_overrides, train_overrides in runs:
                folder = out / f"{row.replace(':', '_')}_seed{seed}"
                folders[row].append(str(folder))
                overrides = {"seed": seed, **train_overrides}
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
                jobs.append(TrainJob(row, kind, seed, str(folder), model_overrides, overrides))
            for kind in ("mlp", "oracle"):
                folder = out / f"{kind}_seed{seed}"
                folders[kind].append(str(folder))
                if not (folder / REFERENCE_NAME).is_file() or args.force:
                    jobs.append(TrainJob(kind, kind, seed, str(folder)))
        jobs = schedule(jobs)
        workers = min(args.workers or cores, max(1, len(jobs)))
        threads = args.threads or max(1, cores // workers)
        reference_steps = args.reference_steps or (300 if args.quick else 3000)
        # in parallel, one bar over the models: the trainings' own bars would interleave
        t0 = time.monotonic()
        with tqdm(total=len(jobs), desc="bench wm: models", unit="model", disable=workers == 1 or not jobs,
                  file=sys.stderr) as bar:
            try:
                seconds = map_items(train_job, jobs, str(root), bool(args.quick), reference_steps, threads,
                                    workers == 1, workers=workers, chunks=len(jobs) or None, progress=bar.update,
                                    what="model")
            except BaseException:
                clean_after_stop(jobs)
                raise
        times["train_s"] = time.monotonic() - t0
        for job, s in zip(jobs, seconds):
            times[f"train_{Path(job.folder).name}_s"] = s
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
            "times": times, "train_workers": workers, "train_threads": threads, "folders": folders}
