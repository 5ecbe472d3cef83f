"""The planner-time ELWM rollout (:mod:`pcntf_warp._src.wm.fast_integrator`) against the reference integrator:
same latents and decoded poses to ~fp_rtol, on random and on the shipped trained structure, with substeps and a
low-rank dissipation; the fallbacks (unsupported structure, no convergence) and the weight-change rebuild."""

from dataclasses import replace
from pathlib import Path

import pytest
import torch
from test_wm_structure import random_structure

from pcntf_warp._src.errors import ArgumentError
from pcntf_warp._src.wm.checkpoint import load_checkpoint
from pcntf_warp._src.wm.config import ELWMConfig
from pcntf_warp._src.wm.fast_integrator import FastTransition
from pcntf_warp._src.wm.integrator import integrate_control_step
from pcntf_warp._src.wm.models import ELWM, LatentRollout, LatentState

SHIPPED = Path(__file__).resolve().parents[1] / "checkpoints" / "elwm.pt"


@torch.no_grad()
def reference_rollout(ph, cfg, z0, u, ctx, **kw):
    """The reference integrator's latents ``[B, K, d_z]`` and iterations per control step (``kw``: of
    ``integrate_control_step``, e.g. ``refinements``)."""
    z, H, zs, iters = z0, None, [], []
    for k in range(u.shape[1]):
        z, st = integrate_control_step(ph, z, u[:, k], ctx, cfg.dt, cfg, H0=H, **kw)
        H = st.H1
        zs.append(z)
        iters.append(st.iterations)
    return torch.stack(zs, 1), iters


def smooth_inputs(cfg, batch, steps, seed):
    """Latents of a trained model's scale and a smoothly varying latent input (as candidate commands give)."""
    g = torch.Generator().manual_seed(seed)
    z0 = 0.5 * torch.randn(batch, cfg.d_z, generator=g)
    ctx = 0.5 * torch.randn(batch, cfg.slow_dim + cfg.meta_dim, generator=g)
    u0, u1 = torch.randn(2, batch, 1, cfg.control_dim, generator=g)
    ramp = torch.linspace(0.0, 1.0, steps).view(1, -1, 1)
    return z0, (1 - ramp) * u0 + ramp * u1, ctx


@pytest.mark.parametrize("seed,scale,kw,batch,dtype", [
    (0, 1.0, {}, 48, torch.float32), (1, 1.25, {}, 48, torch.float32), (2, 1.0, {"substeps": 2}, 48, torch.float32),
    (3, 1.0, {"dissipation_rank": 3}, 48, torch.float32), (4, 1.0, {"control_dim": 5}, 48, torch.float32),
    (5, 1.0, {}, 1, torch.float32), (6, 1.5, {}, 48, torch.float64),
])
def test_fast_rollout_reaches_the_reference_fixed_point(seed, scale, kw, batch, dtype):
    """Latents within 10 tolerance units ``fp_rtol (1 + |z|_inf)`` of the reference (measured: at most ~2), in
    no more fixed-point iterations per control step than the reference takes (a broken preconditioner or warm
    start would show as more)."""
    cfg, ph = random_structure(seed, scale, dtype=dtype, **kw)
    z0, u, ctx = (t.to(dtype) for t in smooth_inputs(cfg, batch, 8, seed + 100))
    ref, ref_iters = reference_rollout(ph, cfg, z0, u, ctx)
    fast, iters, converged = FastTransition(ph, cfg).rollout(z0, u, ctx)
    assert bool(converged.all()) and len(iters) == 8 and fast.dtype == dtype
    assert (ref[:, -1] - z0).abs().max() > 0.1  # the rollout moves
    assert (fast - ref).abs().max() <= 10 * cfg.fp_rtol * (1.0 + ref.abs().max())
    assert all(f <= r for f, r in zip(iters, ref_iters)), (iters, ref_iters)


@pytest.mark.skipif(not SHIPPED.exists(), reason="shipped checkpoint absent")
def test_fast_rollout_matches_the_shipped_model_latents_and_poses():
    model = load_checkpoint(SHIPPED).eval()
    cfg = model.cfg
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        state = model.encode(torch.rand(2, cfg.history, 4, *cfg.image_hw, generator=g),
                             0.3 * torch.randn(2, cfg.history, 7, generator=g), torch.zeros(2, 8))
        state = state.repeat_interleave(16)
        cmd = torch.rand(32, cfg.horizon, 2, generator=g) * torch.tensor([0.8, 1.0])
        ref = model.rollout(state, cmd)
        fast = model.planning_rollout(state, cmd)
        assert fast.energy is None  # the planner-time path ran (the reference logs energy)
        pose_ref = model.decode(state, ref).pose
        pose_fast = model.decode(state, fast).pose
    assert (fast.z - ref.z).abs().max() <= 10 * cfg.fp_rtol * (1.0 + ref.z.abs().max())
    assert (pose_fast - pose_ref).abs().max() <= 1e-5  # [m], [rad]
    assert pose_ref[..., :2].abs().max() > 0.1


def _tiny_model(**kw) -> ELWM:
    torch.manual_seed(0)
    return ELWM(ELWMConfig(**kw)).eval()


def _state(model, batch=8, seed=0):
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    z = 0.5 * torch.randn(batch, cfg.d_z, generator=g)
    return LatentState(M=0.5 * torch.randn(batch, cfg.slow_dim, generator=g), z=z,
                       meta_n=torch.zeros(batch, cfg.meta_dim), obs_n=torch.zeros(batch, cfg.proprio_dim),
                       past_actions=torch.zeros(batch, cfg.command_history, 2), load=torch.zeros(batch, 0))


def test_unsupported_structure_falls_back_to_the_reference():
    model = _tiny_model(inertia_depends_on_q=False)
    with pytest.raises(ArgumentError, match="inertia_depends_on_q"):
        FastTransition(model.ph, model.cfg)
    state, cmd = _state(model), 0.5 * torch.ones(8, 4, 2)
    roll = model.planning_rollout(state, cmd)
    assert roll.energy is not None
    assert torch.equal(roll.z, model.rollout(state, cmd).z)


@pytest.mark.parametrize("max_iters,grad_iters,budget", [(30, 1, 31), (0, 6, 6), (2, 1, 3), (3, 3, 6), (1, 0, 2)])
def test_the_budget_is_the_references(max_iters, grad_iters, budget):
    cfg, ph = random_structure(0, fp_max_iters=max_iters, fp_grad_iters=grad_iters)
    assert FastTransition(ph, cfg).max_iters == budget


def test_a_rollout_that_does_not_converge_is_integrated_by_the_reference():
    model = _tiny_model()
    model.cfg = replace(model.cfg, fp_max_iters=0, fp_grad_iters=1)  # a budget of 2 cannot reach the tolerance
    state, cmd = _state(model), 0.5 * torch.ones(8, 4, 2)
    fast, _, converged = model._fast_transition().rollout(state.z, torch.ones(8, 4, model.cfg.control_dim),
                                                           state.ctx)
    assert not bool(converged.any()) and bool(torch.isnan(fast).all())
    assert torch.equal(model.planning_rollout(state, cmd).z, model.rollout(state, cmd).z)


def test_only_the_samples_that_did_not_converge_leave_the_batch():
    """On a hard random structure some samples exhaust the budget: they leave the batch at that step (NaN from
    there on) while the others finish at the fixed point of the reference's map (compared without the reference's
    refinement: on this structure the reference refines a step of one sample that converges here, see the module
    docstring)."""
    cfg, ph = random_structure(0, 2.0)
    z0, u, ctx = smooth_inputs(cfg, 48, 8, 100)
    z0, u = 2 * z0, 2 * u
    fast, _, converged = FastTransition(ph, cfg).rollout(z0, u, ctx)
    assert 0 < int(converged.sum()) < 48
    ok = converged.nonzero().squeeze(-1)
    ref, _ = reference_rollout(ph, cfg, z0[ok], u[ok], ctx[ok], refinements=0)
    assert (fast[ok] - ref).abs().max() <= 10 * cfg.fp_rtol * (1.0 + ref.abs().max())
    assert bool(torch.isnan(fast[~converged][:, -1]).all())


def test_planning_rollout_takes_the_reference_for_the_samples_that_left(monkeypatch):
    model = _tiny_model()
    state, cmd = _state(model), 0.5 * torch.ones(8, 5, 2)
    real = FastTransition.rollout

    def two_fail(self, z0, u, ctx):
        z, iters, converged = real(self, z0, u, ctx)
        z, converged = z.clone(), converged.clone()
        z[[2, 5], 3:] = float("nan")
        converged[[2, 5]] = False
        return z, iters, converged

    fast = model.planning_rollout(state, cmd).z
    monkeypatch.setattr(FastTransition, "rollout", two_fail)
    mixed = model.planning_rollout(state, cmd).z
    rows = torch.tensor([2, 5])
    # the reference integrator on those samples, from the same control inputs (the control encoder on a smaller batch
    # may round differently)
    u = model.control_input(state, cmd)
    assert torch.equal(mixed[rows], model.transition(state.index(rows), u[rows])[0])
    keep = torch.tensor([0, 1, 3, 4, 6, 7])
    assert torch.equal(mixed[keep], fast[keep])


def _in_place(model):
    with torch.no_grad():
        for p in model.ph.potential_net.parameters():
            p.mul_(1.5)  # as an optimiser step


def _through_data(model):
    for p in model.ph.dissipation_net.parameters():
        p.data.mul_(1.5)  # bypasses the parameters' version counters


def _load_state(model):
    state = {k: (v * 1.5 if k.startswith("ph.port_net") else v) for k, v in model.state_dict().items()}
    model.load_state_dict(state, assign=True)  # new tensors


def _new_config(model):
    model.cfg = replace(model.cfg, dt=0.2, substeps=2)


@pytest.mark.parametrize("change", [_in_place, _through_data, _load_state, _new_config])
def test_the_fast_path_follows_weight_and_configuration_changes(change):
    model = _tiny_model()
    state, cmd = _state(model), 0.5 * torch.ones(8, 6, 2)
    before = model.planning_rollout(state, cmd).z
    change(model)
    after = model.planning_rollout(state, cmd)
    ref = model.rollout(state, cmd).z
    assert after.energy is None and (after.z - before).abs().max() > 1e-4
    assert (after.z - ref).abs().max() <= 10 * model.cfg.fp_rtol * (1.0 + ref.abs().max())


def test_the_fast_path_follows_a_change_of_dtype():
    model = _tiny_model()
    state, cmd = _state(model), 0.5 * torch.ones(8, 6, 2)
    model.planning_rollout(state, cmd)
    model.double()
    state64 = state.map(lambda t: t.double())
    roll = model.planning_rollout(state64, cmd.double())
    assert roll.energy is None and roll.z.dtype == torch.float64


def test_generic_model_planning_rollout_is_its_rollout():
    from pcntf_warp._src.wm.models import GenericWM

    torch.manual_seed(0)
    model = GenericWM(ELWMConfig()).eval()
    state, cmd = _state(model), 0.5 * torch.ones(8, 4, 2)
    assert torch.equal(model.planning_rollout(state, cmd).z, model.rollout(state, cmd).z)
    assert isinstance(model.planning_rollout(state, cmd), LatentRollout)


def test_bench_planner_reports_the_ratio_and_the_agreement(capsys):
    import json

    from pcntf_warp.cli import main

    threads = torch.get_num_threads()
    try:
        assert main(["bench", "planner", "--repeats", "1", "--candidates", "8", "--threads", "1", "--json"]) == 0
    finally:
        torch.set_num_threads(threads)
    report = json.loads(capsys.readouterr().out)
    assert report["planner_path"] == "fast" and report["candidates"] == 8
    assert report["speedup"] > 0 and report["max_pose_diff"] <= 1e-5 and report["generic_rollout_ms"] > 0
    assert len(report["fast_iterations_per_step"]) == report["horizon_steps"]


def test_the_repacked_structure_lives_on_the_weights_device():
    """Every tensor of a FastTransition is built on the structure's device (the meta device stands in for CUDA on
    a machine without one: a CPU tensor left in the repacking fails here as it would on cuda:N)."""
    cfg, ph = random_structure(0)
    ft = FastTransition(ph.to("meta"), cfg)
    tensors = {k: v for k, v in vars(ft).items() if isinstance(v, torch.Tensor)}
    assert len(tensors) > 15 and all(v.device.type == "meta" for v in tensors.values())
