"""Planner-time latent rollout of ELWM: the same AVF discrete-gradient steps as :mod:`.integrator`, without
gradients or energy bookkeeping, in a fraction of the time.

The planner rolls 32 candidates x 8 steps out every cycle. On 2 CPU cores :func:`.integrator.integrate_control_step`
spends that time in ~500 small eager torch ops per fixed-point iteration, not in arithmetic (a 128 x 128 x 128
product takes ~30 us, an op's dispatch ~3-5 us). This module solves the same equations (same quadrature, same
fixed-point map ``z1 -> z0 + h [(J - R_mid) gbar + B_mid u]``, the same form of preconditioner) in ~50 ops per
iteration:

- the context ``ctx = [M, mu_r]`` is constant over a rollout, so the context columns of every network's first
  layer are applied once per rollout (a per-sample bias), and the centring ``rho(Q)`` is folded into the
  remaining columns (centring is a linear projector);
- the inertia and potential networks share their input, so they run as one network with block-diagonal hidden
  and output layers; so do the dissipation and port networks;
- ``grad H`` in closed form (as :meth:`.structure.PortHamiltonian.energy_and_grad`), the lower triangle of ``L``
  scattered and gathered by fixed 0/1 matrices folded into the output layer, the softplus offset of its diagonal
  folded into that layer's bias;
- the quasi-Newton preconditioner ``I - h/2 (J - R) diag(0, G^-1)`` is factorised once per step, from the step's
  first iterate (``A`` at its midpoint, ``G`` averaged over its quadrature nodes: an SPD stand-in for ``G`` at the
  midpoint), not once per iteration (a preconditioner changes how fast the iteration converges, not its fixed
  point), through ``(I + h/2 R G^-1)^-1 = G (G + h/2 R)^-1``, an SPD solve;
- the solve starts from the previous step's increment plus the port's kick ``h B_P (u_k - u_{k-1})`` (latent
  trajectories are smooth), and stops when every sample passes the reference's test ``|dz|_inf <= rtol (1 +
  |z|_inf)`` (where the reference runs its ``fp_grad_iters`` more) or, from the third update on, when the geometric tail
  ``|dz| q / (1 - q)`` of the linearly converging iteration is within that tolerance, ``q`` the larger of the last
  two ratios of successive updates (the contraction factor; the first ratio carries the guess's transient).

The result is the fixed point of the same map, each step within the same tolerance: over an 8-step rollout it
agrees with the exact fixed point to about 0.03-1.4 ``rtol (1 + |z|_inf)`` (measured in float64 on random
structures; the reference: 0.001-0.04), with :meth:`~.models.ELWM.rollout` in float32 to ~4e-6 on the shipped
model (tests/test_fast_integrator.py checks latents and decoded poses). A sample that does not converge within the
reference's iteration budget (``fp_max_iters + fp_grad_iters``) leaves the batch and is integrated by the reference
integrator, which refines its steps (:data:`.integrator.MAX_REFINEMENTS`). The converse
is not mirrored: a sample whose reference iteration misses its test within the budget (it then integrates that step
in two or more substeps) can converge here, and then the two differ by the refinement's discretisation difference.
On 1,920 samples of captured planner rollouts neither happened; in a 6-robot benchmark batch 18 of 501 rollouts had
samples that went to the reference. Training and the end-to-end fine-tuning keep the differentiable reference: this
path runs under ``no_grad`` on a frozen model.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F

from ..errors import ArgumentError
from .integrator import gauss_legendre
from .structure import _SOFTPLUS_ONE, PortHamiltonian, centered


class FastTransition:
    """The learned structure of a :class:`~.structure.PortHamiltonian` repacked for planner-time rollouts.

    Build it once per frozen model (``FastTransition(model.ph, model.cfg)``); a model whose weights change needs
    a new one. Only the default structure is supported (``inertia_depends_on_q`` and ``fp_precondition``, no
    ``payload_affine``):
    :meth:`supports` says whether a configuration is, and the caller uses the reference integrator otherwise.
    """

    @staticmethod
    def supports(cfg) -> bool:
        """Whether the structure of an :class:`~.config.ELWMConfig` is the one this path implements."""
        return bool(cfg.inertia_depends_on_q) and bool(cfg.fp_precondition) and not cfg.payload_affine

    def __init__(self, ph: PortHamiltonian, cfg):
        if not self.supports(cfg):
            raise ArgumentError("FastTransition needs inertia_depends_on_q=True, fp_precondition=True and "
                                "payload_affine=False")
        n, self.n, self.rank, self.m, self.eps = ph.n, ph.n, ph.rank, ph.control_dim, float(ph.eps)
        self.dt, self.substeps = float(cfg.dt), int(cfg.substeps)
        self.nodes, self.rtol = int(cfg.quad_nodes), float(cfg.fp_rtol)
        # the reference's budget: its iterations without gradient and its final ones
        self.max_iters = max(2, int(cfg.fp_max_iters) + max(1, int(cfg.fp_grad_iters)))
        lin = lambda mlp: [(layer.weight.detach(), layer.bias.detach()) for layer in mlp.linears]  # noqa: E731
        (wi1, bi1), (wi2, bi2), (wi3, bi3) = lin(ph.inertia_net)
        (wu1, bu1), (wu2, bu2), (wu3, bu3) = lin(ph.potential_net)
        (wd1, bd1), (wd2, bd2), (wd3, bd3) = lin(ph.dissipation_net)
        (wp1, bp1), (wp2, bp2), (wp3, bp3) = lin(ph.port_net)
        dtype, dev = wi1.dtype, wi1.device
        C = centered(torch.eye(2 * ph.points, dtype=dtype, device=dev), ph.points)  # rho(Q) = C Q (C symmetric)
        # -- energy network: inertia (hidden [:hi]) and potential (hidden [hi:]) side by side -----------------
        self.e_in = torch.cat([wi1[:, :n] @ C, wu1[:, :n] @ C], 0)  # [hidden, n] on Q (centring folded in)
        self.e_ctx_w, self.e_ctx_b = torch.cat([wi1[:, n:], wu1[:, n:]], 0), torch.cat([bi1, bu1], 0)
        self.e_w2, self.e_b2 = torch.block_diag(wi2, wu2), torch.cat([bi2, bu2], 0)
        # output columns: the n diagonal raw entries of L (softplus offset folded into the bias), U, the rest of L
        # (index bookkeeping on the host, the matrices it builds then moved to the weights' device)
        ti, tj = torch.tril_indices(n, n)
        diag_rows = torch.nonzero(ti == tj).squeeze(-1)
        off_rows = torch.nonzero(ti != tj).squeeze(-1)
        order = torch.cat([diag_rows, torch.tensor([len(ti)]), off_rows]).to(dev)
        zeros_u = torch.zeros(1, wi3.shape[1], dtype=dtype, device=dev)
        zeros_i = torch.zeros(wi3.shape[0], wu3.shape[1], dtype=dtype, device=dev)
        w3 = torch.cat([torch.cat([wi3, zeros_i], 1), torch.cat([zeros_u, wu3], 1)], 0)  # [n(n+1)/2 + 1, hidden]
        offset = torch.cat([(ti == tj).to(dtype) * _SOFTPLUS_ONE, torch.zeros(1, dtype=dtype)]).to(dev)
        b3 = torch.cat([bi3, bu3]) + offset
        self.e_w3, self.e_b3 = w3[order], b3[order]
        # L (flattened [n n]) = softplus(out[:, :n]) @ S_diag + out[:, n+1:] @ S_off
        s_diag = torch.zeros(n, n * n, dtype=dtype)
        s_diag[torch.arange(n), (ti * n + tj)[diag_rows]] = 1.0
        s_off = torch.zeros(len(off_rows), n * n, dtype=dtype)
        s_off[torch.arange(len(off_rows)), (ti * n + tj)[off_rows]] = 1.0
        self.s_diag, self.s_off = s_diag.to(dev), s_off.to(dev)
        # gradient wrt the hidden layer 2 from dK/dL (flattened) and the sigmoids of the first n + 1 outputs:
        # g2 = dL @ (S_off^T W3_off) + [dL @ S_diag^T, 1] * sigmoid(out[:, :n+1]) @ W3[:n+1]
        self.g_off = self.s_off.T @ self.e_w3[n + 1 :]  # [n n, hidden]
        self.g_diag = torch.cat([self.s_diag.T, torch.zeros(n * n, 1, dtype=dtype, device=dev)], 1)  # [n n, n+1]
        self.g_one = torch.cat([torch.zeros(n, dtype=dtype, device=dev), torch.ones(1, dtype=dtype, device=dev)])
        self.g_w3 = self.e_w3[: n + 1]  # [n+1, hidden]
        # -- flow network: dissipation A and port B_P, input [rho(Q), P] (+ context bias) ---------------------
        r, m = self.rank, self.m
        self.f_in = torch.cat([torch.cat([wd1[:, :n] @ C, wd1[:, n : 2 * n]], 1),
                               torch.cat([wp1[:, :n] @ C, wp1[:, n : 2 * n]], 1)], 0)
        self.f_ctx_w = torch.cat([wd1[:, 2 * n :], wp1[:, 2 * n :]], 0)
        self.f_ctx_b = torch.cat([bd1, bp1], 0)
        self.f_w2, self.f_b2 = torch.block_diag(wd2, wp2), torch.cat([bd2, bp2], 0)
        # output rows interleaved so that out.view(n, r + m) = [A | B_P] row by row
        w3f = torch.block_diag(wd3, wp3)
        b3f = torch.cat([bd3, bp3])
        rows = torch.arange(n)[:, None]
        idx = torch.cat([torch.arange(r).repeat(n, 1) + r * rows,
                         n * r + torch.arange(m).repeat(n, 1) + m * rows], 1).flatten().to(dev)
        self.f_w3, self.f_b3 = w3f[idx], b3f[idx]
        self.eye_eps = self.eps * torch.eye(n, dtype=dtype, device=dev)
        self.s, self.w = gauss_legendre(self.nodes, dtype, dev)

    # -- the networks ------------------------------------------------------------------------------------------
    def _energy_grad(self, zs, bias):
        """``[dH/dQ, dH/dP]`` ``[K, 2n]`` and ``G [K, n, n]`` at the states ``zs [K, 2n]`` (``bias``: the context
        bias ``[K, hidden]``)."""
        n = self.n
        q, p = zs[:, :n], zs[:, n:].unsqueeze(-1)
        h1 = torch.tanh(torch.addmm(bias, q, self.e_in.T))
        h2 = torch.tanh(torch.addmm(self.e_b2, h1, self.e_w2.T))
        head = torch.addmm(self.e_b3[: n + 1], h2, self.e_w3[: n + 1].T)  # diag of L (raw), U: contiguous
        rest = torch.addmm(self.e_b3[n + 1 :], h2, self.e_w3[n + 1 :].T)
        L = torch.addmm(torch.mm(F.softplus(head[:, :n]), self.s_diag), rest, self.s_off).view(-1, n, n)
        G = torch.baddbmm(self.eye_eps, L, L.mT)
        v = torch.cholesky_solve(p, torch.linalg.cholesky_ex(G).L)  # G^-1 P [K, n, 1]
        # dK/dL = -v (L^T v)^T (lower triangle gathered by the folded matrices); the minus sign is applied below
        d_l = (v * (L * v).sum(-2, keepdim=True)).flatten(1)
        d_head = torch.addmm(self.g_one, d_l, self.g_diag, alpha=-1.0).mul_(torch.sigmoid(head))
        g2 = torch.addmm(torch.mm(d_l, self.g_off), d_head, self.g_w3, beta=-1.0)
        g2 = torch.addcmul(g2, g2 * h2, h2, value=-1.0)
        g1 = torch.mm(g2, self.e_w2)
        g1 = torch.addcmul(g1, g1 * h1, h1, value=-1.0)
        return torch.cat([torch.mm(g1, self.e_in), v.squeeze(-1)], -1), G

    def _flow(self, zm, bias):
        """``[A | B_P]`` ``[B, n, r + m]`` at the states ``zm [B, 2n]``."""
        h = torch.tanh(torch.addmm(bias, zm, self.f_in.T))
        h = torch.tanh(torch.addmm(self.f_b2, h, self.f_w2.T))
        return torch.addmm(self.f_b3, h, self.f_w3.T).view(-1, self.n, self.rank + self.m)

    # -- rollout -----------------------------------------------------------------------------------------------
    def _solve_step(self, z, z1, neg_u, e_bias, f_bias, h: float):
        """One AVF step of ``h`` [s] from ``z [B, 2n]`` with ``-u [B, m, 1]`` held, from the first guess ``z1``:
        ``(z1, iterations, [A | B_P] at the last midpoint, converged [B])``."""
        n, r, b, nodes = self.n, self.rank, z.shape[0], self.nodes
        s, w = self.s.view(-1, 1, 1), self.w.view(1, -1)
        s_inv = G = last = ratio_prev = None
        for it in range(1, self.max_iters + 1):
            zs = torch.addcmul(z.unsqueeze(0), s, (z1 - z).unsqueeze(0)).view(nodes * b, 2 * n)
            grad, g_nodes = self._energy_grad(zs, e_bias)
            gbar = torch.mm(w, grad.view(nodes, -1)).view(b, 2 * n)
            ab = self._flow(0.5 * (z + z1), f_bias)
            if s_inv is None:
                # the step's preconditioner, from its first iterate: G averaged over the quadrature nodes (an SPD
                # stand-in for G at the midpoint); y = (G + h/2 A A^T)^-1 r_P, d_P = G y, d_Q = r_Q + h/2 y
                G = torch.mm(w, g_nodes.view(nodes, -1)).view(b, n, n)
                A = ab[..., :r]
                s_inv = torch.cholesky_inverse(torch.linalg.cholesky_ex(torch.baddbmm(G, A, A.mT, alpha=0.5 * h)).L)
            at_g = torch.bmm(ab[..., :r].mT, gbar[:, n:].unsqueeze(-1))
            force = torch.bmm(ab, torch.cat([at_g, neg_u], 1)).squeeze(-1)  # R gbar_P - B u
            res = torch.cat([gbar[:, n:], -gbar[:, :n] - force], -1).mul_(h).add_(z).sub_(z1)
            y = torch.bmm(s_inv, res[:, n:].unsqueeze(-1))
            step = torch.cat([torch.add(res[:, :n], y.squeeze(-1), alpha=0.5 * h), torch.bmm(G, y).squeeze(-1)], -1)
            z1 = z1 + step
            size = step.abs().amax(-1)
            tol = self.rtol * (1.0 + z1.abs().amax(-1))
            done = size <= tol  # the reference's test (it then runs fp_grad_iters more)
            if ratio_prev is not None:  # from the third update on (the first carries the guess's transient)
                ratio = size / last.clamp_min(1e-30)  # the contraction factor, per sample
                q = torch.maximum(ratio, ratio_prev)
                done |= (q < 0.5) & (size * q / (1.0 - q) <= tol)  # the geometric tail of a linear convergence
                ratio_prev = ratio
            elif last is not None:
                ratio_prev = size / last.clamp_min(1e-30)
            if bool(done.all()):
                break
            last = size
        return z1, it, ab, done & torch.isfinite(z1).all(-1)

    @torch.no_grad()
    def rollout(self, z0: torch.Tensor, u: torch.Tensor, ctx: torch.Tensor):
        """``(z [B, K, d_z], iterations, converged [B])``: the latents after each of the ``K`` control steps of
        ``u [B, K, m]`` from ``z0 [B, d_z]`` under the context ``ctx [B, c]``, the fixed-point iterations of each
        control step (a list), and which samples converged at every step. A sample that does not converge within the
        budget leaves the batch (its latents from that step on are NaN) and the others go on: the caller integrates
        it with the reference integrator."""
        n, r, b, nodes = self.n, self.rank, z0.shape[0], self.nodes
        e_rows = F.linear(ctx, self.e_ctx_w, self.e_ctx_b)
        f_bias = F.linear(ctx, self.f_ctx_w, self.f_ctx_b)
        e_bias = e_rows.repeat(nodes, 1)
        h = self.dt / self.substeps
        out = z0.new_full((b, u.shape[1], z0.shape[1]), float("nan"))
        rows = torch.arange(b, device=z0.device)  # the samples still in the batch
        z, dz, ab = z0, None, None
        iterations = []
        for k in range(u.shape[1]):
            neg_u = -u[rows, k].unsqueeze(-1)
            kick = None
            if k > 0:  # the port force changes with the command: h B_P (u_k - u_{k-1}) on the predicted momentum
                du = (u[rows, k] - u[rows, k - 1]).unsqueeze(-1)
                kick = torch.cat([torch.zeros_like(z[:, :n]), h * torch.bmm(ab[..., r:], du).squeeze(-1)], -1)
            iters = 0
            for sub in range(self.substeps):
                guess = z if dz is None else z + dz  # latent trajectories are smooth
                if kick is not None and sub == 0:
                    guess = guess + kick
                z1, it, ab, done = self._solve_step(z, guess, neg_u, e_bias, f_bias, h)
                iters += it
                if not bool(done.all()):  # drop the samples that did not converge
                    rows, z, z1, ab, neg_u = rows[done], z[done], z1[done], ab[done], neg_u[done]
                    dz = None if dz is None else dz[done]
                    e_rows, f_bias = e_rows[done], f_bias[done]
                    e_bias = e_rows.repeat(nodes, 1)
                    if kick is not None:
                        kick = kick[done]
                    if rows.numel() == 0:
                        iterations.append(iters)
                        return out, iterations, torch.zeros(b, dtype=torch.bool, device=z0.device)
                dz, z = z1 - z, z1
            out[rows, k] = z
            iterations.append(iters)
        converged = torch.zeros(b, dtype=torch.bool, device=z0.device)
        converged[rows] = True
        return out, iterations, converged
