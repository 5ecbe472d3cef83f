"""Average-vector-field (AVF) discrete-gradient integrator of the port-Hamiltonian transition.

One step of size ``h`` from ``z0 = [q0, p0]`` with input ``u`` solves

    z1 = z0 + h [ (J - R_mid) gbar + B_mid u ],     gbar = int_0^1 grad H(z0 + s (z1 - z0)) ds,

with ``R`` and ``B`` frozen at the midpoint ``(z0 + z1) / 2`` and the integral taken by Gauss-Legendre
quadrature along the segment. Because ``H(z1) - H(z0) = gbar^T (z1 - z0)`` (fundamental theorem of calculus,
up to the quadrature error, which for a smooth ``H``, 4 nodes and the latent steps of a trained model
(|dz| ~ 0.3) is far below float32 round-off) and ``gbar^T J gbar = 0``, the step satisfies the discrete energy balance

    H(z1) - H(z0) = h (y^T u - gbar^T R gbar),    y = B^T gbar,

and the dissipated power ``gbar^T R gbar = |A^T gbar_P|^2`` is a sum of squares, non-negative on every step.
The plain implicit midpoint rule does not have this property for a non-quadratic ``H`` (its energy error is
O(h^3)); the Gonzalez discrete gradient does, but its correction term divides by ``|z1 - z0|^2`` and is noisy
in float32 for small steps, and it breaks the exact momentum balance below. The AVF gradient inherits every
linear symmetry of ``H``: since ``grad_Q H`` sums to zero over the latent points at every quadrature node, so
does ``gbar_Q``, and the translation momenta change only by the projected port and dissipation forces.

Solve: a fixed-point iteration, preconditioned by the part of its Jacobian that makes it stiff,
``(h/2) (J - R) diag(0, G^{-1})`` (inertia and dissipation; the curvature of ``U`` is left out), which turns it
into a quasi-Newton iteration that converges (contraction ~0.15 per iteration, 6-9 iterations to 1e-6) on
trained models whose learned dissipation makes ``h |R G^{-1}|`` reach ~1.7, where the plain iteration diverges.
It runs without gradient until ``|dz|_inf <= rtol (1 + |z|_inf)``, then
``fp_grad_iters`` more iterations run with gradient. Differentiating only those last iterations is the
truncated Neumann series of the implicit-function gradient ``(I - dF/dz1)^{-1} dF/dtheta``; with the
preconditioner, one iteration applies ``P^{-1} ~ (I - dF/dz1)^{-1}``, but the part of the Jacobian ``P`` leaves
out (the curvature of ``U``, the state dependence of ``G``, ``R`` and ``B``) is not small on trained models: one
iteration biased training measurably (README, "ELWM"), two are the default and four gave the same model. Unrolling
every iteration would cost several times the memory and time.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch

from .structure import PortHamiltonian, translation_momentum


@lru_cache(maxsize=32)
def gauss_legendre(nodes: int, dtype=torch.float32, device="cpu"):
    """Gauss-Legendre nodes ``s [nodes]`` on [0, 1] and weights ``w [nodes]`` (summing to 1); cached, read-only."""
    import numpy as np

    x, w = np.polynomial.legendre.leggauss(int(nodes))
    as_t = lambda a: torch.tensor(a, dtype=torch.float64).to(dtype=dtype, device=device)  # noqa: E731
    return as_t(0.5 * (x + 1.0)), as_t(0.5 * w)


@dataclass
class StepTerms:
    """Energy and momentum bookkeeping of one step (or of the substeps of one control step), per sample.

    All ``[B]`` except ``momentum_change`` and ``momentum_forcing`` (``[B, 2]``). ``work`` is ``h y^T u`` and
    ``dissipated`` is ``h gbar^T R gbar`` (energy, not power: divide by ``h`` for the power).
    """

    H0: torch.Tensor
    H1: torch.Tensor
    work: torch.Tensor
    dissipated: torch.Tensor
    momentum_change: torch.Tensor
    momentum_forcing: torch.Tensor
    iterations: int
    converged: torch.Tensor  # bool [B]

    @property
    def residual(self) -> torch.Tensor:
        """``H(z1) - H(z0) - (work - dissipated)``, evaluated in float64 from the float32 terms."""
        return (self.H1.double() - self.H0.double()) - (self.work.double() - self.dissipated.double())

    @property
    def momentum_residual(self) -> torch.Tensor:
        """Change of the translation momenta minus their discrete forcing ``h [B u - R gbar]``, ``[B, 2]``."""
        return self.momentum_change.double() - self.momentum_forcing.double()


def avf_gradient(ph: PortHamiltonian, z0: torch.Tensor, z1: torch.Tensor, ctx: torch.Tensor, s, w):
    """``gbar = int_0^1 grad H(z0 + s (z1 - z0)) ds`` by the quadrature ``(s, w)``: ``(gbar_Q, gbar_P)``."""
    nodes, (b, d) = s.shape[0], z0.shape
    n = d // 2
    zs = z0.unsqueeze(0) + s.view(-1, 1, 1) * (z1 - z0).unsqueeze(0)  # [nodes, B, d]
    zs = zs.reshape(nodes * b, d)
    ev = ph.energy_and_grad(zs[:, :n], zs[:, n:], ctx.repeat(nodes, 1))
    wv = w.view(-1, 1, 1)
    gq = (wv * ev.dq.view(nodes, b, n)).sum(0)
    gp = (wv * ev.dp.view(nodes, b, n)).sum(0)
    return gq, gp


def _fixed_point_update(ph, z0, z1, u, ctx, h: float, s, w, precondition: bool):
    """One (preconditioned) fixed-point update ``z1 -> z1'`` and the energy terms of the map at ``z1``."""
    n = z0.shape[1] // 2
    gq, gp = avf_gradient(ph, z0, z1, ctx, s, w)
    zm = 0.5 * (z0 + z1)
    A, Bp = ph.dissipation_port(zm[:, :n], zm[:, n:], ctx)
    At_gp = (A.mT @ gp.unsqueeze(-1)).squeeze(-1)  # A^T gbar_P
    r_gp = (A @ At_gp.unsqueeze(-1)).squeeze(-1)  # R gbar_P
    bu = (Bp @ u.unsqueeze(-1)).squeeze(-1)  # B u
    target = torch.cat([z0[:, :n] + h * gp, z0[:, n:] + h * (-gq - r_gp + bu)], -1)
    r = target - z1
    if precondition:
        # solve (I - h/2 (J - R) diag(0, G^-1)) delta = r: block upper-triangular
        # [[I, -h/2 Ginv], [0, I + h/2 R Ginv]]
        G = ph.inertia(zm[:, :n], ctx)
        eye = torch.eye(n, dtype=z0.dtype, device=z0.device)
        g_inv = torch.cholesky_inverse(torch.linalg.cholesky(G))
        d_p = torch.linalg.solve(eye + 0.5 * h * (A @ A.mT) @ g_inv, r[:, n:].unsqueeze(-1)).squeeze(-1)
        d_q = r[:, :n] + 0.5 * h * (g_inv @ d_p.unsqueeze(-1)).squeeze(-1)
        z_new = z1 + torch.cat([d_q, d_p], -1)
    else:
        z_new = target
    terms = dict(
        work=h * (gp * bu).sum(-1),
        dissipated=h * (At_gp * At_gp).sum(-1),
        forcing=h * translation_momentum(bu - r_gp, ph.points),
    )
    return z_new, terms


def _converged(z_new, z_old, rtol: float) -> torch.Tensor:
    return (z_new - z_old).abs().amax(-1) <= rtol * (1.0 + z_new.abs().amax(-1))


def discrete_gradient_step(ph: PortHamiltonian, z0, u, ctx, h: float, cfg, H0=None):
    """One AVF discrete-gradient step.

    Args:
        ph: the learned structure.
        z0: ``[B, 2n]`` state ``[Q, P]``.
        u: ``[B, m]`` latent control input (held over the step).
        ctx: ``[B, c]`` context ``[M, mu_r]``.
        h: step [s].
        cfg: an :class:`~.config.ELWMConfig` (quadrature and solver settings).
        H0: ``H(z0)`` if already known (the previous step's ``H1``).

    Returns:
        ``(z1, StepTerms)``.
    """
    n = z0.shape[1] // 2
    s, w = gauss_legendre(cfg.quad_nodes, z0.dtype, z0.device)
    z1 = z0.detach()
    iters = 0
    with torch.no_grad():
        for _ in range(cfg.fp_max_iters):
            z_new, _ = _fixed_point_update(ph, z0, z1, u, ctx, h, s, w, cfg.fp_precondition)
            iters += 1
            done = _converged(z_new, z1, cfg.fp_rtol)
            z1 = z_new
            if bool(done.all()):
                break
    converged = None
    for _ in range(max(1, cfg.fp_grad_iters)):
        z_prev = z1
        z1, terms = _fixed_point_update(ph, z0, z1, u, ctx, h, s, w, cfg.fp_precondition)
        iters += 1
        converged = _converged(z1.detach(), z_prev.detach(), cfg.fp_rtol)
    if H0 is None:
        H0 = ph.energy(z0[:, :n], z0[:, n:], ctx)
    H1 = ph.energy(z1[:, :n], z1[:, n:], ctx)
    step = StepTerms(
        H0=H0,
        H1=H1,
        work=terms["work"],
        dissipated=terms["dissipated"],
        momentum_change=translation_momentum(z1[:, n:] - z0[:, n:], ph.points),
        momentum_forcing=terms["forcing"],
        iterations=iters,
        converged=converged,
    )
    return z1, step


#: How many times a control step whose fixed-point solve did not converge is retried with twice the substeps.
MAX_REFINEMENTS = 3


def integrate_control_step(ph: PortHamiltonian, z0, u, ctx, dt: float, cfg, H0=None, substeps: int | None = None,
                           refinements: int = MAX_REFINEMENTS):
    """Advance one control period ``dt`` in ``cfg.substeps`` discrete-gradient steps with ``u`` held.

    The samples whose fixed-point solve did not converge (out-of-distribution contexts can make the iteration
    stall) are integrated again with twice the substeps, up to ``refinements`` times: a shorter step contracts
    better, and every substep keeps the exact discrete balance, so the result stays energy-consistent. Samples
    that converge are untouched (bit for bit). ``StepTerms.converged`` reports the final state.

    Returns ``(z1, StepTerms)`` with the terms summed over the substeps (so the balance holds per control step).
    """
    substeps = cfg.substeps if substeps is None else substeps
    z, total = _integrate(ph, z0, u, ctx, dt, cfg, H0, substeps)
    bad = ~total.converged
    if refinements <= 0 or not bool(bad.any()):
        return z, total
    idx = bad.nonzero().squeeze(-1)
    H0_bad = None if H0 is None else H0[idx]
    z_b, t_b = integrate_control_step(ph, z0[idx], u[idx], ctx[idx], dt, cfg, H0_bad, 2 * substeps, refinements - 1)
    merged = {}
    for name in ("H0", "H1", "work", "dissipated", "momentum_change", "momentum_forcing", "converged"):
        full = getattr(total, name)
        merged[name] = full.index_put((idx,), getattr(t_b, name))
    return z.index_put((idx,), z_b), StepTerms(iterations=total.iterations + t_b.iterations, **merged)


def _integrate(ph, z0, u, ctx, dt: float, cfg, H0, substeps: int):
    h = dt / substeps
    z = z0
    total = None
    for _ in range(substeps):
        z, st = discrete_gradient_step(ph, z, u, ctx, h, cfg, H0=H0 if total is None else total.H1)
        if total is None:
            total = st
        else:
            total = StepTerms(
                H0=total.H0,
                H1=st.H1,
                work=total.work + st.work,
                dissipated=total.dissipated + st.dissipated,
                momentum_change=total.momentum_change + st.momentum_change,
                momentum_forcing=total.momentum_forcing + st.momentum_forcing,
                iterations=total.iterations + st.iterations,
                converged=total.converged & st.converged,
            )
    return z, total
