"""``pcntf demo``: the main job on the built-in default scene."""

from __future__ import annotations

from .args import device, positive_int, seed


def register(sub) -> None:
    p = sub.add_parser("demo", help="run the main job on the default scene (PC-NTF against ANTF; PNG, USD, JSON)",
                       description="Build the default scene (terrain suite, seed 0) and drive its first episodes "
                       "closed loop with ANTF, PC-NTF (ELWM + physics decoders + the conditioned time field, from "
                       "the shipped checkpoints) and the simulator oracle under a 40 kg payload on half-friction "
                       "ground; print the comparison and write trajectories.png, fields.png, trajectories.usda and "
                       "summary.json. --mode tracking runs the earlier demo instead: one geometric plan tracked by "
                       "pure pursuit under different payloads and grounds (rollouts.png, rollouts.usda).")
    p.add_argument("--mode", choices=["nav", "tracking"], default="nav", help="nav (default) or tracking")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--elwm", default=None, help="ELWM checkpoint (default: the shipped checkpoints/elwm.pt)")
    p.add_argument("--physics", default=None, help="folder with elwm_physics.pt (default: checkpoints/)")
    p.add_argument("--max-steps", type=positive_int, default=None,
                   help="nav: cap on the control steps of an episode (default: 2 t* + 10 s)")
    p.add_argument("--scene", default=None, help="use this USD scene instead of generating the default one")
    p.add_argument("--seed", type=seed, default=0, help="seed of the default scene")
    p.add_argument("--steps", type=positive_int, default=120,
                   help="tracking: control steps of 0.1 s (default 120)")
    p.add_argument("--device", type=device, default="cpu", help="Warp device: cpu or cuda:N")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..demo import DemoConfig, run_demo
    from ..runtime import resolve_device
    from . import emit

    if args.mode == "nav":
        from ..errors import ArgumentError
        from ..nav_demo import NavDemoConfig, run_nav_demo

        if resolve_device(args.device) != "cpu":
            raise ArgumentError("--device: the navigation demo runs on cpu (its planner loop is CPU code); "
                                "--mode tracking runs on any Warp device")
        summary = run_nav_demo(args.out, NavDemoConfig(seed=args.seed, max_steps=args.max_steps),
                               scene_path=args.scene, elwm=args.elwm, physics=args.physics,
                               log=(lambda m: None) if args.json else print)
        emit(summary, args.json, nav_lines)
        return 0

    summary = run_demo(args.out, DemoConfig(seed=args.seed, steps=args.steps), scene_path=args.scene,
                       device=args.device)

    def lines(s):
        out = [f"{s['rollouts']} rollouts of {s['steps']} steps on {s['scene']} in "
               f"{s['simulate_seconds'] * 1e3:.1f} ms"]
        for r in s["results"]:
            out.append(f"  {r['episode']:>8} payload {r['payload_mass']:4.0f} kg  mu x{r['friction_scale']:.1f}  "
                       f"travelled {r['distance_travelled']:5.2f} m  arrives "
                       f"{'never' if r['time_to_goal'] is None else format(r['time_to_goal'], '4.1f') + ' s':>7}  "
                       f"contacts {r['contact_steps']:3d}  "
                       f"slip loss {r['slip_dissipation']:6.1f} J  rolling loss {r['rolling_dissipation']:6.1f} J")
        out.append(f"max energy residual {s['max_energy_residual']:.2e} (relative), min clearance "
                   f"{s['min_clearance_m']:.3f} m")
        out.append("wrote " + ", ".join(s["outputs"].values()))
        return out

    emit(summary, args.json, lines)
    return 0


def nav_lines(s) -> list[str]:
    payload, _, _, mu, _ = s["regime"]
    out = [f"{s['episodes']} episodes on {s['scene']}, payload {payload:.0f} kg, friction x{mu:.2f}",
           f"  {'method':10s} {'success':>8s} {'time-SPL':>9s} {'SPL':>6s} {'collisions':>11s} {'residual':>9s}"]
    for name, m in s["methods"].items():
        out.append(f"  {name:10s} {m['success_rate']:8.2f} {m['time_spl']:9.2f} {m['spl']:6.2f} "
                   f"{m['collision_rate']:11.2f} {m['eikonal_residual']:9.3f}")
    out.append("wrote " + ", ".join(s["outputs"].values()))
    return out
