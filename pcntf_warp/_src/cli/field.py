"""``pcntf train field`` and ``pcntf eval field``: the neural time field of one scene.

``register_train(train_subparsers)`` and ``register_eval(eval_subparsers)`` add the two sub-commands to the
``train`` and ``eval`` commands' sub-parsers.
"""

from __future__ import annotations

from .args import add_force, device, nonnegative_float, positive_float, positive_int, seed

FIELD_MARKERS = ("field.pt",)
SUMMARY_NAME = "train.json"
EVAL_NAME = "eval.json"
EVAL_KEYS = ("residual", "residual_median", "grid_residual", "grid_residual_median", "time_rel_error_median",
             "path_success", "path_success_forward", "path_success_route", "train_s", "query_ms")


def register_train(ts) -> None:
    p = ts.add_parser(
        "field", help="train the neural time field of a scene",
        description="Train the goal-conditioned neural time field T(xs, xg) = |xg - xs| / tau(xs, xg) of one scene "
        "(symmetric in start and goal, Fourier features + Softplus MLP): regression on grid Eikonal solutions "
        "(geometric clearance speed, order 2) for seeded goals, then refinement with the Eikonal PINN loss under the "
        "continuous clearance speed. Writes field.pt (weights, configuration, scene hash, speed model) and train.json "
        "to --out, built aside and swapped in when training ends; an existing folder is replaced only with --force. "
        "Training runs a fixed number of steps (never a time limit).")
    p.add_argument("scene", help="scene file (.usda / .usd)")
    p.add_argument("--out", required=True, help="training folder")
    p.add_argument("--speed", choices=("geo", "eff"), default="geo",
                   help="speed model: geo (default), the clearance speed; eff, the simulator's physics-conditioned "
                   "envelope s_eff of one regime (--payload, --friction-scale, --rolling-scale)")
    p.add_argument("--payload", type=nonnegative_float, default=None, help="--speed eff: payload [kg] (default: the "
                   "scene robot's)")
    p.add_argument("--friction-scale", type=positive_float, default=1.0,
                   help="--speed eff: ground friction multiplier (default 1)")
    p.add_argument("--rolling-scale", type=positive_float, default=1.0,
                   help="--speed eff: rolling-resistance multiplier (default 1)")
    p.add_argument("--map", choices=("known", "online"), default="known",
                   help="known (default): train on the scene's grid; online: start from an empty map and build it "
                   "from the robot's depth camera over an observation tour, updating the field every cycle with a "
                   "bounded budget (Active NTF; unknown space planned through optimistically)")
    p.add_argument("--encoding", choices=("landmarks", "fourier", "grid"), default=None,
                   help="the field's encoding: landmarks (default with --map known: the grid solver's arrival times "
                   "from 32 spread landmarks feed the network and bound T), fourier (default with --map online, "
                   "which cannot use landmarks), grid (learned feature grids)")
    p.add_argument("--landmarks", type=positive_int, default=None,
                   help="--encoding landmarks: the number of landmarks (default 32; 8 with --quick)")
    p.add_argument("--landmark-interp", choices=("bicubic", "bilinear"), default=None,
                   help="--encoding landmarks: how the landmark times are read between cell centres (default "
                   "bilinear; bicubic: Catmull-Rom, measured in the README, not the default)")
    p.add_argument("--tour-spots", type=positive_int, default=12,
                   help="--map online: places the robot observes from (8 headings each; default 12)")
    p.add_argument("--cycle-steps", type=positive_int, default=None,
                   help="--map online: gradient steps per update cycle (default 20; quick 10)")
    p.add_argument("--quick", action="store_true", help="tiny network and few steps, trains in seconds (tests)")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="override the number of optimisation steps (split between the phases as in the preset)")
    p.add_argument("--seed", type=seed, default=None, help="override the training seed, an integer in [0, 2**32)")
    p.add_argument("--data-loss", choices=("mse", "l1"), default=None,
                   help="the supervised term on log T: mse (default, squared) or l1 (absolute: fits the typical "
                   "pair's relative error rather than the landmark bound's loose tail; measured in the README, not "
                   "the default)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: 1 on CPU)")
    p.add_argument("--device", type=device, default="cpu", help="torch device, 'cpu' or 'cuda:N' (default: cpu)")
    add_force(p)
    p.add_argument("--json", action="store_true", help="print the result summary as JSON")
    p.set_defaults(func=run_train)


def register_eval(es) -> None:
    p = es.add_parser(
        "field", help="measure a trained neural time field against the grid solver",
        description="Measure a time field trained by `pcntf train field`: the Eikonal residual mean |S |grad T| - 1| "
        "(S the continuous clearance speed at the point) over 16 seeded goals x 10,000 uniform free points, for the "
        "neural field and for the grid solver's own field on the same points; the median relative error of T against "
        "the grid solver; path success following -grad T on pairs with a geodesic >= 2 m; the training time; the "
        f"time of one 32 x 9-point query with gradients. Writes {EVAL_NAME}, residual_map.png and time_field.png "
        "into DIR (replaced atomically).")
    p.add_argument("folder", metavar="DIR", help="training folder of `pcntf train field`")
    p.add_argument("--scene", default=None, help="scene file (default: the one the field was trained on)")
    p.add_argument("--device", type=device, default="cpu", help="torch device, 'cpu' or 'cuda:N' (default: cpu)")
    p.add_argument("--threads", type=positive_int, default=None, help="torch threads (default: 1 on CPU)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=run_eval)


def _threads(args) -> None:
    import torch

    if args.threads is not None:
        torch.set_num_threads(int(args.threads))
    elif args.device == "cpu":
        torch.set_num_threads(1)  # shared small machines: one thread is steadier than oversubscribed OpenMP


def run_train(args) -> int:
    import sys
    from dataclasses import asdict
    from pathlib import Path

    import numpy as np

    from ...scenes import load_scene
    from ..errors import ArgumentError
    from ..fields import FieldConfig, FieldTrainConfig, FieldTrainResult, GeoSpeed, save_field, scene_hash, train_field
    from ..fields.checkpoint import CHECKPOINT_NAME, torch_device
    from ..io import atomic_folder, claim_folder, write_json
    from . import emit

    if args.speed != "eff" and (args.payload is not None or args.friction_scale != 1.0 or args.rolling_scale != 1.0):
        raise ArgumentError("--payload, --friction-scale and --rolling-scale need --speed eff")
    claim_folder(args.out, args.force, "time-field folder", FIELD_MARKERS)  # before any work
    torch_device(args.device)
    scene = load_scene(args.scene)
    _threads(args)
    encoding = args.encoding or ("fourier" if args.map == "online" else "landmarks")
    if encoding == "landmarks" and args.map == "online":
        raise ArgumentError("--encoding landmarks needs --map known: landmark times are solved on the known map, "
                            "and an online map changes every cycle")
    if args.landmarks is not None and encoding != "landmarks":
        raise ArgumentError(f"--landmarks needs the landmarks encoding, got --encoding {encoding}")
    config = FieldConfig.quick(encoding) if args.quick else FieldConfig(encoding=encoding)
    if args.landmark_interp is not None and encoding != "landmarks":
        raise ArgumentError(f"--landmark-interp needs the landmarks encoding, got --encoding {encoding}")
    if args.landmarks is not None:
        config = FieldConfig(**{**asdict(config), "landmarks": args.landmarks})
    if args.landmark_interp is not None:
        config = FieldConfig(**{**asdict(config), "landmark_interp": args.landmark_interp})
    train = FieldTrainConfig.quick() if args.quick else FieldTrainConfig()
    if args.steps is not None:
        train = train.with_steps(args.steps)
    if args.seed is not None:
        train = FieldTrainConfig(**{**asdict(train), "seed": args.seed})
    if args.data_loss is not None:
        train = FieldTrainConfig(**{**asdict(train), "data_loss": args.data_loss})
    if args.speed == "eff":
        from ..fields.model import EffSpeed

        speed = EffSpeed.for_robot(scene.robot, args.payload, args.friction_scale, args.rolling_scale)
    else:
        speed = GeoSpeed.for_robot(scene.robot)

    def progress(step, rec):
        if not args.json:
            extra = f", eikonal {rec['eikonal']:.4f}" if "eikonal" in rec else ""
            print(f"step {step}/{train.steps}: data {rec['data']:.4f}{extra}", file=sys.stderr)

    digest = scene_hash(scene.grid)
    if args.map == "online":
        import time

        from ..fields.active import ActiveConfig, train_online

        active_cfg = ActiveConfig(steps_per_cycle=args.cycle_steps or (10 if args.quick else 20),
                                  batch=256 if args.quick else 1024, seed=train.seed)
        start = time.perf_counter()
        field = train_online(scene, config, active_cfg, spots=args.tour_spots, speed=speed)
        steps = [r["steps"] for r in field.history]
        seconds = [r["seconds"] for r in field.history]
        result = FieldTrainResult(model=field.model, history=field.history, train_s=time.perf_counter() - start,
                                  steps_run=int(sum(steps)))
        online = {"map": "online", "tour_spots": args.tour_spots, "cycles": len(field.history),
                  "steps_per_cycle": active_cfg.steps_per_cycle, "cycle_steps_max": max(steps, default=0),
                  "cycle_seconds_median": float(np.median(seconds)) if seconds else 0.0,
                  "cycle_seconds_max": max(seconds, default=0.0), "known_fraction": field.map.known_fraction(),
                  "active_config": asdict(active_cfg)}
    else:
        result = train_field(scene, config, train, speed=speed, device=args.device, progress=progress)
        online = {"map": "known"}
    summary = {"scene": str(Path(args.scene).resolve()), "scene_hash": digest, "speed": speed.to_dict(),
               "config": asdict(config), "train_config": asdict(train), "train_s": result.train_s,
               "steps_run": result.steps_run, "params": result.model.num_parameters(), "device": args.device,
               **online, "history": result.history, "final": result.history[-1] if result.history else {}}
    with atomic_folder(args.out, args.force, "time-field folder", FIELD_MARKERS) as tmp:
        save_field(tmp / CHECKPOINT_NAME, result.model, speed=speed, scene_digest=digest,
                   meta={k: v for k, v in summary.items() if k != "history"})
        write_json(tmp / SUMMARY_NAME, summary)
    out = {"out": str(args.out), "scene": summary["scene"], "train_s": result.train_s, "steps_run": result.steps_run,
           "params": summary["params"], "final": summary["final"],
           **{k: v for k, v in online.items() if k != "active_config"}}
    emit(out, args.json, lambda s: [f"trained a time field ({s['params']} parameters, {s['steps_run']} steps) in "
                                     f"{s['train_s']:.0f} s; wrote {s['out']}"])
    return 0


def run_eval(args) -> int:
    import json
    from pathlib import Path

    from ...scenes import load_scene
    from ..errors import ArgumentError, CheckpointError
    from ..fields import evaluate_field, load_field, save_plots
    from ..fields.checkpoint import CHECKPOINT_NAME
    from ..io import write_json
    from . import emit

    folder = Path(args.folder)
    if not folder.is_dir():
        raise ArgumentError(f"time-field folder {str(folder)!r} does not exist" if not folder.exists()
                            else f"time-field folder {str(folder)!r} is not a folder")
    ckpt = folder / CHECKPOINT_NAME
    if not ckpt.exists():
        raise CheckpointError(f"time-field folder {str(folder)!r} holds no {CHECKPOINT_NAME}")
    summary = {}
    if (folder / SUMMARY_NAME).exists():
        try:
            summary = json.loads((folder / SUMMARY_NAME).read_text())
        except (ValueError, UnicodeDecodeError) as exc:
            raise CheckpointError(f"{str(folder / SUMMARY_NAME)!r} is not valid JSON: {exc}") from None
    _, info = load_field(ckpt, device=args.device)  # readable, shapes, finite: before the scene is loaded
    scene_path = args.scene or info.get("meta", {}).get("scene") or summary.get("scene")
    if not scene_path:
        raise ArgumentError(f"{str(ckpt)!r} does not name its scene; pass --scene")
    scene = load_scene(scene_path)
    model, info = load_field(ckpt, grid=scene.grid, device=args.device)
    _threads(args)
    metrics = evaluate_field(model, scene, info["speed_model"])
    maps = metrics.pop("_maps")
    metrics["train_s"] = info.get("meta", {}).get("train_s", summary.get("train_s"))
    metrics["scene"] = str(scene_path)
    pngs = save_plots(model, scene, info["speed_model"], maps, folder)
    metrics["pngs"] = pngs
    write_json(folder / EVAL_NAME, metrics)
    result = {k: metrics[k] for k in EVAL_KEYS} | {k: v for k, v in metrics.items() if k not in EVAL_KEYS}
    emit(result, args.json)
    return 0
