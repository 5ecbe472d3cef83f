"""Differentiable rollouts on torch tensors: a ``torch.autograd.Function`` over the forward and adjoint Warp
kernels, sharded over CPU threads. Gradients flow to commands, command history, initial state and the parameter
row (payload through mass and inertia, ground scales, servo gain)."""

from __future__ import annotations

import numpy as np

from kernels.layout import PARAM_DIM, STATE_DIM

from ..errors import ArgumentError
from ..runtime import init_warp
from .config import SimConfig
from .result import Rollout
from .rollout import launch_rollouts
from .validation import check_inputs, check_substep
from .worlds import WorldStack


class RolloutFunction:
    """Namespace for the torch autograd bridge (built lazily so that importing this module needs no torch)."""

    _fn = None

    @classmethod
    def get(cls):
        if cls._fn is None:
            cls._fn = _make_autograd_function()
        return cls._fn


def _make_autograd_function():
    import torch

    wp = init_warp()

    class _Rollout(torch.autograd.Function):
        @staticmethod
        def forward(ctx, params, commands, prev_command, state0, worlds, world, config, threads):
            b, steps = commands.shape[:2]
            n = steps * config.substeps
            tdev = params.device
            inputs = [t.detach().contiguous().float() for t in (params, commands, prev_command, state0)]
            states = torch.empty((b, n + 1, STATE_DIM), dtype=torch.float32, device=tdev)
            energy = torch.empty((b, n, 4), dtype=torch.float32, device=tdev)
            contact = torch.empty((b, n), dtype=torch.float32, device=tdev)
            wa = _warp_views(wp, inputs, world, (states, energy, contact))
            launch_rollouts(worlds, config, *wa["inputs"], out=wa["outputs"], threads=threads)
            ctx.save_for_backward(*inputs, states, energy, contact)
            ctx.worlds, ctx.world, ctx.config, ctx.threads = worlds, world, config, threads
            ctx.mark_non_differentiable(contact)
            return states, energy, contact

        @staticmethod
        def backward(ctx, g_states, g_energy, _g_contact):
            params, commands, prev_command, state0, states, energy, contact = ctx.saved_tensors
            grads_in = [torch.zeros_like(t) for t in (params, commands, prev_command, state0)]
            g_states = torch.zeros_like(states) if g_states is None else g_states.contiguous().clone()
            g_energy = torch.zeros_like(energy) if g_energy is None else g_energy.contiguous().clone()
            fwd = _warp_views(wp, [params, commands, prev_command, state0], ctx.world, (states, energy, contact))
            adj = _warp_views(wp, grads_in, None, (g_states, g_energy, torch.zeros_like(contact)))
            names = ("params", "commands", "prev_commands", "state0", "states", "energy", "contact")
            adjoints = dict(zip(names, (*adj["inputs"], *adj["outputs"])))
            launch_rollouts(ctx.worlds, ctx.config, *fwd["inputs"], out=fwd["outputs"], adj=adjoints,
                            threads=ctx.threads)
            return (*grads_in, None, None, None, None)

    return _Rollout


def _warp_views(wp, inputs, world, outputs):
    """Zero-copy Warp views of torch tensors in the kernel's dtypes (gradients are handled by hand, so the views
    carry none)."""
    def view(t, dtype):
        return wp.from_torch(t, dtype=dtype, requires_grad=False)

    params, commands, prev_command, state0 = inputs
    views = [view(params, wp.float32), view(commands, wp.vec2), view(prev_command, wp.vec2), view(state0, wp.float32)]
    outs = tuple(view(o, wp.float32) for o in outputs)
    return {"inputs": [world, *views], "outputs": outs} if world is not None else {"inputs": views, "outputs": outs}


def rollout_torch(worlds: WorldStack, world, params, commands, prev_command=None, state0=None,
                  config: SimConfig = SimConfig(), threads: int | None = None) -> Rollout:
    """Differentiable rollouts on torch tensors: gradients of the returned ``substates`` and ``energy`` flow to
    ``params [B, P]``, ``commands [B, T, 2]``, ``prev_command [B, H, 2]`` (or ``[B, 2]``: one step of history)
    and ``state0 [B, 10]``."""
    import torch

    wp = init_warp()
    b = commands.shape[0]
    dev = commands.device
    if prev_command is None:
        prev_command = torch.zeros((b, 1, 2), device=dev)
    elif prev_command.ndim == 2:
        prev_command = prev_command[:, None]
    if state0 is None:
        state0 = torch.zeros((b, STATE_DIM), device=dev)
    params = params.expand(b, PARAM_DIM) if params.ndim == 1 else params
    state0 = state0.expand(b, STATE_DIM) if state0.ndim == 1 else state0
    if str(dev) != worlds.device and not (str(dev) == "cuda" and worlds.device == "cuda:0"):
        raise ArgumentError(f"the tensors are on {dev} but the worlds on {worlds.device}; build the WorldStack with "
                            f"device={str(dev)!r}")
    world_np = np.broadcast_to(np.asarray(world.cpu() if hasattr(world, "cpu") else world, np.int32), (b,)).copy()
    check_inputs(worlds, world_np, params, commands, prev_command, state0)
    check_substep(config, params.detach().cpu().numpy())
    world_wp = wp.array(world_np, dtype=int, device=worlds.device)
    states, energy, contact = RolloutFunction.get().apply(params, commands, prev_command, state0, worlds, world_wp,
                                                          config, threads)
    return Rollout(states, energy, contact, config.substeps, params, config.dt)
