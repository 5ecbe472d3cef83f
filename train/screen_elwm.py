"""Screen one change to a world model: a short training run with config overrides, scored on the benchmark's windows.

Run: ``.venv/bin/python train/screen_elwm.py --out runs/screen/tie_on --steps 800 --train lambda_phys=0.1``
(``--model elwm|generic``, ``--config KEY=VALUE`` for :class:`~pcntf_warp.wm.ELWMConfig`, ``--train KEY=VALUE`` for
:class:`~pcntf_warp.wm.TrainConfig`, both repeatable; values are parsed as Python literals).

Success looks like: ``OUT`` holds the training folder and ``screen.json`` with the run's overrides, its training
time and, per split, ``nrmse_0p8s``, ``nrmse_3p2s``, ``latent_nmse``, ``latent_nmse_3p2s`` and
``shape_growth_3p2s``, and on ``val`` the linear probes of ``M`` (``probe_r2_payload``, ``probe_r2_delay``,
``probe_r2_motor_tau``, as ``pcntf bench wm`` computes them). The README's screening tables ("Why ELWM lost at
3.2 s", "What M can identify") hold runs of this kind: 800 steps, seed 0, ``--threads 1``, scored on ``val``. One
short run is a screen, not a result: ``pcntf bench wm`` is the benchmark.
"""

from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from dataclasses import fields
from pathlib import Path

import torch

from pcntf_warp.data import DEFAULT_DATA, ensure_dataset
from pcntf_warp.errors import PcntfError
from pcntf_warp.wm import (
    BENCH_SPLITS,
    ELWMConfig,
    TrainConfig,
    benchmark_windows,
    check_training_folder,
    default_loader,
    evaluate_model,
    load_checkpoint,
    probe_slow_latent,
    train_from_root,
    write_json,
)

METRICS = ("nrmse_0p8s", "nrmse_3p2s", "latent_nmse", "latent_nmse_3p2s", "shape_growth_3p2s", "kinetic_nrmse",
           "kinetic_nrmse_fit", "energy_residual")
#: TrainConfig fields this script sets from its own options
OWN_FIELDS = ("steps", "seed", "threads", "progress")


def _override(text: str) -> tuple[str, object]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value  # a bare word, e.g. sig_on=all


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="training folder; screen.json is written inside it")
    ap.add_argument("--model", default="elwm", choices=("elwm", "generic"))
    ap.add_argument("--data", default=DEFAULT_DATA, help=f"dataset folder (default {DEFAULT_DATA})")
    ap.add_argument("--steps", type=int, default=800, help="training steps (default 800)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--splits", default="val", help="comma-separated benchmark splits to score (default val)")
    ap.add_argument("--config", type=_override, action="append", default=[], help="ELWMConfig KEY=VALUE")
    ap.add_argument("--train", type=_override, action="append", default=[], help="TrainConfig KEY=VALUE")
    ap.add_argument("--force", action="store_true", help="replace an existing --out")
    args = ap.parse_args(argv)
    for flag, cls, pairs in (("--config", ELWMConfig, args.config), ("--train", TrainConfig, args.train)):
        known = {f.name for f in fields(cls)}
        for key, _ in pairs:
            if key not in known:
                ap.error(f"{flag} {key}: {cls.__name__} has no such field; choose from {', '.join(sorted(known))}")
            if flag == "--train" and key in OWN_FIELDS:
                ap.error(f"--train {key}: set by this script" + (f" (use --{key})" if key != "progress" else ""))
    splits = [s.strip() for s in args.splits.split(",") if s.strip()]
    bad = [s for s in splits if s not in BENCH_SPLITS]
    if bad or not splits:
        ap.error(f"--splits: {bad or args.splits!r} not benchmark splits; choose from {', '.join(BENCH_SPLITS)}")
    try:
        check_training_folder(args.out, args.force)
        ensure_dataset(args.data, quick=False)
        t0 = time.monotonic()
        train_from_root(args.model, args.data, args.out, force=args.force, model_overrides=dict(args.config),
                        steps=args.steps, seed=args.seed, threads=args.threads, progress=False, **dict(args.train))
        report = {"model": args.model, "steps": args.steps, "seed": args.seed, "config": dict(args.config),
                  "train": dict(args.train), "train_s": round(time.monotonic() - t0, 1)}
        model = load_checkpoint(args.out)
        torch.set_num_threads(args.threads)  # training restores the thread count it found
        for split in splits:
            windows = benchmark_windows(args.data, split)
            m = evaluate_model(model, windows)
            report[split] = {k: m.get(k) for k in METRICS}
            if split == "val":
                report[split].update(probe_slow_latent(model, default_loader(args.data, "train"), windows))
    except PcntfError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    write_json(Path(args.out) / "screen.json", report)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
