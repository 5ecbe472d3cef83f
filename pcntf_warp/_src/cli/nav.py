"""``pcntf eval nav``: the closed-loop navigation benchmark (paired episodes, every method, metrics, figure)."""

from __future__ import annotations

import argparse

from .args import add_force, add_workers, nonnegative_float, nonnegative_int, positive_float, positive_int, seed


def register_eval(es) -> None:
    from ..fields.model import LANDMARK_INTERPOLATIONS
    from ..planning.evaluate import NAV_FIELD_STEPS, SUITES
    from ..planning.methods import DEFAULT_METHODS, METHODS
    from ..planning.planner import GROUND_MARGIN, RESOLVE_CHANGE

    n = es.add_parser("nav", help="closed-loop navigation benchmark (PC-NTF against ANTF, MPC, the oracle)",
                      description="Drive the same episodes (paired, seeded) with every method in the Warp simulator "
                      "and report success rate, SPL, time-SPL, collision rate, the Eikonal residual of each method's "
                      "field and the replanning latency (median, p95, per stage), overall and per regime split, "
                      "with Wilson 95%% intervals; writes OUT/nav.json and OUT/trajectories.png. Methods: "
                      + ", ".join(METHODS) + ".")
    where = n.add_mutually_exclusive_group(required=True)
    where.add_argument("--suite", choices=SUITES, help="procedural benchmark scenes of a suite (seeds 1000..)")
    where.add_argument("--scene", metavar="FILE.usda", help="one USD scene (its /World/Episodes, completed by "
                       "sampling)")
    n.add_argument("--episodes", type=positive_int, default=100, help="paired episodes (default 100)")
    n.add_argument("--scenes", type=positive_int, default=4, help="scenes per suite (default 4)")
    n.add_argument("--seed", type=seed, default=0, help="episode and noise seed, an integer in [0, 2**32)")
    n.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help=f"comma-separated methods (default {','.join(DEFAULT_METHODS)})")
    n.add_argument("--payload", type=nonnegative_float, default=None, help="payload [kg] for every episode")
    n.add_argument("--friction-scale", type=positive_float, default=None,
                   help="friction scale for every episode (e.g. 0.15: traction binds)")
    n.add_argument("--map", choices=["known", "online"], default="known",
                   help="the map the methods plan on: known (default: the scene's grid) or online (each robot starts "
                   "from an empty map built from its depth camera every cycle; its field is re-solved and "
                   "fine-tuned on it every 10 cycles, the neural fields start untrained (the landmark bound) on the "
                   "scene's box without obstacles, and the projection executes only into observed free space)")
    n.add_argument("--elwm", default="runs/elwm", help="ELWM training folder (default runs/elwm)")
    n.add_argument("--generic", default="runs/generic", help="generic-WM training folder (default runs/generic)")
    n.add_argument("--physics", default="runs/physics", help="folder with elwm_physics.pt and generic_physics.pt "
                   "(train/train_physics_decoders.py; default runs/physics)")
    n.add_argument("--finetuned", default="runs/finetune",
                   help="folder of `pcntf train finetune` for the method pcntf-ft (default runs/finetune)")
    n.add_argument("--fields", default="runs/fields", help="cache of per-scene time fields and benchmark scenes "
                   "(default runs/fields; trained once per scene)")
    n.add_argument("--field-steps", type=positive_int, default=None,
                   help=f"training steps of a scene's neural field when it is trained (default {NAV_FIELD_STEPS}, "
                   "what every figure uses; the field preset has 1,250; not with --quick, which trains the quick "
                   "preset)")
    n.add_argument("--field-landmarks", type=positive_int, default=32,
                   help="landmarks of a scene's neural field when it is trained (default 32; the planner re-solves "
                   "them when the physics condition moves, see --resolve-change)")
    n.add_argument("--field-interp", choices=LANDMARK_INTERPOLATIONS, default="bilinear",
                   help="how a scene's neural field reads its landmark times between cell centres when it is trained "
                   "(default bilinear; bicubic: measured in the README, not the default; cached apart)")
    n.add_argument("--field-conditions", type=nonnegative_int, default=0,
                   help="regimes a scene's neural field is trained under besides the clearance speed, their "
                   "physics-speed envelopes re-solving its landmarks in training, so that re-solving them under the "
                   "decoded s_eff meets a head that has seen such times (default 0; cached apart)")
    n.add_argument("--condition-steps", type=nonnegative_int, default=None,
                   help="fine-tuning steps of a neural field at each update (default 8; 0: the landmark re-solve "
                   "alone, refused for pcntf-noresolve, which has no re-solve)")
    n.add_argument("--resolve-change", type=nonnegative_float, default=RESOLVE_CHANGE,
                   help="redo the grid solve of a robot's field (its grid, or its landmark times) at an update "
                   "(every 10 cycles) only when the decoded s_eff moved by this mean relative change since the last "
                   f"(default {RESOLVE_CHANGE}; 0: at every update; a neural field is fine-tuned at every update "
                   "either way, which solves the grid once for the robot's goal)")
    n.add_argument("--heading-weight", type=nonnegative_float, default=None,
                   help="weight [s per s] of the turn from a candidate's predicted terminal heading to the field's "
                   "direction there, for every method (default: each method's own, 1 for the oracle, whose "
                   "predicted heading is the true one, 0 for the rest)")
    n.add_argument("--ground-margin", type=nonnegative_float, default=GROUND_MARGIN,
                   help="[m] plan the physics speeds (decoded s_eff, the oracle's true s*) as the slowest ground "
                   "within this distance of each cell, so that routes keep the robot's centre that far from slower "
                   f"ground (default {GROUND_MARGIN}; 0: the speed as decoded)")
    n.add_argument("--route", action=argparse.BooleanOptionalAction, default=True,
                   help="methods on a neural field rank their candidates by the time to go along the field's "
                   "bidirectional route (NTFields' planning rule) instead of T(x, g), whose descent from the robot "
                   "stalls at the field's landmarks (default on; --no-route: T(x, g), as every figure before "
                   "2026-12-23)")
    n.add_argument("--skip-stopped", action=argparse.BooleanOptionalAction, default=True,
                   help="leave out of the ranking the candidates whose first command the projection would stop, while "
                   "it lets any feasible one move (default on; --no-skip-stopped: the projection alone reduces the "
                   "pick, as every figure before 2026-12-25)")
    n.add_argument("--latency-cycles", type=positive_int, default=40, help="cycles of the single-robot latency run")
    n.add_argument("--out", default="out/nav", help="output folder (default out/nav)")
    n.add_argument("--quick", action="store_true", help="a few episodes, small fields (seconds to minutes)")
    n.add_argument("--threads", type=positive_int, default=2,
                   help="torch threads of every episode batch, in this process and in each worker (default 2; the "
                   "results depend on it at round-off level, not on --workers: with --workers N on C cores, give "
                   "C / N)")
    add_workers(n, "run each method's per-scene episode batches", "one Ray task per scene",
                "the results are the same for any N; the latency runs follow in this process, after the workers "
                "are shut down")
    add_force(n)
    n.add_argument("--json", action="store_true", help="print the results as JSON")
    n.set_defaults(func=run)


def run(args) -> int:
    import json
    import sys
    from pathlib import Path

    import torch
    from tqdm import tqdm

    from ..errors import ArgumentError
    from ..io import _json_default, claim_output, output_folder, write_json
    from ..planning.evaluate import (
        NavConfig,
        evaluate_nav,
        finetuned_field,
        load_world_models,
        nav_workers,
        scene_field,
        suite_scenes,
    )
    from ..planning.methods import METHODS
    from ..scenes.loader import load_scene

    methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ArgumentError(f"--methods: unknown method(s) {bad or methods!r}; choose from {','.join(METHODS)}")
    if args.quick and args.field_steps is not None:
        raise ArgumentError(f"--field-steps {args.field_steps} with --quick, which trains the quick preset's fields: "
                            "drop one of them")
    if args.field_conditions and args.map == "online":
        raise ArgumentError(f"--field-conditions {args.field_conditions} with --map online, whose neural fields start "
                            "untrained on the scene's empty box: drop one of them")
    episodes = min(args.episodes, 4) if args.quick else args.episodes
    cfg = NavConfig(episodes=episodes, seed=args.seed, methods=methods, scenes=1 if args.quick else args.scenes,
                    payload=args.payload, friction_scale=args.friction_scale, quick=args.quick,
                    field_steps=args.field_steps, field_landmarks=args.field_landmarks,
                    field_interp=args.field_interp, resolve_change=args.resolve_change, map=args.map,
                    field_conditions=args.field_conditions,
                    condition_steps=args.condition_steps, route=args.route, skip_stopped=args.skip_stopped,
                    heading=args.heading_weight, ground_margin=args.ground_margin,
                    latency_cycles=min(args.latency_cycles, 10) if args.quick else args.latency_cycles)
    out = Path(args.out)
    claim_output(out / "nav.json", args.force, "results file")
    # entered first: a bad --workers / --ray-address, a missing Ray or an unreachable cluster fails before any work
    with nav_workers(args.workers, args.ray_address) as workers:
        torch.set_num_threads(args.threads)
        cache = Path(args.fields)
        wms = {METHODS[m].world_model for m in methods} - {None}
        models = load_world_models(wms, args.elwm, args.generic, args.physics, args.finetuned)
        if args.suite:
            per = -(-cfg.episodes // cfg.scenes)
            paths, scenes = suite_scenes(args.suite, cfg.scenes, per, cache)
        else:
            paths, scenes = [Path(args.scene)], [load_scene(args.scene)]
        log = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
        if any(METHODS[m].field == "neural" for m in methods):
            for i, scene in enumerate(scenes):
                models.fields[i] = scene_field(scene, cache, cfg, log=log)
                online = cfg.map == "online"  # every neural field then starts untrained (scene_field)
                tuned = finetuned_field(scene, args.finetuned) if "pcntf-ft" in methods and not online else None
                if tuned is not None:
                    models.finetuned_fields[i] = tuned
        # a run stopped before its first method finishes (nav.partial.json) leaves no empty --out behind
        with output_folder(out), tqdm(total=cfg.episodes * len(methods), desc="eval nav", unit="episode",
                                      disable=args.json, file=sys.stderr) as bar:
            result = evaluate_nav(paths, scenes, cfg, models, out=out, progress=bar.update, log=log, workers=workers)
    write_json(out / "nav.json", result)
    if args.json:
        brief = {k: v for k, v in result.items() if k not in ("per_episode", "episode_table")}
        print(json.dumps(brief, indent=2, default=_json_default))
    else:
        print(format_table(result))
        print(f"wrote {out / 'nav.json'} and {result.get('figure')}")
    return 0


def format_table(result: dict) -> str:
    """The methods' figures as a text table, overall and per split."""
    cols = ("success_rate", "spl", "time_spl", "collision_rate", "eikonal_residual")
    lines = []
    for title, block in [("all", result["methods"])] + [(s, b["methods"]) for s, b in result["splits"].items()]:
        lines.append(f"{title} ({next(iter(block.values()))['episodes']} episodes)")
        lines.append(f"  {'method':18s}" + "".join(f"{c:>17s}" for c in cols) + "   success 95% CI"
                     + ("      latency ms (median / p95)" if title == "all" else ""))
        for name, m in block.items():
            row = "".join(f"{m[c]:17.3f}" for c in cols) + f"   [{m['success_ci'][0]:.2f}, {m['success_ci'][1]:.2f}]"
            if title == "all":
                med, p95 = m.get("latency_ms_median", float("nan")), m.get("latency_ms_p95", float("nan"))
                row += f"      {med:.1f} / {p95:.1f}"
            lines.append(f"  {name:18s}" + row)
    return "\n".join(lines)
