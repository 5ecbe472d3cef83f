"""The AVF discrete-gradient integrator: discrete energy balance, conservation laws, convergence, gradients."""

from dataclasses import replace

import pytest
import torch
from test_wm_structure import random_inputs, random_structure

from pcntf_warp._src.wm.integrator import discrete_gradient_step, gauss_legendre, integrate_control_step
from pcntf_warp._src.wm.structure import PortHamiltonian, translation_momentum


def relative_residual(st):
    return st.residual.abs() / torch.maximum(st.H0.abs(), st.H1.abs()).double()


def test_gauss_legendre_integrates_polynomials_exactly():
    s, w = gauss_legendre(4, torch.float64)
    assert torch.isclose(w.sum(), torch.tensor(1.0, dtype=torch.float64))
    for deg in range(8):
        assert torch.isclose((w * s**deg).sum(), torch.tensor(1.0 / (deg + 1), dtype=torch.float64))


@pytest.mark.parametrize("seed,scale", [(0, 1.0), (1, 1.0), (2, 1.25), (3, 1.25)])
def test_discrete_energy_balance_on_random_parameters(seed, scale):
    """H(z1) - H(z0) = h (y^T u - gbar^T R gbar) to float32 round-off, relative to |H|: on average within 4 float32
    roundings of ``|H|`` (4.8e-7, inside the project's 1e-6 for the mean over windows of ``evaluate``'s
    ``energy_residual``), and on every sample within 16 (measured on two CPUs: worst sample 3.8-8.5, mean about 1)."""
    cfg, ph = random_structure(seed, scale)
    z0, ctx, u = random_inputs(cfg, 256, seed + 10)
    z1, st = discrete_gradient_step(ph, z0, u, ctx, 0.1, cfg)
    assert bool(st.converged.all())
    assert (z1 - z0).abs().max() > 1e-2  # a real step, not a trivial one
    rel = relative_residual(st)
    eps = torch.finfo(torch.float32).eps
    assert rel.mean() <= 4 * eps and rel.max() <= 16 * eps
    assert bool((st.dissipated >= 0).all())
    assert st.work.abs().max() > 1e-3 and st.dissipated.max() > 1e-3  # both terms of the balance are active


def test_discrete_energy_balance_with_payload_affine():
    """The payload ratio changes ``G`` and ``R``, not the integrator's identity: the same balance holds, from a
    light to a heavy robot (lambda 0 to 3), and dissipation stays >= 0."""
    from test_wm_structure import _with_load

    cfg, ph = random_structure(8, 1.0, payload_affine=True)
    z0, ctx, u = random_inputs(cfg, 256, 18)
    z1, st = discrete_gradient_step(ph, z0, u, _with_load(ctx, 8, scale=3.0), 0.1, cfg)
    assert bool(st.converged.all()) and (z1 - z0).abs().max() > 1e-2
    rel = relative_residual(st)
    eps = torch.finfo(torch.float32).eps
    assert rel.mean() <= 4 * eps and rel.max() <= 16 * eps
    assert bool((st.dissipated >= 0).all()) and st.dissipated.max() > 1e-3


def test_energy_balance_over_a_rollout_with_substeps():
    cfg, ph = random_structure(4, 1.0, substeps=2)
    z, ctx, _ = random_inputs(cfg, 64, 4)
    g = torch.Generator().manual_seed(5)
    H = None
    for _ in range(8):
        u = torch.randn(64, cfg.control_dim, generator=g)
        z, st = integrate_control_step(ph, z, u, ctx, 0.1, cfg, H0=H)
        H = st.H1
        assert relative_residual(st).max() <= 1e-6
        assert bool((st.dissipated >= 0).all())


def test_one_node_midpoint_gradient_does_not_balance_energy():
    """With a single quadrature node the AVF gradient degenerates to grad H at the midpoint (the implicit
    midpoint rule): for a non-quadratic H its energy error is far above round-off, even in float64."""
    cfg, ph = random_structure(0, 1.5, dtype=torch.float64, quad_nodes=1, fp_rtol=1e-12, fp_max_iters=60)
    z0, ctx, u = random_inputs(cfg, 256, 1, torch.float64)
    _, st = discrete_gradient_step(ph, z0, u, ctx, 0.1, cfg)
    assert relative_residual(st).max() > 1e-3
    cfg4 = replace(cfg, quad_nodes=4)
    _, st4 = discrete_gradient_step(ph, z0, u, ctx, 0.1, cfg4)
    assert relative_residual(st4).max() < 1e-5 * relative_residual(st).max()


def conservative(ph: PortHamiltonian) -> PortHamiltonian:
    """Switch off dissipation (A = 0)."""
    with torch.no_grad():
        last = ph.dissipation_net.linears[-1]
        last.weight.zero_()
        last.bias.zero_()
    return ph


def test_zero_input_and_zero_dissipation_conserve_energy():
    cfg, ph = random_structure(6, 1.25)
    ph = conservative(ph)
    z, ctx, _ = random_inputs(cfg, 128, 6)
    u = torch.zeros(128, cfg.control_dim)
    H0 = ph.energy(z[:, : cfg.n], z[:, cfg.n :], ctx)
    H = None
    for _ in range(20):
        z_prev = z
        z, st = discrete_gradient_step(ph, z, u, ctx, 0.1, cfg, H0=H)
        H = st.H1
        assert st.dissipated.abs().max() == 0 and st.work.abs().max() == 0
    assert (z - z_prev).abs().max() > 1e-2  # the state keeps moving
    assert ((H.double() - H0.double()).abs() / H0.double().abs()).max() < 2e-6


def test_dissipation_without_input_never_increases_energy():
    cfg, ph = random_structure(7, 1.25)
    z, ctx, _ = random_inputs(cfg, 128, 7)
    u = torch.zeros(128, cfg.control_dim)
    _, st = discrete_gradient_step(ph, z, u, ctx, 0.1, cfg)
    assert bool((st.H1 <= st.H0 + 1e-6 * st.H0.abs()).all())
    assert (st.H0 - st.H1).max() > 1e-3


class SymmetricallyForced(PortHamiltonian):
    """Dissipation and port projected off the translation directions of P: those directions are unforced and
    undissipated, while the others keep both."""

    def dissipation_port(self, q, p, ctx):
        A, Bp = super().dissipation_port(q, p, ctx)
        e = torch.zeros(self.n, 2, dtype=q.dtype)
        e[0::2, 0] = e[1::2, 1] = self.points**-0.5
        proj = torch.eye(self.n, dtype=q.dtype) - e @ e.T
        return proj @ A, proj @ Bp


def test_momentum_is_conserved_along_a_symmetric_unforced_undissipated_direction():
    cfg, base = random_structure(8, 1.25)
    ph = SymmetricallyForced(cfg)
    ph.load_state_dict(base.state_dict())
    z, ctx, _ = random_inputs(cfg, 64, 8)
    g = torch.Generator().manual_seed(9)
    pi0 = translation_momentum(z[:, cfg.n :], cfg.q_points)
    H_start = ph.energy(z[:, : cfg.n], z[:, cfg.n :], ctx)
    for _ in range(20):
        z, st = discrete_gradient_step(ph, z, torch.randn(64, cfg.control_dim, generator=g), ctx, 0.1, cfg)
    pi = translation_momentum(z[:, cfg.n :], cfg.q_points)
    assert (pi - pi0).abs().max() < 1e-5 * (1 + pi0.abs().max())
    assert (st.H1 - H_start).abs().max() > 1e-2  # energy is exchanged meanwhile: forcing and dissipation act
    # without the projection the same momenta do change
    z2, _, _ = random_inputs(cfg, 64, 8)
    z2, _ = discrete_gradient_step(base, z2, torch.randn(64, cfg.control_dim, generator=g), ctx, 0.1, cfg)
    assert (translation_momentum(z2[:, cfg.n :], cfg.q_points) - pi0).abs().max() > 1e-2


def test_momentum_balance_holds_with_forcing():
    """Along the symmetric directions the momentum change equals the discrete port + dissipation force."""
    cfg, ph = random_structure(10, 1.0)
    z, ctx, u = random_inputs(cfg, 128, 10)
    _, st = discrete_gradient_step(ph, z, u, ctx, 0.1, cfg)
    assert st.momentum_residual.abs().max() < 1e-5 * (1 + st.momentum_change.abs().max())


@pytest.mark.parametrize("seed,scale,grad_iters,bound", [
    (11, 1.0, 2, 1e-4),  # the default: two differentiable iterations
    (12, 1.5, 2, 0.03),  # a harder structure
    (12, 1.5, 4, 1e-3),  # the truncated Neumann series converges to the implicit gradient
])
def test_gradients_through_the_step_match_finite_differences(seed, scale, grad_iters, bound):
    """The truncated implicit gradient of ``grad_iters`` preconditioned iterations against central differences
    (relative error of a directional derivative); measured 1e-5, 0.020 and 2.4e-4."""
    assert abs(_directional_gradient_error(seed, scale, grad_iters)) <= bound


def test_one_differentiable_iteration_is_a_biased_gradient():
    """Why the default is two: one iteration leaves out the curvature of U and the state dependence of G, R and B,
    13% off on the harder structure (the earlier default, which measurably biased training; README, "ELWM")."""
    assert abs(_directional_gradient_error(12, 1.5, 1)) > 0.05


def _directional_gradient_error(seed: int, scale: float, grad_iters: int) -> float:
    cfg, ph = random_structure(seed, scale, dtype=torch.float64, fp_rtol=1e-13, fp_max_iters=60,
                               fp_grad_iters=grad_iters)
    z0, ctx, u = random_inputs(cfg, 32, seed, torch.float64)
    w = torch.randn(z0.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    z1, _ = discrete_gradient_step(ph, z0, u, ctx, 0.1, cfg)
    (z1 * w).sum().backward()
    for net in (ph.inertia_net, ph.potential_net, ph.dissipation_net, ph.port_net):
        assert net.linears[0].weight.grad.abs().max() > 0
    W = ph.port_net.linears[0].weight
    D = torch.randn(W.shape, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    analytic = (W.grad * D).sum()
    eps = 1e-6
    with torch.no_grad():
        W += eps * D
        zp, _ = discrete_gradient_step(ph, z0, u, ctx, 0.1, cfg)
        W -= 2 * eps * D
        zm, _ = discrete_gradient_step(ph, z0, u, ctx, 0.1, cfg)
        W += eps * D
    numeric = (((zp - zm) / (2 * eps)) * w).sum()
    return float((analytic - numeric) / numeric)


def test_unconverged_steps_are_redone_with_more_substeps_and_the_rest_is_untouched():
    """With a solver budget too small for a full step, the samples that do not converge are integrated again with
    twice (then four, eight times) the substeps; the converged samples are bit-identical to the unrefined call."""
    cfg, ph = random_structure(2, 1.25)
    cfg = replace(cfg, fp_max_iters=4, fp_rtol=1e-6)
    z0, ctx, u = random_inputs(cfg, 256, 12)
    z_plain, st_plain = integrate_control_step(ph, z0, u, ctx, 0.1, cfg, refinements=0)
    z_ref, st_ref = integrate_control_step(ph, z0, u, ctx, 0.1, cfg)
    first = st_plain.converged
    assert 0 < int((~first).sum()) < len(first)  # the case exercises both branches
    assert torch.equal(z_ref[first], z_plain[first])
    assert int(st_ref.converged.sum()) > int(first.sum())  # shorter substeps converge where the full step did not
    assert st_ref.iterations > st_plain.iterations
    ok = st_ref.converged
    # float32 round-off of up to 8 summed substeps (measured 1.2e-6 at this random, large-step structure)
    assert relative_residual(st_ref)[ok].max() <= 5e-6 and bool((st_ref.dissipated >= 0).all())
