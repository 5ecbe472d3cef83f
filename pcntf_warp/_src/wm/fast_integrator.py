"""Planner-time latent rollout of ELWM: the same AVF discrete-gradient steps as :mod:`.integrator`, without
gradients or energy bookkeeping, in a fraction of the time.

The planner rolls 32 candidates x 8 steps out every cycle. On 2 CPU cores :func:`.integrator.integrate_control_step`
spends that time in ~500 small eager torch ops per fixed-point iteration, not in arithmetic (a 128 x 128 x 128
product takes ~30-40 us, an op's dispatch ~1-5 us). This module solves the same equations (same quadrature, same
fixed-point map ``z1 -> z0 + h [(J - R_mid) gbar + B_mid u]``, the same form of preconditioner) in ~60 ops per
iteration:

- the context ``ctx = [M, mu_r]`` is constant over a rollout, so the context columns of every network's first
  layer are applied once per rollout (a per-sample bias), and the centring ``rho(Q)`` is folded into the
  remaining columns (centring is a linear projector);
- the inertia and potential networks share their input, so they run as one batched network (``bmm`` over the two
  blocks, not a block-diagonal layer that would multiply its zero blocks); the dissipation and port networks, at a
  quarter of the rows, as one network with block-diagonal layers;
- every hidden layer evaluates ``tanh(x) = 2 sigmoid(2 x) - 1`` as ``a = sigmoid(2 x)`` (a tanh costs about 8
  sigmoids here): the 2 is folded into the layer's weights, the affine ``2 a - 1`` into the next layer's weights and
  bias, and the derivative ``1 - tanh^2 = 4 a (1 - a)`` into the backward weights (:func:`_sigmoid_form`); the
  same function, equal to float32 round-off;
- ``grad H`` in closed form (as :meth:`.structure.PortHamiltonian.energy_and_grad`), the lower triangle of ``L``
  scattered and gathered by fixed 0/1 matrices folded into the output layer, the softplus offset of its diagonal
  folded into that layer's bias;
- the quasi-Newton preconditioner ``I - h/2 (J - R) diag(0, G^-1)`` is factorised once per step, from the step's
  first iterate (``A`` at its midpoint, ``G`` averaged over its quadrature nodes: an SPD stand-in for ``G`` at the
  midpoint), not once per iteration (a preconditioner changes how fast the iteration converges, not its fixed
  point), through ``(I + h/2 R G^-1)^-1 = G (G + h/2 R)^-1``, an SPD solve;
- the solve starts from the previous step's increment, plus how that increment changed beyond the last port kick,
  plus this step's kick ``h B_P (u_k - u_{k-1})`` (latent trajectories are smooth, the command changes them
  abruptly), and stops when every sample passes the reference's test ``|dz|_inf <= rtol (1 +
  |z|_inf)`` (where the reference runs its ``fp_grad_iters`` more) or, from the third update on, when the geometric tail
  ``|dz| q / (1 - q)`` of the linearly converging iteration is within that tolerance, ``q`` the larger of the last
  two ratios of successive updates (the contraction factor; the first ratio carries the guess's transient).

The result is the fixed point of the same map, each step within the same tolerance: over an 8-step rollout it
agrees with the exact fixed point to about 0.06-1.1 ``rtol (1 + |z|_inf)`` (measured in float64 on random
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


def _sigmoid_form(w: torch.Tensor, b: torch.Tensor, scale: float):
    """The layer ``x -> w h + b`` of a tanh MLP, ``h = tanh(x_prev) = 2 a - 1`` with ``a = sigmoid(2 x_prev)``,
    rewritten on ``a`` and multiplied by ``scale``: ``(2 scale w, scale (b - w 1))`` (``scale`` 2 for a hidden layer,
    whose own activation reads twice its pre-activation, 1 for an output layer). The bias sum runs in float64."""
    return 2.0 * scale * w, (scale * (b.double() - w.double().sum(-1))).to(b.dtype)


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
        self.h = self.dt / self.substeps  # [s], one AVF step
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
        # every hidden layer in sigmoid form (module docstring, ``_sigmoid_form``)
        # -- energy network: inertia (block 0) and potential (block 1), batched as [2, K, hidden] ---------------
        w1 = torch.stack([wi1[:, :n] @ C, wu1[:, :n] @ C])  # [2, hidden, n] on Q (centring folded in)
        self.e_w1 = 2.0 * w1.mT  # [2, n, hidden]
        self.e_ctx_w, self.e_ctx_b = 2.0 * torch.cat([wi1[:, n:], wu1[:, n:]], 0), 2.0 * torch.cat([bi1, bu1], 0)
        (w2, b2), (w3i, b3i), (w3u, b3u) = (_sigmoid_form(torch.stack([wi2, wu2]), torch.stack([bi2, bu2]), 2.0),
                                            _sigmoid_form(wi3, bi3, 1.0), _sigmoid_form(wu3, bu3, 1.0))
        self.e_w2, self.e_b2 = w2.mT.contiguous(), b2.unsqueeze(1)  # [2, hidden, hidden], [2, 1, hidden]
        # backward weights: the hidden-layer gradients times a (1 - a), then times 4 W
        self.e_back2, self.e_back1 = 4.0 * torch.stack([wi2, wu2]), 4.0 * w1  # [2, hidden, hidden], [2, hidden, n]
        # the inertia output: the n diagonal raw entries of L (softplus offset in the bias) and the rest of L,
        # scattered into L (flattened [n n]) by 0/1 matrices: L = softplus(diag) @ S_diag + (rest @ S_off)
        ti, tj = torch.tril_indices(n, n)
        # (index bookkeeping on the host, the matrices it builds then moved to the weights' device)
        diag_host, off_host = torch.nonzero(ti == tj).squeeze(-1), torch.nonzero(ti != tj).squeeze(-1)
        s_diag = torch.zeros(n, n * n, dtype=dtype)
        s_diag[torch.arange(n), (ti * n + tj)[diag_host]] = 1.0
        s_off = torch.zeros(len(off_host), n * n, dtype=dtype)
        s_off[torch.arange(len(off_host)), (ti * n + tj)[off_host]] = 1.0
        self.s_diag, s_off = s_diag.to(dev), s_off.to(dev)
        diag_rows, off_rows = diag_host.to(dev), off_host.to(dev)
        self.l_diag_w, self.l_diag_b = w3i[diag_rows].T.contiguous(), b3i[diag_rows] + _SOFTPLUS_ONE  # [hidden, n]
        self.l_off_w, self.l_off_b = w3i[off_rows].T @ s_off, b3i[off_rows] @ s_off  # [hidden, n n]
        self.u_w, self.u_b = w3u.T.contiguous(), b3u  # [hidden, 1], [1]
        # gradient wrt block 0 of hidden layer 2 from dK/dL (flattened) and the sigmoids of L's diagonal:
        # g2 = -(dL @ (S_off^T W3_off) + diag(dL) * sigmoid(diag) @ W3_diag); block 1: sigmoid(u) W3_u
        self.g_off = -(s_off.T @ wi3[off_rows])  # [n n, hidden]
        self.g_diag_w = -wi3[diag_rows]  # [n, hidden]
        self.g_u = wu3  # [1, hidden]
        # -- flow network: dissipation A and port B_P, input [rho(Q), P] (+ context bias) ---------------------
        r, m = self.rank, self.m
        self.f_in = 2.0 * torch.cat([torch.cat([wd1[:, :n] @ C, wd1[:, n : 2 * n]], 1),
                                     torch.cat([wp1[:, :n] @ C, wp1[:, n : 2 * n]], 1)], 0)
        self.f_ctx_w = 2.0 * torch.cat([wd1[:, 2 * n :], wp1[:, 2 * n :]], 0)
        self.f_ctx_b = 2.0 * torch.cat([bd1, bp1], 0)
        self.f_w2, self.f_b2 = _sigmoid_form(torch.block_diag(wd2, wp2), torch.cat([bd2, bp2], 0), 2.0)
        # output rows interleaved so that out.view(n, r + m) = [A | B_P] row by row
        w3f, b3f = _sigmoid_form(torch.block_diag(wd3, wp3), torch.cat([bd3, bp3]), 1.0)
        rows = torch.arange(n)[:, None]
        idx = torch.cat([torch.arange(r).repeat(n, 1) + r * rows,
                         n * r + torch.arange(m).repeat(n, 1) + m * rows], 1).flatten().to(dev)
        self.f_w3, self.f_b3 = w3f[idx], b3f[idx]
        self.eye_eps = self.eps * torch.eye(n, dtype=dtype, device=dev)
        self.s, self.w = gauss_legendre(self.nodes, dtype, dev)
        # dZ = h [gbar_P, -(gbar_Q + ...)]: the step with the sign of each half
        self.signs = torch.cat([torch.full((n,), self.h, dtype=dtype, device=dev),
                                torch.full((n,), -self.h, dtype=dtype, device=dev)])

    # -- the networks ------------------------------------------------------------------------------------------
    def _energy_grad(self, zs, bias):
        """``[dH/dP, dH/dQ]`` ``[K, 2n]`` (P first: the order of ``dZ/dt = J grad H``) and ``G [K, n, n]`` at the
        states ``zs [K, 2n]`` (``bias``: the context bias of both blocks, ``[2, K, hidden]``)."""
        n = self.n
        q, p = zs[:, :n], zs[:, n:].unsqueeze(-1)
        a1 = torch.sigmoid(torch.baddbmm(bias, q.expand(2, -1, -1), self.e_w1))  # [2, K, hidden]
        a2 = torch.sigmoid(torch.baddbmm(self.e_b2, a1, self.e_w2))
        diag = torch.addmm(self.l_diag_b, a2[0], self.l_diag_w)  # the raw diagonal of L [K, n]
        L = torch.addmm(torch.addmm(self.l_off_b, a2[0], self.l_off_w), F.softplus(diag), self.s_diag).view(-1, n, n)
        G = torch.baddbmm(self.eye_eps, L, L.mT)
        v = torch.cholesky_solve(p, torch.linalg.cholesky_ex(G).L)  # G^-1 P [K, n, 1]
        # dK/dL = -v (L^T v)^T (lower triangle gathered by the folded matrices, whose sign carries the minus)
        w = torch.bmm(L.mT, v).squeeze(-1)
        v = v.squeeze(-1)
        g2 = torch.empty_like(a2)  # dH / d(hidden layer 2), block by block
        diag_grad = (v * w).mul_(torch.sigmoid(diag))  # dK/dL_ii = -v_i w_i, times softplus'
        torch.addmm(torch.mm((v.unsqueeze(-1) * w.unsqueeze(-2)).flatten(1), self.g_off), diag_grad, self.g_diag_w,
                    out=g2[0])
        torch.mul(torch.sigmoid(torch.addmm(self.u_b, a2[1], self.u_w)), self.g_u, out=g2[1])  # dU = sigmoid(u)
        g2.mul_(a2)
        g1 = torch.bmm(torch.addcmul(g2, g2, a2, value=-1.0), self.e_back2)  # dH / d(hidden layer 1)
        g1.mul_(a1)
        g1 = torch.addcmul(g1, g1, a1, value=-1.0)
        dq = torch.addmm(torch.mm(g1[1], self.e_back1[1]), g1[0], self.e_back1[0])
        return torch.cat([v, dq], -1), G

    def _flow(self, zm, bias):
        """``[A | B_P]`` ``[B, n, r + m]`` at the states ``zm [B, 2n]``."""
        a = torch.sigmoid(torch.addmm(bias, zm, self.f_in.T))
        a = torch.sigmoid(torch.addmm(self.f_b2, a, self.f_w2.T))
        return torch.addmm(self.f_b3, a, self.f_w3.T).view(-1, self.n, self.rank + self.m)

    def _node_bias(self, e_rows):
        """The energy network's context bias ``[2, nodes B, hidden]`` at every quadrature node from its rows
        ``[B, 2 hidden]`` (inertia block first)."""
        return e_rows.repeat(self.nodes, 1).view(-1, 2, e_rows.shape[1] // 2).transpose(0, 1).contiguous()

    # -- rollout -----------------------------------------------------------------------------------------------
    def _solve_step(self, z, z1, neg_u, e_bias, f_bias):
        """One AVF step of ``self.h`` [s] from ``z [B, 2n]`` with ``-u [B, m, 1]`` held, from the first guess ``z1``:
        ``(z1, iterations, [A | B_P] at the last midpoint, converged [B])``."""
        n, r, b, nodes, h = self.n, self.rank, z.shape[0], self.nodes, self.h
        s, w = self.s.view(-1, 1, 1), self.w.view(1, -1)
        s_inv = G = last = ratio_prev = None
        for it in range(1, self.max_iters + 1):
            back = z - z1
            grad, g_nodes = self._energy_grad(torch.addcmul(z, s, back, value=-1.0).view(nodes * b, 2 * n), e_bias)
            flux = torch.mm(w, grad.view(nodes, -1)).view(b, 2 * n)  # [gbar_P, gbar_Q]
            ab = self._flow(torch.add(z, back, alpha=-0.5), f_bias)
            if s_inv is None:
                # the step's preconditioner, from its first iterate: G averaged over the quadrature nodes (an SPD
                # stand-in for G at the midpoint); y = (G + h/2 A A^T)^-1 r_P, d_P = G y, d_Q = r_Q + h/2 y
                G = torch.mm(w, g_nodes.view(nodes, -1)).view(b, n, n)
                A = ab[..., :r]
                s_inv = torch.cholesky_inverse(torch.linalg.cholesky_ex(torch.baddbmm(G, A, A.mT, alpha=0.5 * h)).L)
            at_g = torch.bmm(ab[..., :r].mT, flux[:, :n].unsqueeze(-1))
            flux[:, n:] += torch.bmm(ab, torch.cat([at_g, neg_u], 1)).squeeze(-1)  # gbar_Q + R gbar_P - B u
            res = torch.addcmul(back, self.signs, flux)  # h (J - R) gbar + h B u + z - z1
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
        n, r, b = self.n, self.rank, z0.shape[0]
        e_rows = F.linear(ctx, self.e_ctx_w, self.e_ctx_b)
        f_bias = F.linear(ctx, self.f_ctx_w, self.f_ctx_b)
        e_bias = self._node_bias(e_rows)
        h = self.h
        out = z0.new_full((b, u.shape[1], z0.shape[1]), float("nan"))
        rows = torch.arange(b, device=z0.device)  # the samples still in the batch
        z, dz, trend, ab = z0, None, None, None
        iterations = []
        for k in range(u.shape[1]):
            neg_u = -u[rows, k].unsqueeze(-1)
            kick = None
            if k > 0:  # the port force changes with the command: h B_P (u_k - u_{k-1}) on the predicted momentum
                du = (u[rows, k] - u[rows, k - 1]).unsqueeze(-1)
                kick = torch.cat([torch.zeros_like(z[:, :n]), h * torch.bmm(ab[..., r:], du).squeeze(-1)], -1)
            iters = 0
            for sub in range(self.substeps):
                # latent trajectories are smooth: the last increment, its change without the last kick, this kick
                guess = z if dz is None else z + dz
                if trend is not None:
                    guess = guess + trend
                if kick is not None and sub == 0:
                    guess = guess + kick
                z1, it, ab, done = self._solve_step(z, guess, neg_u, e_bias, f_bias)
                iters += it
                if not bool(done.all()):  # drop the samples that did not converge
                    rows, z, z1, ab, neg_u = rows[done], z[done], z1[done], ab[done], neg_u[done]
                    dz = None if dz is None else dz[done]
                    trend = None if trend is None else trend[done]
                    e_rows, f_bias = e_rows[done], f_bias[done]
                    e_bias = self._node_bias(e_rows)
                    if kick is not None:
                        kick = kick[done]
                    if rows.numel() == 0:
                        iterations.append(iters)
                        return out, iterations, torch.zeros(b, dtype=torch.bool, device=z0.device)
                new_dz = z1 - z
                if dz is not None:
                    trend = new_dz - dz if kick is None or sub > 0 else new_dz - dz - kick
                dz, z = new_dz, z1
            out[rows, k] = z
            iterations.append(iters)
        converged = torch.zeros(b, dtype=torch.bool, device=z0.device)
        converged[rows] = True
        return out, iterations, converged
