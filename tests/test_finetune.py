"""End-to-end fine-tuning: the differentiable closed loop (soft selection, masked projection, simulator adjoint)
checked against finite differences through the float64 reference simulator, the float32 Warp path against that
reference, the soft selection's limit, the projection's masks, and a quick run's outputs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from pcntf_warp._src.finetune.closed_loop import (
    RecordedSensing,
    ReferenceStep,
    Sensed,
    SoftPlanConfig,
    SoftPlanner,
    WarpStep,
    detached_parameters,
    drive_segment,
    segment_losses,
)
from pcntf_warp._src.planning.candidates import CandidateConfig, CommandLimits, candidate_commands

E, CYCLES = 2, 2
SMALL_CANDIDATES = CandidateConfig(speeds=(0.5, 1.0), headings=(0.0, 0.5, -0.5), horizon=3)


def _models(scene, dtype):
    """A small random ELWM (fixed-point solve fully differentiated, so the function is smooth and exactly what
    autograd differentiates; its horizon is the segment's, so the consequence heads enter the consistency term),
    physics decoders and a Fourier time field, all seeded."""
    from pcntf_warp._src.fields.model import FieldConfig, TimeField, scene_box
    from pcntf_warp._src.wm.config import quick_config
    from pcntf_warp._src.wm.models import build_model
    from pcntf_warp._src.wm.physics import N_MATERIAL_CLASSES, PhysicsDecoderConfig, PhysicsDecoders

    torch.manual_seed(0)
    mcfg, _ = quick_config()
    mcfg = replace(mcfg, fp_max_iters=0, fp_grad_iters=6, image_hw=(12, 16), horizon=CYCLES)
    model = build_model("elwm", mcfg).to(dtype)
    dec = PhysicsDecoders(mcfg.slow_dim + mcfg.meta_dim, mcfg.d_z, N_MATERIAL_CLASSES, scene.robot.max_speed,
                          PhysicsDecoderConfig(hidden=16, speed_head="mlp")).to(dtype)
    centre, half = scene_box(scene.grid)
    fld = TimeField(FieldConfig.quick(encoding="fourier"), centre, half, max_speed=scene.robot.max_speed).to(dtype)
    return model, dec, fld


def _frames(scene, model, rng):
    """Recorded sensing for ``CYCLES`` cycles: seeded images and proprioception, poses along the room."""
    limits = CommandLimits.for_robot(scene.robot)
    h, w = model.cfg.image_hw
    frames = []
    for k in range(CYCLES):
        pose = np.array([[1.0 + 0.05 * k, 1.0, 0.1], [2.0, 2.0 + 0.05 * k, 1.2]])
        cands = candidate_commands(pose, np.array([0.3, 1.0]), np.full((E, 2), 0.2), limits, SMALL_CANDIDATES)
        frames.append(Sensed(rng.random((E, model.cfg.history, 4, h, w)).astype(np.float32),
                             (0.1 * rng.standard_normal((E, model.cfg.history, 7))).astype(np.float32), pose, cands,
                             np.ones(E, bool)))
    return frames


def _setup(flat_scene, dtype, step_kind, **soft):
    from pcntf_warp._src.data.fields import meta_vector
    from pcntf_warp._src.eikonal.residual import residual_points
    from pcntf_warp._src.env.vector import Regime
    from pcntf_warp._src.sim.worlds import WorldStack

    rng = np.random.default_rng(3)
    model, dec, fld = _models(flat_scene, dtype)
    frames = _frames(flat_scene, model, rng)
    goals = np.array([[4.0, 0.8], [2.5, 1.0]])
    regimes = [Regime(payload_mass=10.0, actuation_delay=0.1), Regime(friction_scale=0.5, rolling_scale=1.5)]
    params = np.stack([r.params(flat_scene.robot) for r in regimes])
    meta = np.array([meta_vector(r.robot(flat_scene.robot)) for r in regimes], np.float32)
    cfg = SoftPlanConfig(candidates=SMALL_CANDIDATES, eikonal_points=64, **soft)
    planner = SoftPlanner(model, dec, fld, flat_scene, goals, meta, cfg)
    p_t = torch.as_tensor(params, dtype=dtype)
    step = (ReferenceStep(flat_scene.grid, p_t) if step_kind == "reference"
            else WarpStep(WorldStack([flat_scene.grid]), np.zeros(E, np.int32), p_t))
    pts = residual_points(flat_scene.grid, 64, goal=goals, seed=1)
    state0 = np.zeros((E, 10))
    state0[:, :3] = [frame for frame in frames[0].pose]
    past0 = np.tile([[0.2, 0.0]], (E, 2, 1))
    parts = [*model.parameters(), *dec.parameters(), *fld.parameters()]
    return planner, step, frames, pts, params, state0, past0, parts


def _loss(planner, step, frames, pts, params, state0, past0, critic=None, temperature=0.5, segment=False):
    dt = planner.dtype
    seg = drive_segment(planner, step, RecordedSensing(frames), torch.as_tensor(state0, dtype=dt),
                        torch.as_tensor(past0, dtype=dt), CYCLES, temperature)
    critic = detached_parameters(planner.field) if critic is None else critic
    out = segment_losses(planner, seg, torch.as_tensor(params), critic, pts)
    return (out, seg) if segment else out


def _direction(parts, seed=5):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(p.shape, generator=g, dtype=torch.float64).to(p.dtype) for p in parts]


def _shift(parts, direction, eps):
    with torch.no_grad():
        for p, d in zip(parts, direction):
            p.add_(eps * d)


@pytest.mark.parametrize("heading", [0.0, 1.0])
def test_whole_chain_gradient_matches_finite_differences(flat_scene, heading):
    """Parameters of ELWM, the decoders and the field -> costs -> soft commands -> masked projection -> float64
    reference simulator -> time-to-go, clearance and Eikonal losses: autograd's directional derivative equals the
    central difference (the critic held at a snapshot, as the gradient defines it); with the terminal heading in
    the costs (``CostConfig.heading``) too, whose direction is the field's gradient at the predicted end."""
    from pcntf_warp.planning import CostConfig

    planner, step, frames, pts, params, s0, p0, parts = _setup(flat_scene, torch.float64, "reference",
                                                               w_consistency=0.0, cost=CostConfig(heading=heading))
    critic = detached_parameters(planner.field, copy=True)
    loss = _loss(planner, step, frames, pts, params, s0, p0, critic)
    for key in ("time", "eikonal"):
        assert torch.isfinite(loss[key]) and float(loss[key].detach()) != 0.0, key
    grads = torch.autograd.grad(loss["total"], parts, allow_unused=True)
    v = _direction(parts)
    eps = 1e-6
    for group in ("model", "decoders", "field"):
        sel = {"model": planner.model, "decoders": planner.decoders, "field": planner.field}[group]
        ids = {id(p) for p in sel.parameters()}
        vv = [d if id(p) in ids else torch.zeros_like(d) for p, d in zip(parts, v)]
        analytic = sum(float((g * d).sum()) for g, d in zip(grads, vv) if g is not None)
        _shift(parts, vv, eps)
        up = float(_loss(planner, step, frames, pts, params, s0, p0, critic)["total"].detach())
        _shift(parts, vv, -2 * eps)
        down = float(_loss(planner, step, frames, pts, params, s0, p0, critic)["total"].detach())
        _shift(parts, vv, eps)
        fd = (up - down) / (2 * eps)
        assert abs(analytic) > 1e-7, group
        assert analytic == pytest.approx(fd, rel=1e-5, abs=1e-10), group


def test_consistency_gradient_matches_finite_differences(flat_scene):
    """The consistency term on an executed segment (commands and simulation as data): ELWM's rollout, decoded
    motion, energy flows and the consequence heads against the reference simulation; central differences agree."""
    from pcntf_warp._src.finetune.closed_loop import consistency_loss

    planner, step, frames, pts, params, s0, p0, parts = _setup(flat_scene, torch.float64, "reference")
    _, seg = _loss(planner, step, frames, pts, params, s0, p0, segment=True)
    cmds = torch.stack([c.command for c in seg.cycles], 1).detach()
    full = torch.cat([seg.cycles[0].substates[:, :1]] + [c.substates[:, 1:] for c in seg.cycles], 1).detach()
    energy = torch.cat([c.energy for c in seg.cycles], 1).detach()
    contact = torch.cat([c.contact for c in seg.cycles], 1).detach()
    wm = [*planner.model.parameters(), *planner.decoders.parameters()]

    def f():
        return consistency_loss(planner, planner.encode(frames[0]), cmds, full, energy, contact,
                                torch.as_tensor(params), 4)

    loss = f()
    grads = torch.autograd.grad(loss, wm, allow_unused=True)
    v = _direction(wm)
    analytic = sum(float((g * d).sum()) for g, d in zip(grads, v) if g is not None)
    eps = 1e-6
    _shift(wm, v, eps)
    up = float(f().detach())
    _shift(wm, v, -2 * eps)
    down = float(f().detach())
    _shift(wm, v, eps)
    assert float(loss) > 0 and abs(analytic) > 1e-6
    assert analytic == pytest.approx((up - down) / (2 * eps), rel=1e-4)


def test_warp_float32_chain_matches_the_float64_reference(flat_scene):
    """The same segment with the Warp kernels (float32, adjoint launches) and the float64 reference: losses and the
    directional derivative of the total agree to float32 accuracy."""
    ref = _setup(flat_scene, torch.float64, "reference")
    warp = _setup(flat_scene, torch.float32, "warp")
    out = {}
    for name, (planner, step, frames, pts, params, s0, p0, parts) in (("ref", ref), ("warp", warp)):
        loss = _loss(planner, step, frames, pts, params, s0, p0)
        grads = torch.autograd.grad(loss["total"], parts, allow_unused=True)
        v = _direction(parts)
        out[name] = (float(loss["total"]), float(loss["time"]),
                     sum(float((g.double() * d.double()).sum()) for g, d in zip(grads, v) if g is not None))
    assert out["warp"][0] == pytest.approx(out["ref"][0], rel=1e-4)
    assert out["warp"][1] == pytest.approx(out["ref"][1], rel=1e-4)
    assert out["warp"][2] == pytest.approx(out["ref"][2], rel=2e-3)


def test_soft_selection_tends_to_the_planners_argmin(flat_scene):
    """At a vanishing temperature the soft command is the cheapest candidate's first command (the planner's
    choice), and at a high one a blend of several."""
    from pcntf_warp._src.planning.projection import project

    planner, _, frames, _, _, _, p0, _ = _setup(flat_scene, torch.float64, "reference")
    s = frames[0]
    prev = torch.as_tensor(p0[:, -1])
    with torch.no_grad():
        latent = planner.encode(s)
        speed = planner.speed_grid(latent)
        cost = planner.costs(s, planner.predict(s, latent), speed, prev).numpy()
        sharp, ent_sharp, _ = planner.command(s, latent, speed, prev, 1e-4)
        _, ent_soft, _ = planner.command(s, latent, speed, prev, 10.0)
    best = s.candidates[np.arange(E), np.argmin(cost, 1), 0].copy()
    best[~np.isfinite(cost).any(1)] = 0.0  # nothing feasible: the planner stops
    hard, _ = project(best, p0[:, -1], s.pose, planner.unsafe_exec, planner.grid, planner.limits,
                      planner.config.projection)
    np.testing.assert_allclose(sharp.numpy(), hard, atol=1e-6)
    # the mean over the robots: robot 0 has nothing feasible (no weights), robot 1 six candidates (log 6 = 1.79)
    assert ent_sharp < 1e-3 and ent_soft > 0.8


def test_projection_masks_the_gradient_of_what_it_replaced(flat_scene):
    """A command clipped at the acceleration limit passes no gradient in that component; an emergency stop (the
    footprint already touching the wall) passes none at all; an admitted one passes the identity."""
    from pcntf_warp._src.planning.projection import EMERGENCY_STOP, project_decisions

    planner, *_ = _setup(flat_scene, torch.float64, "reference")
    lim = planner.limits
    pose = np.array([[2.0, 2.0, 0.0], [2.0, 2.0, 0.0], [0.05, 2.0, 0.0]])  # the last inside the outer wall
    prev = torch.zeros(3, 2, dtype=torch.float64)
    cmd = torch.tensor([[0.05, 0.1], [0.9, 0.1], [0.05, 0.1]], dtype=torch.float64, requires_grad=True)
    _, flags, factor = project_decisions(cmd.detach().numpy(), prev.numpy(), pose, planner.unsafe_exec, planner.grid,
                                         lim, planner.config.projection)
    assert flags[2] == EMERGENCY_STOP and flags[0] != EMERGENCY_STOP
    out = lim.clip_step(cmd, prev) * torch.as_tensor(factor)
    (g,) = torch.autograd.grad(out.sum(), cmd)
    assert g[0].tolist() == [1.0, 1.0]
    assert g[1, 0] == 0.0 and float(out[1, 0]) == pytest.approx(lim.accel * lim.dt)
    assert g[2].tolist() == [0.0, 0.0] and out[2].detach().tolist() == [0.0, 0.0]


@pytest.fixture(scope="module")
def finetuned(tmp_path_factory, flat_scene_path):
    """``pcntf train finetune --quick`` on the unit-test room from an untrained ELWM and decoders."""
    from pcntf_warp._src.scenes.robot import RobotSpec
    from pcntf_warp._src.wm.config import quick_config
    from pcntf_warp._src.wm.physics import N_MATERIAL_CLASSES, EnvelopeConstants, PhysicsDecoderConfig
    from pcntf_warp.cli import main
    from pcntf_warp.wm import PhysicsDecoders, build_model, save_checkpoint, save_physics_decoders

    root = tmp_path_factory.mktemp("ft")
    torch.manual_seed(0)
    model = build_model("elwm", quick_config()[0])
    save_checkpoint(root / "elwm" / "checkpoint.pt", model)
    # the envelope head (the default), so that the command line's fine-tuning runs through it (_models keeps mlp)
    dec = PhysicsDecoders(model.cfg.slow_dim + model.cfg.meta_dim, model.cfg.d_z, N_MATERIAL_CLASSES, 1.0,
                          PhysicsDecoderConfig(speed_head="envelope"), EnvelopeConstants.for_model(model, RobotSpec()))
    save_physics_decoders(root / "phys" / "elwm_physics.pt", dec, "elwm")
    argv = ["train", "finetune", "--quick", "--elwm", str(root / "elwm"), "--physics", str(root / "phys"),
            "--fields", str(root / "cache"), "--scenes", str(flat_scene_path), "--out", str(root / "ft"), "--threads",
            "1", "--json"]
    assert main(argv) == 0
    return root


def test_quick_finetune_writes_models_that_name_their_sources(finetuned, flat_scene):
    import json

    from pcntf_warp._src.fields.checkpoint import load_field
    from pcntf_warp._src.fields.model import scene_hash
    from pcntf_warp._src.wm.checkpoint import load_checkpoint, read_checkpoint

    ft = finetuned / "ft"
    summary = json.loads((ft / "finetune.json").read_text())
    assert summary["steps"] == 3 and len(summary["history"]) == 3
    for rec in summary["history"]:
        for key in ("time", "collision", "consistency", "eikonal", "total", "grad_norm_task"):
            assert np.isfinite(rec[key]), key
        assert rec["shadow_gap"] < 1e-5  # the differentiable chain is the environment's simulation
    prov = read_checkpoint(ft / "elwm" / "checkpoint.pt")["metrics"]["finetuned_from"]
    assert prov["elwm"].endswith("elwm/checkpoint.pt") and prov["physics"].endswith("phys/elwm_physics.pt")
    before = load_checkpoint(finetuned / "elwm").state_dict()
    after = load_checkpoint(ft / "elwm").state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    assert torch.load(ft / "physics" / "elwm_physics.pt", weights_only=False)["meta"]["finetuned_from"] == prov
    _, meta = load_field(ft / "fields" / f"{scene_hash(flat_scene.grid)[:16]}.pt", grid=flat_scene.grid)
    assert meta["meta"]["finetuned_from"].startswith(str(finetuned / "cache"))
    assert (ft / "losses.png").stat().st_size > 10_000


def test_pcntf_ft_plans_with_the_finetuned_models_and_field(finetuned, flat_scene):
    from pcntf_warp._src.planning.evaluate import (
        NavConfig,
        finetuned_field,
        load_world_models,
        plan_episodes,
        run_episodes,
    )
    from pcntf_warp._src.planning.methods import METHODS

    models = load_world_models({"elwm-ft"}, None, None, None, finetuned / "ft")
    tuned = finetuned_field(flat_scene, finetuned / "ft")
    assert models.finetuned is not None and tuned is not None
    models.fields[0], models.finetuned_fields[0] = None, tuned  # pcntf-ft must not need the standard field
    cfg = NavConfig(episodes=1, scenes=1, methods=("pcntf-ft",), quick=True)
    eps = plan_episodes([flat_scene], 1, cfg)
    res = run_episodes(METHODS["pcntf-ft"], flat_scene, eps, models, cfg, seed=0, max_cycles=3)
    assert res["planner"].field.base is tuned and len(res["planner"].timings) == 3


def test_balanced_step_clips_each_part_and_leaves_unreached_parameters_alone():
    """The closed-loop and consistency gradients are clipped to the limit each; a parameter no loss reached (another
    scene's field) gets no update, not even Adam's momentum from an earlier step."""
    from pcntf_warp._src.finetune.train import balanced_step
    from pcntf_warp.finetune import FinetuneConfig

    torch.manual_seed(0)
    a, b, idle = (torch.nn.Parameter(torch.randn(3)) for _ in range(3))
    opt = torch.optim.Adam([a, b, idle], lr=0.1)
    cfg = FinetuneConfig()
    zero = torch.zeros(())

    def losses(with_idle):
        return {"time": 100.0 * (a.sum() + (idle.sum() if with_idle else 0.0)), "collision": zero, "eikonal": zero,
                "consistency": (b ** 2).sum()}

    balanced_step(opt, [a, b, idle], losses(True), cfg)  # idle has Adam state now
    before, b_now = idle.detach().clone(), b.detach().clone()
    norms = balanced_step(opt, [a, b, idle], losses(False), cfg)
    assert torch.equal(idle.detach(), before)
    assert norms["grad_norm_task"] == pytest.approx(100.0 * 3 ** 0.5, rel=1e-6)
    assert norms["grad_norm_consistency"] == pytest.approx(float(2 * b_now.norm()), rel=1e-6)


def test_soft_weights_with_one_or_no_feasible_candidate_pass_finite_gradients():
    """Spread 0 (one feasible candidate) and no feasible candidate: weights [1, 0, ..] and all 0, and the gradient
    through them is finite (a square root at 0 would give NaN)."""
    from pcntf_warp.finetune import soft_weights

    inf = float("inf")
    cost = torch.tensor([[3.0, inf, inf], [inf, inf, inf], [1.0, 2.0, 4.0]], dtype=torch.float64, requires_grad=True)
    w = soft_weights(cost, 0.1)
    assert w[0].tolist() == [1.0, 0.0, 0.0] and w[1].tolist() == [0.0, 0.0, 0.0]
    assert float(w[2].sum()) == pytest.approx(1.0) and float(w[2, 0]) > 0.99
    (g,) = torch.autograd.grad((w * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).sum(), cost)
    assert torch.isfinite(g).all() and float(g[2].abs().sum()) > 0.0


def test_speed_term_keeps_the_decoder_on_the_simulators_envelope(flat_scene):
    """With the true-regime envelope ``s*`` given, the segment's decoded ``s_eff`` is held to it by the decoder's own
    Huber loss (zero when they agree), and its gradient reaches the speed head."""
    planner, step, frames, pts, params, s0, p0, parts = _setup(flat_scene, torch.float64, "reference")
    _, seg = _loss(planner, step, frames, pts, params, s0, p0, segment=True)
    crit = detached_parameters(planner.field)
    far = segment_losses(planner, seg, torch.as_tensor(params), crit, pts,
                         speed_targets=np.full((E, *flat_scene.grid.shape), 5.0))
    near = segment_losses(planner, seg, torch.as_tensor(params), crit, pts,
                          speed_targets=seg.speed.detach().numpy())
    assert float(near["speed"]) == pytest.approx(0.0, abs=1e-12) and float(far["speed"]) > 1.0  # ~ |5 - s_eff|
    head = list(planner.decoders.speed_net.parameters())
    g = torch.autograd.grad(far["speed"], head, allow_unused=True)
    assert sum(float(x.abs().sum()) for x in g if x is not None) > 0.0


def test_candidate_heads_are_taught_on_every_candidate_against_the_oracle(flat_scene):
    """``candidate_heads_loss`` teaches the consequence heads on every candidate of the running robots, with the
    oracle's targets (the Warp simulator under each robot's true regime, from the true state and history): with
    the heads replaced by the oracle's own predictions only the contact term's clamp floor remains, a 0.05 s error
    in ``dT`` adds Huber's ``0.5 * 0.05^2`` over the four terms, a stopped robot is left out, and the gradient of
    ELWM's own heads reaches the decoders."""
    from pcntf_warp._src.finetune.closed_loop import candidate_heads_loss
    from pcntf_warp._src.planning.predictors import History, SimulatorPredictor

    planner, step, frames, _, params, s0, p0, _ = _setup(flat_scene, torch.float64, "warp")
    h = planner.model.cfg.horizon
    limits = CommandLimits.for_robot(flat_scene.robot)
    cands = candidate_commands(frames[0].pose, np.array([0.3, 1.0]), np.full((E, 2), 0.2), limits,
                               replace(SMALL_CANDIDATES, horizon=h))
    s = replace(frames[0], candidates=cands)
    state, past = torch.as_tensor(s0), torch.as_tensor(p0)
    oracle = SimulatorPredictor([flat_scene], params, np.zeros(E, np.int32), history=p0.shape[1]).predict(
        History(length=1, state=s0.astype(np.float32), past=p0.astype(np.float32)), cands)
    as_t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    exact = replace(oracle, dT=as_t(oracle.dT), tracking=as_t(oracle.tracking), slip=as_t(oracle.slip),
                    contact=as_t(oracle.contact))
    assert float(exact.dT.abs().max()) > 0.01  # the delayed, loaded robot lags its commands: a real target
    floor = float(candidate_heads_loss(planner, step, s, exact, past, state))
    assert floor < 1e-5
    late = replace(exact, dT=exact.dT + 0.05)
    assert float(candidate_heads_loss(planner, step, s, late, past, state)) - floor == pytest.approx(
        0.5 * 0.05**2 / 4, rel=1e-3)
    one = replace(s, running=np.array([True, False]))  # the stopped robot's wrong heads do not count
    wrong_second = replace(exact, dT=torch.stack([exact.dT[0], exact.dT[1] + 0.05]))
    assert float(candidate_heads_loss(planner, step, one, wrong_second, past, state)) < 1e-5

    pred = planner.predict(s, planner.encode(s))
    loss = candidate_heads_loss(planner, step, s, pred, past, state)
    heads = [p for n, p in planner.decoders.named_parameters() if n.startswith("consequence_net")]
    grads = torch.autograd.grad(loss, heads, allow_unused=True)
    assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)


@pytest.mark.parametrize("through", [False, True])
def test_ranking_gradient_reaches_the_heads_only_when_asked(flat_scene, through):
    """``rank_through_heads=False`` holds the consequence heads' outputs in the costs: the closed-loop losses pass no
    gradient to ``consequence_net`` (the heads stay predictors, taught by the consistency group), while ELWM still
    gets its; ``True`` (the default) lets the ranking gradient tune them too."""
    planner, step, frames, pts, params, s0, p0, _ = _setup(flat_scene, torch.float64, "reference",
                                                           w_consistency=0.0, rank_through_heads=through)
    loss = _loss(planner, step, frames, pts, params, s0, p0)
    heads = list(planner.decoders.consequence_net.parameters())
    world_model = list(planner.model.parameters())
    g_heads, g_wm = (torch.autograd.grad(loss["total"], ps, allow_unused=True, retain_graph=True)
                     for ps in (heads, world_model))
    reach = sum(float(g.abs().sum()) for g in g_heads if g is not None)
    assert (reach > 0.0) == through
    assert sum(float(g.abs().sum()) for g in g_wm if g is not None) > 0.0
