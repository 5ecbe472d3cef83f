"""``pcntf bench planner``: ELWM's planner-time latent rollout against the reference integrator, at the planner's
size (one robot, N = 32 candidates x H = 8 steps of 0.1 s).

Both paths roll the same encoded histories (the synthetic windows of :mod:`..wm.synthetic`) out under the
candidate set of :func:`~..planning.candidates.candidate_commands`. Reported: the median time of the reference
(:meth:`~..wm.models.ELWM.rollout` under ``no_grad``, the floor) and of the planner-time path
(:meth:`~..wm.models.ELWM.planning_rollout`, :mod:`..wm.fast_integrator`), their ratio, the generic world model's
rollout of the same size (the ceiling: the capacity-matched explicit transition, no solve; untrained weights cost
the same), the fixed-point iterations per control step of each (the reference's count includes the final iteration
it runs after its test passed), the largest difference of the latents and of the decoded poses, and the encoder's
and the decoders' times (the other world-model stages of a cycle). The ratio is the figure to compare across
machines.
"""

from __future__ import annotations

import numpy as np

from ..nav_demo import CHECKPOINTS
from .common import time_call

SHIPPED = CHECKPOINTS / "elwm.pt"


def add_arguments(parser) -> None:
    parser.add_argument("--elwm", default=None, help=f"ELWM checkpoint or training folder (default: the shipped "
                        f"{SHIPPED.relative_to(SHIPPED.parents[1])}; untrained default weights if it is absent)")
    parser.add_argument("--candidates", type=int, default=32, help="candidates per cycle N (default 32)")
    parser.add_argument("--robots", type=int, default=1, help="robots planned together E (default 1)")
    parser.add_argument("--repeats", type=int, default=7, help="timed repeats per measurement (default 7)")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the histories and headings")


def _model(path):
    import torch

    from ..wm.checkpoint import load_checkpoint
    from ..wm.config import ELWMConfig
    from ..wm.models import ELWM

    if path is None and SHIPPED.exists():
        path = SHIPPED
    if path is None:
        torch.manual_seed(0)
        return ELWM(ELWMConfig()).eval(), "untrained default"
    return load_checkpoint(path, expect="elwm", label="--elwm").eval(), str(path)


def run_benchmark(args) -> dict:
    import torch

    from ..errors import ArgumentError
    from ..planning.candidates import CandidateConfig, CommandLimits, candidate_commands
    from ..scenes.suites import generate
    from ..wm.models import GenericWM
    from ..wm.synthetic import synthetic_windows

    for name in ("candidates", "robots", "repeats", "threads"):
        if getattr(args, name) < 1:
            raise ArgumentError(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(args.threads)
    model, source = _model(args.elwm)
    cfg = model.cfg
    e, n = args.robots, args.candidates
    data = synthetic_windows(e, seed=args.seed, history=cfg.history, horizon=cfg.horizon)
    limits = CommandLimits.for_robot(generate("rooms", 0, episodes=1).robot, cfg.dt)
    rng = np.random.default_rng(args.seed)
    base = CandidateConfig(horizon=cfg.horizon)  # the planner's 4 speeds x 8 headings
    if n != len(base.speeds) * len(base.headings):
        per = int(np.ceil(n / len(base.speeds)))
        base = CandidateConfig(speeds=base.speeds, headings=tuple(np.linspace(-1.0, 1.0, per)), horizon=cfg.horizon)
    pose = np.zeros((e, 3))
    cmds = candidate_commands(pose, rng.uniform(-1.5, 1.5, e), np.zeros((e, 2)), limits, base)[:, :n]
    cmd = torch.as_tensor(cmds.reshape(-1, cfg.horizon, 2))
    L = cfg.history
    with torch.no_grad():
        encode = lambda: model.encode(data.rgbd[:, :L], data.proprio[:, :L], data.meta)  # noqa: E731
        state = encode().repeat_interleave(cmds.shape[1])
        ref, fast = model.rollout(state, cmd), model.planning_rollout(state, cmd)
        t_ref = time_call(lambda: model.rollout(state, cmd), args.repeats, warmup=1)
        t_fast = time_call(lambda: model.planning_rollout(state, cmd), args.repeats, warmup=1)
        # the ceiling: the capacity-matched generic transition (an explicit residual MLP, no solve) of the same size
        generic = GenericWM(cfg).eval()
        t_generic = time_call(lambda: generic.planning_rollout(state, cmd), args.repeats, warmup=1)
        t_enc = time_call(encode, args.repeats, warmup=1)
        t_dec = time_call(lambda: model.decode(state, fast), args.repeats, warmup=1)
        pose_ref, pose_fast = model.decode(state, ref).pose, model.decode(state, fast).pose
    ft = model._fast_transition()
    fast_iters, converged = ft.rollout(state.z, fast.u, state.structure_ctx)[1:] if ft is not None else (None, None)
    return {
        "model": source, "robots": e, "candidates": int(cmds.shape[1]), "horizon_steps": cfg.horizon,
        "torch_threads": torch.get_num_threads(),
        "dtype": str(next(model.parameters()).dtype).removeprefix("torch."), "fp_rtol": cfg.fp_rtol,
        "planner_path": "fast" if ft is not None else "reference (unsupported structure)",
        "samples_to_reference": None if converged is None else int((~converged).sum()),
        "reference_rollout_ms": 1e3 * t_ref["median_s"], "fast_rollout_ms": 1e3 * t_fast["median_s"],
        "speedup": t_ref["median_s"] / t_fast["median_s"], "generic_rollout_ms": 1e3 * t_generic["median_s"],
        "reference_iterations_per_step": ref.energy.iterations, "fast_iterations_per_step": fast_iters,
        "max_latent_diff": float((fast.z - ref.z).abs().max()), "max_latent": float(ref.z.abs().max()),
        "max_pose_diff": float((pose_fast - pose_ref).abs().max()),
        "encode_ms": 1e3 * t_enc["median_s"], "decode_ms": 1e3 * t_dec["median_s"],
    }
