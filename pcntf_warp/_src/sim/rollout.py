"""Launching rollouts: :class:`RolloutEngine` (preallocated buffers for a planner's inner loop) and
:func:`simulate` (NumPy in, NumPy out). See ``kernels/rollout.py`` for the model and its energy bookkeeping."""

from __future__ import annotations

import numpy as np

from kernels.layout import PARAM_DIM, STATE_DIM

from ..errors import ArgumentError
from ..runtime import init_warp, run_sharded
from .config import SimConfig
from .result import Rollout
from .validation import check_inputs, check_substep
from .worlds import WorldStack


def adjoint_arguments(kernel, adjoints: dict) -> list:
    """``adj_inputs`` for an adjoint launch of ``kernel``: the given adjoint arrays by argument name, and for every
    other (constant) argument an empty struct, no array, or zero."""
    out = []
    for arg in kernel.adj.args:
        if arg.label in adjoints:
            out.append(adjoints[arg.label])
        elif hasattr(arg.type, "cls"):  # a struct
            out.append(arg.type())
        elif hasattr(arg.type, "dtype"):  # an array
            out.append(None)
        else:
            out.append(0)
    return out


def launch_rollouts(worlds: WorldStack, config: SimConfig, world, params, commands, prev_command, state0, out,
                    adj=None, threads=None):
    """Forward (``adj is None``) or adjoint launch of the rollout kernel, sharded over CPU threads; ``adj`` maps
    the differentiable arguments' names (``params``, ``commands``, ``prev_commands``, ``state0``, ``states``,
    ``energy``, ``contact``) to their adjoint arrays."""
    wp = init_warp()
    from kernels import rollout as k

    b, steps = commands.shape[0], commands.shape[1]
    settings = config.settings(steps)
    wp.load_module(k, device=worlds.device)
    states, energy, contact = out

    def launch(first: int, count: int):
        inputs = [settings, world, *worlds.kernel_args(), params, commands, prev_command, state0, first,
                  states, energy, contact]
        if adj is None:
            wp.launch(k.rollout, dim=count, inputs=inputs, device=worlds.device, record_tape=False)
        else:
            wp.launch(k.rollout, dim=count, inputs=inputs, adj_inputs=adjoint_arguments(k.rollout, adj),
                      device=worlds.device, adjoint=True, record_tape=False)

    run_sharded(launch, b, worlds.device, threads)


class RolloutEngine:
    """Preallocated buffers and launches for repeated rollouts of one batch shape (a planner's inner loop).

    ``set_inputs`` copies inputs into the device buffers, ``forward`` launches the rollout kernel, ``backward``
    the adjoint kernel with the given output gradients; results are read from ``states``, ``energy`` and
    ``contact`` (NumPy views on CPU, so copy them if they must outlive the next call). With ``capture=True`` on a
    single thread, the launches are recorded once in a Warp graph and replayed, which removes the per-launch
    Python overhead.
    """

    def __init__(self, worlds: WorldStack, batch: int, steps: int, config: SimConfig = SimConfig(),
                 threads: int | None = None, requires_grad: bool = False, capture: bool = False, history: int = 1):
        wp = init_warp()
        from kernels import rollout as k

        if batch < 1 or steps < 1 or history < 1:
            raise ArgumentError(f"RolloutEngine needs batch, steps and history >= 1, got {batch}, {steps}, {history}")
        self.worlds, self.batch, self.steps, self.config, self.threads = worlds, batch, steps, config, threads
        self.history = history
        dev = worlds.device
        n = steps * config.substeps
        self._in = dict(world=wp.zeros(batch, dtype=int, device=dev),
                        params=wp.zeros((batch, PARAM_DIM), dtype=float, device=dev),
                        commands=wp.zeros((batch, steps), dtype=wp.vec2, device=dev),
                        prev_command=wp.zeros((batch, history), dtype=wp.vec2, device=dev),
                        state0=wp.zeros((batch, STATE_DIM), dtype=float, device=dev))
        self._out = (wp.zeros((batch, n + 1, STATE_DIM), dtype=float, device=dev),
                     wp.zeros((batch, n, 4), dtype=float, device=dev), wp.zeros((batch, n), dtype=float, device=dev))
        self._adj = None
        if requires_grad:
            self._adj_in = {name: wp.zeros_like(a) for name, a in self._in.items() if name != "world"}
            self._adj_out = tuple(wp.zeros_like(a) for a in self._out)
            self._adj = dict(params=self._adj_in["params"], commands=self._adj_in["commands"],
                             prev_commands=self._adj_in["prev_command"], state0=self._adj_in["state0"],
                             **dict(zip(("states", "energy", "contact"), self._adj_out)))
        wp.load_module(k, device=dev)
        self._graphs = {}
        self._capture = capture and (threads == 1 or not dev.startswith("cpu"))

    def set_inputs(self, world=None, params=None, commands=None, prev_command=None, state0=None) -> None:
        """Copy the given inputs (NumPy, broadcast to the batch) into the device buffers; others keep their value.

        ``prev_command`` is the command history ``[B, H, 2]`` before t = 0, oldest first (``H = history``); a single
        command ``[2]`` or ``[B, 2]`` fills the whole history (the robot had been commanded it for a while).
        """
        shapes = {"world": (self.batch,), "params": (self.batch, PARAM_DIM), "commands": (self.batch, self.steps, 2),
                  "prev_command": (self.batch, self.history, 2), "state0": (self.batch, STATE_DIM)}
        given = dict(world=world, params=params, commands=commands, prev_command=prev_command, state0=state0)
        for name, value in given.items():
            if value is None:
                continue
            arr = np.asarray(value, dtype=np.int32 if name == "world" else np.float32)
            if name == "prev_command" and arr.ndim == 2:
                arr = arr[:, None]
            try:
                arr = np.broadcast_to(arr, shapes[name])
            except ValueError:
                raise ArgumentError(f"{name} must broadcast to shape {list(shapes[name])}, "
                                    f"got {list(arr.shape)}") from None
            self._in[name].assign(np.ascontiguousarray(arr))
        check_inputs(self.worlds, self._in["world"].numpy(), self._in["params"].numpy(),
                      self._in["commands"].numpy(), self._in["prev_command"].numpy(), self._in["state0"].numpy())
        check_substep(self.config, self._in["params"].numpy())

    @property
    def inputs(self) -> dict:
        """Writable NumPy views of the CPU input buffers, for hot loops that refill commands without validation."""
        if not self.worlds.device.startswith("cpu"):
            raise ArgumentError("RolloutEngine.inputs views exist on CPU only; use set_inputs on CUDA")
        return {name: a.numpy() for name, a in self._in.items()}

    def _args(self):
        i = self._in
        return i["world"], i["params"], i["commands"], i["prev_command"], i["state0"]

    def _run(self, kind: str) -> None:
        wp = init_warp()
        adj = None if kind == "forward" else self._adj
        if not self._capture:
            launch_rollouts(self.worlds, self.config, *self._args(), out=self._out, adj=adj, threads=self.threads)
            return
        graph = self._graphs.get(kind)
        if graph is None:
            with wp.ScopedCapture(device=self.worlds.device) as cap:
                launch_rollouts(self.worlds, self.config, *self._args(), out=self._out, adj=adj, threads=1)
            graph = self._graphs[kind] = cap.graph
        wp.capture_launch(graph)

    def forward(self) -> None:
        """Run the rollouts on the current inputs."""
        self._run("forward")

    def backward(self, grad_states=None, grad_energy=None):
        """Back-propagate output gradients (``[B, T*S+1, 10]`` and ``[B, T*S, 4]``, zeros if ``None``) through the
        last forward; return ``(d params, d commands, d prev_command, d state0)`` as NumPy arrays."""
        if self._adj is None:
            raise ArgumentError("this RolloutEngine was built with requires_grad=False")
        for a in self._adj_in.values():
            a.zero_()
        for a, g in zip(self._adj_out[:2], (grad_states, grad_energy)):
            if g is None:
                a.zero_()
            else:
                a.assign(np.ascontiguousarray(g, dtype=np.float32))
        self._run("backward")
        return tuple(self._adj_in[n].numpy().reshape(self._adj_in[n].shape + (() if n in ("params", "state0") else (
            2,))) for n in ("params", "commands", "prev_command", "state0"))

    @property
    def result(self) -> Rollout:
        """The last forward's outputs as a :class:`Rollout` of NumPy views."""
        return Rollout(self._out[0].numpy(), self._out[1].numpy(), self._out[2].numpy(), self.config.substeps,
                       self._in["params"].numpy(), self.config.dt)


def simulate(worlds: WorldStack, world, params, commands, prev_command=None, state0=None,
             config: SimConfig = SimConfig(), threads: int | None = None) -> Rollout:
    """Forward rollouts (NumPy in, NumPy out).

    Args:
        worlds: the scene grids.
        world: ``[B]`` world index of each rollout (or one index for all).
        params: ``[B, P]`` parameter rows (:func:`robot_params`), or ``[P]`` broadcast to all.
        commands: ``[B, T, 2]`` commands (v [m/s], omega [rad/s]) per control step.
        prev_command: ``[B, H, 2]`` commands of the H control steps before t = 0, oldest first (what a delay
            reaches back to), or ``[B, 2]`` / ``[2]`` for a constant past; zeros by default.
        state0: ``[B, 10]`` initial states (:func:`initial_state`), or ``[10]`` broadcast to all.
    """
    commands = np.asarray(commands, dtype=np.float32)
    if commands.ndim != 3 or commands.shape[2] != 2 or commands.shape[1] < 1 or commands.shape[0] < 1:
        raise ArgumentError(f"commands must have shape [B, T, 2] with B, T >= 1, got {list(commands.shape)}")
    history = np.asarray(prev_command).shape[1] if prev_command is not None and np.ndim(prev_command) == 3 else 1
    engine = RolloutEngine(worlds, commands.shape[0], commands.shape[1], config, threads, history=history)
    engine.set_inputs(world=world, params=params, commands=commands,
                      prev_command=np.zeros(2, np.float32) if prev_command is None else prev_command,
                      state0=np.zeros(STATE_DIM, np.float32) if state0 is None else state0)
    engine.forward()
    r = engine.result
    return Rollout(r.substates.copy(), r.energy.copy(), r.contact.copy(), r.substeps, r.params.copy(), config.dt)
