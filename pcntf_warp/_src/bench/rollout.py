"""``pcntf bench rollout``: the Warp rollout kernel against NumPy and torch implementations of the same model.

Two regimes: planner-sized (32 command sequences x 8 steps: one replanning cycle) and dataset-sized (4096 x 40).
NumPy and torch run :func:`~pcntf_warp._src.sim.reference.rollout_reference`, the same equations vectorised over
the batch, in float32 like the kernel. Forward+backward is the gradient of the final positions with respect to
commands, initial states and parameters: Warp's adjoint kernel against torch autograd.
"""

from __future__ import annotations

import numpy as np

from .common import peak_memory_mb, time_call


def add_arguments(parser) -> None:
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per measurement (default 5)")
    parser.add_argument("--quick", action="store_true", help="smaller dataset regime (for smoke tests)")


def _workload(batch: int, steps: int, seed: int = 0):
    """A rooms scene, and ``batch`` random command sequences from free starts (NumPy float32)."""
    from ...sim import initial_state, robot_params
    from ..scenes.suites import description_grid, generate

    desc = generate("rooms", 0, episodes=1)
    grid = description_grid(desc)
    rng = np.random.default_rng(seed)
    xs, ys = grid.cell_centers()
    iy, ix = np.nonzero((grid.occupancy == 0) & (grid.sdf > desc.robot.footprint_radius + 0.2))
    pick = rng.integers(len(ix), size=batch)
    state0 = np.stack([initial_state(xs[ix[i]], ys[iy[i]], rng.uniform(-np.pi, np.pi)) for i in pick])
    params = np.stack([robot_params(desc.robot, payload_mass=rng.uniform(0, 30), friction_scale=rng.uniform(0.5, 1.2))
                       for _ in range(batch)])
    commands = rng.uniform([-0.3, -2.0], [1.2, 2.0], (batch, steps, 2)).astype(np.float32)
    return grid, params, commands, np.zeros((batch, 2), np.float32), state0


class _Implementations:
    """Forward and forward+backward of one workload in Warp, NumPy and torch."""

    def __init__(self, grid, params, commands, prev, state0, threads=None):
        import torch

        from ...sim import RolloutEngine, SimConfig, WorldStack, reference_fields

        self.config = SimConfig()
        self.batch, self.steps = commands.shape[:2]
        self.worlds = WorldStack(grid)
        self.params, self.commands, self.prev, self.state0 = params, commands, prev, state0
        small = self.batch * self.steps <= 2048
        self.engine = RolloutEngine(self.worlds, self.batch, self.steps, self.config, threads=1 if small else threads,
                                    requires_grad=True, capture=small)
        self.engine.set_inputs(world=0, params=params, commands=commands, prev_command=prev, state0=state0)
        self.views = self.engine.inputs
        n = self.steps * self.config.substeps
        self.grad_states = np.zeros((self.batch, n + 1, 10), np.float32)
        self.grad_states[:, -1, :2] = 1.0  # d(sum of final x, y)
        self.fields = reference_fields(grid).astype(np.float32)
        self.origin = np.asarray(grid.origin, np.float32)
        self.res = np.float32(grid.resolution)
        self.t_fields = torch.tensor(self.fields)
        self.t_origin = torch.tensor(self.origin)

    def warp_forward(self):
        self.views["commands"][:] = self.commands  # what a planner does each cycle
        self.engine.forward()

    def warp_backward(self):
        self.warp_forward()
        return self.engine.backward(grad_states=self.grad_states)

    def numpy_forward(self):
        from ..sim.reference import rollout_reference

        return rollout_reference(np, self.fields, self.origin, self.res, self.params, self.commands, self.prev,
                                 self.state0, self.config)

    def torch_backward(self):
        import torch

        from ..sim.reference import rollout_reference

        p = torch.tensor(self.params, requires_grad=True)
        c = torch.tensor(self.commands, requires_grad=True)
        x0 = torch.tensor(self.state0, requires_grad=True)
        states, _, _ = rollout_reference(torch, self.t_fields, self.t_origin, float(self.res), p, c,
                                         torch.tensor(self.prev), x0, self.config)
        states[:, -1, :2].sum().backward()
        return p.grad, c.grad, x0.grad

    def check_gradients(self) -> float:
        """Largest relative difference between the Warp and torch gradients of the commands."""
        gw = self.warp_backward()[1]
        gt = self.torch_backward()[1].numpy()
        return float(np.abs(gw - gt).max() / max(np.abs(gt).max(), 1e-9))


def run_benchmark(args) -> dict:
    """Run both regimes and return the JSON-able report."""
    import torch

    from ..runtime import default_threads

    repeats = args.repeats
    threads = default_threads()
    torch.set_num_threads(threads)
    from ...sim import SimConfig

    sim = SimConfig()
    report: dict = {"threads": threads, "torch_threads": torch.get_num_threads(), "dtype": "float32",
                    "substeps": sim.substeps, "dt_s": sim.dt}

    # planner-sized
    imp = _Implementations(*_workload(32, 8))
    fwd = time_call(imp.warp_forward, repeats, warmup=3, min_seconds=0.05)
    bwd = time_call(imp.warp_backward, repeats, warmup=3, min_seconds=0.05)
    np_fwd = time_call(imp.numpy_forward, repeats, warmup=1, min_seconds=0.05)
    t_bwd = time_call(imp.torch_backward, repeats, warmup=1, min_seconds=0.05)
    report["planner"] = {
        "batch": 32, "steps": 8, "graph_capture": bool(imp.engine._capture),
        "warp_forward_ms": 1e3 * fwd["median_s"], "warp_forward_backward_ms": 1e3 * bwd["median_s"],
        "numpy_forward_ms": 1e3 * np_fwd["median_s"], "torch_forward_backward_ms": 1e3 * t_bwd["median_s"],
        "gradient_max_rel_diff_vs_torch": imp.check_gradients(),
    }
    report["planner_forward_ms"] = report["planner"]["warp_forward_ms"]
    report["planner_forward_speedup_vs_numpy"] = np_fwd["median_s"] / fwd["median_s"]
    report["planner_backward_speedup_vs_torch"] = t_bwd["median_s"] / bwd["median_s"]

    # dataset-sized
    batch = 1024 if args.quick else 4096
    imp = _Implementations(*_workload(batch, 40), threads=threads)
    steps = batch * 40
    fwd = time_call(imp.warp_forward, repeats, warmup=1)
    bwd = time_call(imp.warp_backward, repeats, warmup=1)
    np_fwd = time_call(imp.numpy_forward, max(2, repeats // 2), warmup=1)
    t_bwd = time_call(imp.torch_backward, max(2, repeats // 2), warmup=1)
    report["dataset"] = {
        "batch": batch, "steps": 40,
        "warp_forward_ms": 1e3 * fwd["median_s"], "warp_forward_backward_ms": 1e3 * bwd["median_s"],
        "numpy_forward_ms": 1e3 * np_fwd["median_s"], "torch_forward_backward_ms": 1e3 * t_bwd["median_s"],
        "warp_forward_robot_steps_per_s": steps / fwd["median_s"],
        "warp_forward_backward_robot_steps_per_s": steps / bwd["median_s"],
        "numpy_forward_robot_steps_per_s": steps / np_fwd["median_s"],
        "torch_forward_backward_robot_steps_per_s": steps / t_bwd["median_s"],
        "warp_forward_backward_peak_memory_mb": _peak_memory_in_subprocess("warp_backward", batch),
        "numpy_forward_peak_memory_mb": _peak_memory_in_subprocess("numpy_forward", batch),
        "torch_forward_backward_peak_memory_mb": _peak_memory_in_subprocess("torch_backward", batch),
        "warp_buffer_memory_mb": _engine_bytes(imp.engine) / 2**20,
    }
    report["forward_speedup_vs_numpy"] = np_fwd["median_s"] / fwd["median_s"]
    report["backward_speedup_vs_torch"] = t_bwd["median_s"] / bwd["median_s"]

    # thread scaling of the forward pass
    scaling = {}
    for b in ((batch,) if args.quick else (4096, 16384)):
        work = _workload(b, 40, seed=1)
        times = {}
        for t in (1, threads):
            imp_t = _Implementations(*work, threads=t)
            times[t] = time_call(imp_t.warp_forward, repeats, warmup=1)["median_s"]
        scaling[str(b)] = {"threads_1_ms": 1e3 * times[1], f"threads_{threads}_ms": 1e3 * times[threads],
                           "speedup": times[1] / times[threads]}
    report["thread_scaling"] = scaling
    report["thread_speedup"] = scaling[str(16384 if not args.quick else batch)]["speedup"]
    report["targets"] = {
        "planner_forward_ms<=0.2": report["planner_forward_ms"] <= 0.2,
        "planner_forward_speedup_vs_numpy>=20": report["planner_forward_speedup_vs_numpy"] >= 20,
        "planner_backward_speedup_vs_torch>=30": report["planner_backward_speedup_vs_torch"] >= 30,
        "forward_speedup_vs_numpy>=1.5": report["forward_speedup_vs_numpy"] >= 1.5,
        "backward_speedup_vs_torch>=3": report["backward_speedup_vs_torch"] >= 3,
        "thread_speedup>=1.7": report["thread_speedup"] >= 1.7,
    }
    return report


def _engine_bytes(engine) -> int:
    arrays = list(engine._in.values()) + list(engine._out)
    if engine._adj is not None:
        arrays += list(engine._adj_in.values()) + list(engine._adj_out)
    return sum(a.capacity for a in arrays)


def _peak_memory_in_subprocess(method: str, batch: int, steps: int = 40) -> float:
    """Peak resident memory [MB] that one call of ``_Implementations.<method>`` adds, measured in a fresh process
    (set-up, imports and the workload are resident before the high-water mark is reset)."""
    import json
    import subprocess
    import sys

    code = (f"import json; from pcntf_warp._src.bench.rollout import _memory_probe; "
            f"print(json.dumps(_memory_probe({method!r}, {batch}, {steps})))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def _memory_probe(method: str, batch: int, steps: int) -> float:
    imp = _Implementations(*_workload(batch, steps))
    if method.startswith("warp"):
        imp.warp_forward()  # buffers and compiled kernels are part of the set-up, not of the call
    return peak_memory_mb(getattr(imp, method))
