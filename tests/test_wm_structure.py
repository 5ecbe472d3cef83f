"""Structure of ELWM's port-Hamiltonian block: PD inertia, PSD dissipation, exact gradient, translation invariance."""

import pytest
import torch

from pcntf_warp._src.wm.config import ELWMConfig
from pcntf_warp._src.wm.structure import PortHamiltonian, centered, translation_momentum


def random_structure(seed: int, scale: float = 1.0, dtype=torch.float32, **cfg_kw):
    """A PortHamiltonian with default-initialised weights multiplied by ``scale`` (a harder, random H)."""
    torch.manual_seed(seed)
    cfg = ELWMConfig(**cfg_kw)
    ph = PortHamiltonian(cfg).to(dtype)
    with torch.no_grad():
        for p in ph.parameters():
            p.mul_(scale)
    return cfg, ph


def random_inputs(cfg, batch: int, seed: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(batch, cfg.d_z, generator=g).to(dtype)
    ctx = torch.randn(batch, cfg.slow_dim + cfg.meta_dim, generator=g).to(dtype)
    u = torch.randn(batch, cfg.control_dim, generator=g).to(dtype)
    return z, ctx, u


@pytest.mark.parametrize("seed,scale", [(0, 1.0), (1, 2.0), (2, 4.0)])
def test_inertia_is_symmetric_positive_definite(seed, scale):
    cfg, ph = random_structure(seed, scale)
    z, ctx, _ = random_inputs(cfg, 256, seed)
    G = ph.inertia(z[:, : cfg.n], ctx)
    assert torch.allclose(G, G.mT)
    eig = torch.linalg.eigvalsh(G.double())
    assert eig.min() >= 0.99 * cfg.inertia_eps  # L L^T is PSD, the eps I floor makes G PD


@pytest.mark.parametrize("seed,scale", [(0, 1.0), (1, 3.0)])
def test_dissipation_is_psd_and_acts_on_momenta_only(seed, scale):
    cfg, ph = random_structure(seed, scale)
    z, ctx, _ = random_inputs(cfg, 256, seed)
    n = cfg.n
    R = ph.dissipation(z[:, :n], z[:, n:], ctx).double()
    assert torch.allclose(R, R.mT)
    eig = torch.linalg.eigvalsh(R)
    assert eig.min() >= -1e-6 * eig.abs().max()
    assert R[:, :n, :].abs().max() == 0 and R[:, :, :n].abs().max() == 0  # dQ/dt = V exactly


def test_energy_gradient_matches_autograd():
    cfg, ph = random_structure(3, 1.5, dtype=torch.float64)
    z, ctx, _ = random_inputs(cfg, 64, 3, torch.float64)
    n = cfg.n
    q, p = z[:, :n].clone().requires_grad_(True), z[:, n:].clone().requires_grad_(True)
    H = ph.energy(q, p, ctx)
    gq, gp = torch.autograd.grad(H.sum(), (q, p))
    ev = ph.energy_and_grad(z[:, :n], z[:, n:], ctx)
    assert torch.allclose(ev.H, H.detach())
    assert torch.allclose(ev.dq, gq, rtol=1e-9, atol=1e-11)
    assert torch.allclose(ev.dp, gp, rtol=1e-9, atol=1e-11)
    # dH/dP = G^{-1} P = V: the Hamiltonian flow of Q is the latent velocity
    v = torch.linalg.solve(ph.inertia(z[:, :n], ctx), z[:, n:])
    assert torch.allclose(ev.dp, v)


def _with_load(ctx, seed, scale=2.0):
    """``ctx`` with a payload ratio ``lambda >= 0`` appended (the structure context of ``payload_affine``)."""
    g = torch.Generator().manual_seed(seed)
    return torch.cat([ctx, scale * torch.rand(ctx.shape[0], 1, generator=g).to(ctx.dtype)], -1)


def test_energy_gradient_matches_autograd_with_payload_affine():
    cfg, ph = random_structure(6, 1.5, dtype=torch.float64, payload_affine=True)
    z, ctx, _ = random_inputs(cfg, 64, 6, torch.float64)
    ctx = _with_load(ctx, 6)
    n = cfg.n
    q, p = z[:, :n].clone().requires_grad_(True), z[:, n:].clone().requires_grad_(True)
    gq, gp = torch.autograd.grad(ph.energy(q, p, ctx).sum(), (q, p))
    ev = ph.energy_and_grad(z[:, :n], z[:, n:], ctx)
    assert torch.allclose(ev.dq, gq, rtol=1e-9, atol=1e-11)
    assert torch.allclose(ev.dp, gp, rtol=1e-9, atol=1e-11)


def test_payload_affine_inertia_and_dissipation_are_affine_psd_in_the_payload_ratio():
    """``G(lambda) = G(0) + lambda (G(1) - G(0))`` with ``G(1) - G(0)`` PSD, and the same for ``R`` at the same
    momentum per unit of relative mass ``P / (1 + lambda)``; ``G`` stays PD."""
    cfg, ph = random_structure(7, 2.0, dtype=torch.float64, payload_affine=True)
    z, ctx, _ = random_inputs(cfg, 64, 7, torch.float64)
    n, q, p = cfg.n, z[:, : cfg.n], z[:, cfg.n :]
    at = lambda lam: torch.cat([ctx, torch.full((64, 1), lam, dtype=torch.float64)], -1)  # noqa: E731
    G0, G1, G3 = (ph.inertia(q, at(lam)) for lam in (0.0, 1.0, 3.0))
    assert torch.allclose(G3, G0 + 3.0 * (G1 - G0), atol=1e-10)
    assert torch.linalg.eigvalsh(G1 - G0).min() >= -1e-10
    assert torch.linalg.eigvalsh(G3).min() >= 0.99 * cfg.inertia_eps
    R = lambda lam: ph.dissipation(q, p * (1.0 + lam), at(lam))[:, n:, n:]  # noqa: E731
    R0, R1, R3 = R(0.0), R(1.0), R(3.0)
    assert torch.allclose(R3, R0 + 3.0 * (R1 - R0), atol=1e-10)
    assert torch.linalg.eigvalsh(R1 - R0).min() >= -1e-10
    assert float((R1 - R0).abs().max().detach()) > 1e-3  # the payload's block is there


def test_energy_gradient_without_configuration_dependent_inertia():
    cfg, ph = random_structure(4, 1.0, dtype=torch.float64, inertia_depends_on_q=False)
    z, ctx, _ = random_inputs(cfg, 32, 4, torch.float64)
    n = cfg.n
    q = z[:, :n].clone().requires_grad_(True)
    (gq,) = torch.autograd.grad(ph.energy(q, z[:, n:], ctx).sum(), q)
    assert torch.allclose(ph.energy_and_grad(z[:, :n], z[:, n:], ctx).dq, gq, rtol=1e-9, atol=1e-11)


def test_potential_energy_and_fields_are_translation_invariant():
    # float64: in float32 the shifted coordinates themselves lose ~|shift| * 6e-8 to rounding
    cfg, ph = random_structure(5, 2.0, dtype=torch.float64)
    z, ctx, _ = random_inputs(cfg, 128, 5, torch.float64)
    n = cfg.n
    q, p = z[:, :n], z[:, n:]
    shift = torch.tensor([3.7, -12.5], dtype=torch.float64).repeat(cfg.q_points)  # global planar translation
    qs = q + shift
    assert torch.allclose(ph.potential(qs, ctx), ph.potential(q, ctx), rtol=1e-12, atol=1e-12)
    assert torch.allclose(ph.energy(qs, p, ctx), ph.energy(q, p, ctx), rtol=1e-10, atol=1e-10)
    A0, B0 = ph.dissipation_port(q, p, ctx)
    A1, B1 = ph.dissipation_port(qs, p, ctx)
    assert torch.allclose(A0, A1, atol=1e-12) and torch.allclose(B0, B1, atol=1e-12)
    # a non-translation perturbation does change U (the invariance is not a triviality)
    assert not torch.allclose(ph.potential(q * 1.1, ctx), ph.potential(q, ctx), atol=1e-4)
    # and the gradient of H has no component along the translations
    dq = ph.energy_and_grad(q, p, ctx).dq
    assert translation_momentum(dq, cfg.q_points).abs().max() < 1e-12


def test_centering_is_an_orthogonal_projector():
    q = torch.randn(10, 8, dtype=torch.float64)
    r = centered(q, 4)
    assert torch.allclose(centered(r, 4), r)
    assert torch.allclose(translation_momentum(r, 4), torch.zeros(10, 2, dtype=torch.float64), atol=1e-12)
    g = torch.randn(10, 8, dtype=torch.float64)
    assert torch.allclose((centered(q, 4) * g).sum(), (q * centered(g, 4)).sum())  # self-adjoint


def test_control_port_sees_exactly_the_command_history():
    """u_k depends on a_k .. a_{k-D} (D = command_history, 0.3 s) and on no earlier command: a delay of up to D
    steps can be represented by the port, the commands before the window cannot leak in."""
    from pcntf_warp._src.wm.config import ELWMConfig
    from pcntf_warp._src.wm.structure import ControlEncoder

    cfg = ELWMConfig(command_history=3)
    torch.manual_seed(0)
    enc = ControlEncoder(cfg)
    past, acts = torch.randn(2, 3, 2), torch.randn(2, 6, 2)
    obs, meta = torch.randn(2, cfg.proprio_dim), torch.randn(2, cfg.meta_dim)
    u = enc(acts, past, obs, meta)
    for j in range(6):  # perturb a_j: only u_j .. u_{j+3} may move
        a2 = acts.clone()
        a2[:, j] += 1.0
        moved = (enc(a2, past, obs, meta) - u).abs().amax((0, 2)) > 1e-6
        assert moved.tolist() == [j <= k <= j + 3 for k in range(6)]
    p2 = past.clone()
    p2[:, 0] += 1.0  # a_{-3}: reaches u_0 only
    moved = (enc(acts, p2, obs, meta) - u).abs().amax((0, 2)) > 1e-6
    assert moved.tolist() == [True] + [False] * 5


def test_the_port_reads_the_slow_context_only_when_configured():
    """With ``port_sees_m`` u depends on M (constant over the rollout: every step moves); without it M is not read.
    A configuration saved before the field existed loads with the port it was trained with (no M)."""
    from pcntf_warp._src.wm.config import config_dict, config_from_dict
    from pcntf_warp._src.wm.structure import ControlEncoder

    torch.manual_seed(0)
    past, acts = torch.randn(2, 3, 2), torch.randn(2, 5, 2)
    obs, meta, M = torch.randn(2, 7), torch.randn(2, 8), torch.randn(2, 8)
    for sees in (False, True):
        enc = ControlEncoder(ELWMConfig(port_sees_m=sees))
        moved = (enc(acts, past, obs, meta, M + 1.0) - enc(acts, past, obs, meta, M)).abs().amax((0, 2)) > 1e-6
        assert moved.tolist() == [sees] * 5
    old = {k: v for k, v in config_dict(ELWMConfig(port_sees_m=True)).items() if k != "port_sees_m"}
    assert config_from_dict(ELWMConfig, old).port_sees_m is False
    assert config_from_dict(ELWMConfig, config_dict(ELWMConfig(port_sees_m=True))).port_sees_m is True
    with pytest.raises(Exception, match="port_sees_m"):
        ELWMConfig(port_sees_m="false").validate()  # a JSON string is not a switch


def test_regime_decodability_is_one_minus_the_batch_r2_of_a_linear_readout_of_m():
    """0 when M holds the non-input regime values linearly, about 1 - m/N for an M independent of them, the
    payload column ignored, 0 when nothing varies; the gradient reaches M."""
    from pcntf_warp._src.wm.losses import REGIME_TARGETS, regime_decodability

    g = torch.Generator().manual_seed(0)
    N = 256
    regime = torch.rand(N, 5, generator=g, dtype=torch.float64)
    mix = torch.randn(len(REGIME_TARGETS), 8, generator=g, dtype=torch.float64)
    M = regime[:, list(REGIME_TARGETS)] @ mix + 3.0
    assert float(regime_decodability(M, regime, ridge=1e-8)) < 1e-6
    noise = torch.randn(N, 8, generator=g, dtype=torch.float64, requires_grad=True)
    loss = regime_decodability(noise, regime, ridge=1e-8)
    assert 1 - 2 * 8 / N < float(loss) < 1.0
    loss.backward()
    assert noise.grad.abs().sum() > 0
    only_payload = regime.clone()
    only_payload[:, list(REGIME_TARGETS)] = 0.5
    assert float(regime_decodability(noise.detach(), only_payload)) == 0.0


def test_physical_energy_terms_vanish_when_the_latent_energy_matches_the_simulator():
    from types import SimpleNamespace

    from pcntf_warp._src.wm.losses import energy_targets, physical_energy_terms, slow_drift
    from pcntf_warp._src.wm.synthetic import synthetic_windows

    b = synthetic_windows(16, seed=0)
    K = 8
    d_ke, work, losses = energy_targets(b, K)
    # the synthetic flows close the balance: dKE = work - losses
    torch.testing.assert_close(d_ke, work - losses, rtol=1e-4, atol=1e-4)
    c = torch.tensor(2.0)
    H0 = torch.rand(16, K)
    log = SimpleNamespace(H0=H0, H1=H0 + d_ke / c, work=work / c, dissipated=losses / c)
    norm = SimpleNamespace(flow_std=torch.ones(3))
    terms = physical_energy_terms(c, log, b, norm)
    assert all(float(v) < 1e-10 for v in terms.values())
    off = physical_energy_terms(2 * c, log, b, norm)
    assert all(float(v) > 1e-3 for v in off.values())
    M = torch.randn(16, 4)
    assert float(slow_drift(M, M.unsqueeze(1).expand(-1, K, -1))) == 0.0
    assert float(slow_drift(M, M.unsqueeze(1) + torch.randn(16, K, 4))) > 0.1


def test_the_fitted_kinetic_nrmse_ignores_the_trained_scale_but_not_the_shape_of_dH():
    """``kinetic_nrmse_fit``: 0 when dH is any multiple of the simulated kinetic-energy change, whatever ``c``;
    large when dH does not follow it."""
    from types import SimpleNamespace

    from pcntf_warp._src.wm.evaluate import _physical_energy_nrmse
    from pcntf_warp._src.wm.losses import energy_targets
    from pcntf_warp._src.wm.synthetic import synthetic_windows

    b = synthetic_windows(16, seed=1)
    d_ke, work, losses = energy_targets(b, 8)
    H0 = torch.rand(16, 8, dtype=torch.float64)
    log = SimpleNamespace(H0=H0, H1=H0 + d_ke.double() / 5.0, work=work / 5.0, dissipated=losses / 5.0)
    m = _physical_energy_nrmse(torch.tensor(1.0), log, b)
    assert m["kinetic_nrmse_fit"] < 1e-6 and m["kinetic_nrmse"] > 0.5
    shuffled = SimpleNamespace(H0=H0, H1=H0 + d_ke.double().flatten()[torch.randperm(128)].view(16, 8), work=work,
                               dissipated=losses)
    assert _physical_energy_nrmse(torch.tensor(1.0), shuffled, b)["kinetic_nrmse_fit"] > 0.5
