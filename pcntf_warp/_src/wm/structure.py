"""The port-Hamiltonian structure of ELWM: inertia, stored energy, dissipation, control port, control encoder.

Notation (paper, Sec. "Energy-Structured Latent World Model"): ``Z = [Q, P]`` with ``Q, P`` of size ``n``,
context ``ctx = [M, mu_r]`` (slow latent and normalised robot meta-information, constant over a rollout).

- Inertia ``G(M, mu_r, c) = L L^T + eps I`` with ``L`` lower-triangular from an MLP, positive diagonal through a
  softplus; ``c = rho(Q)`` so that ``G`` depends on the configuration and ``H`` is non-separable, as the paper
  states (switch off with ``inertia_depends_on_q``).
- Stored energy ``H = 1/2 P^T G^{-1} P + U(rho(Q), M, mu_r)`` with ``U = softplus(MLP) >= 0``: bounded below,
  so that the energy residual can be measured relative to ``|H|``.
- ``rho(Q)`` centres the ``q_points`` latent planar points on their centroid: it sees only relative quantities,
  so ``H``, ``R`` and ``B`` are invariant to a global 2-D translation of ``Q`` and the two conjugate momenta
  (the sums of the x and y components of ``P`` over the points) are conserved when unforced and undissipated.
- ``J = [[0, I], [-I, 0]]``; dissipation ``R = [[0, 0], [0, A A^T]]`` and port ``B = [[0], [B_P]]`` act on ``P``
  only, so that ``dQ/dt = dH/dP = G^{-1} P = V``: the Hamiltonian flow of ``Q`` is the encoder's latent velocity
  (the paper's remark after Eq. 5). ``A A^T`` is PSD for any ``A``; squaring entries elementwise would not be.
- With ``payload_affine`` (beyond the paper) the context ends with the payload ratio ``lambda = payload / base
  mass >= 0``, which no network reads: ``G = L_0 L_0^T + lambda L_1 L_1^T + eps I`` and ``R_P = A_0 A_0^T + lambda
  A_1 A_1^T``, i.e. the factors ``[L_0, sqrt(lambda) L_1]`` and ``[A_0, sqrt(lambda) A_1]``, and the dissipation
  and port networks read ``P / (1 + lambda)``. The body's inertia and the rolling resistance (proportional to the
  normal force) scale with the mass in the same way, so a heavier payload than any seen in training changes
  the dynamics through the structure, not through a network evaluated outside its range.

All networks are smooth (tanh) MLPs: the discrete-gradient integrator needs a smooth ``H``. The gradient of
``H`` is computed in closed form through the MLPs (:meth:`TanhMLP.input_vjp`) rather than with
``torch.autograd.grad(create_graph=True)``: same numbers, a fraction of the graph, and training differentiates
through it with ordinary autograd.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import nn
from torch.nn import functional as F

_SOFTPLUS_ONE = math.log(math.e - 1.0)  # softplus(_SOFTPLUS_ONE) = 1: L starts near the identity


def centered(q: torch.Tensor, points: int) -> torch.Tensor:
    """``rho(Q)``: the ``points`` planar points of ``q[..., 2 * points]`` minus their centroid, flattened.

    Centring is an orthogonal projector, hence its own vector-Jacobian product: :func:`centered` also maps a
    gradient with respect to ``rho`` to the gradient with respect to ``q``.
    """
    qp = q.unflatten(-1, (points, 2))
    return (qp - qp.mean(-2, keepdim=True)).flatten(-2)


def translation_momentum(p: torch.Tensor, points: int) -> torch.Tensor:
    """Momenta conjugate to the global translations of Q: ``[..., 2]`` (sum of the x and y components of P)."""
    return p.unflatten(-1, (points, 2)).sum(-2)


class TanhMLP(nn.Module):
    """``Linear -> tanh -> ... -> Linear`` with a closed-form input vector-Jacobian product.

    Args:
        sizes: layer widths, input first, output last.
    """

    def __init__(self, sizes):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_cached(x)[0]

    def forward_cached(self, x: torch.Tensor):
        """Output and the hidden activations that :meth:`input_vjp` needs."""
        acts = []
        h = x
        for lin in self.linears[:-1]:
            h = torch.tanh(lin(h))
            acts.append(h)
        return self.linears[-1](h), acts

    def input_vjp(self, acts, grad_out: torch.Tensor) -> torch.Tensor:
        """``grad_out^T d(output)/d(input)`` given the activations of :meth:`forward_cached`."""
        g = grad_out @ self.linears[-1].weight
        for lin, a in zip(reversed(self.linears[:-1]), reversed(acts)):
            g = (g * (1.0 - a * a)) @ lin.weight
        return g


class EnergyEval(NamedTuple):
    """``H`` and its gradient at a batch of states, plus the Cholesky factor of ``G`` there."""

    H: torch.Tensor  # [B]
    dq: torch.Tensor  # [B, n], dH/dQ (sums to zero over the points: translation invariance)
    dp: torch.Tensor  # [B, n], dH/dP = G^{-1} P = V
    chol: torch.Tensor  # [B, n, n], Cholesky factor of G


class PortHamiltonian(nn.Module):
    """Learned ``G``, ``U``, ``R`` and ``B`` of the port-Hamiltonian transition (see the module docstring)."""

    def __init__(self, cfg):
        super().__init__()
        n, c, hid = cfg.n, cfg.slow_dim + cfg.meta_dim, cfg.structure_hidden
        self.n, self.points, self.control_dim = n, cfg.q_points, cfg.control_dim
        self.net_ctx = c  # the context the networks read; with payload_affine the payload ratio follows it
        self.blocks = 2 if cfg.payload_affine else 1  # factors of G and R: [L_0, sqrt(lambda) L_1], likewise A
        self.rank = (cfg.dissipation_rank or n) * self.blocks  # columns of A
        self.eps = float(cfg.inertia_eps)
        self.depends_on_q = bool(cfg.inertia_depends_on_q)
        tri = n * (n + 1) // 2
        self.inertia_net = TanhMLP([(n if self.depends_on_q else 0) + c, hid, hid, tri * self.blocks])
        self.potential_net = TanhMLP([n + c, hid, hid, 1])
        self.dissipation_net = TanhMLP([2 * n + c, hid, hid, n * self.rank])
        self.port_net = TanhMLP([2 * n + c, hid, hid, n * self.control_dim])
        ti, tj = torch.tril_indices(n, n)
        self.register_buffer("_ti", ti, persistent=False)
        self.register_buffer("_tj", tj, persistent=False)
        self.register_buffer("_diag", ti == tj, persistent=False)

    # -- context -------------------------------------------------------------------------------------------
    def split_context(self, ctx: torch.Tensor):
        """``(network context [B, c], payload ratio lambda [B, 1] or None)`` of a structure context."""
        if self.blocks == 1:
            return ctx, None
        return ctx[..., : self.net_ctx], ctx[..., self.net_ctx :]

    # -- inertia ---------------------------------------------------------------------------------------------
    def _inertia_input(self, rho, ctx):
        return torch.cat([rho, ctx], -1) if self.depends_on_q else ctx

    def _factor(self, raw: torch.Tensor) -> torch.Tensor:
        """Lower-triangular ``L [B, n, n]`` from the ``n(n+1)/2`` raw outputs; diagonal ``softplus(raw + s)``."""
        vals = torch.where(self._diag, F.softplus(raw + _SOFTPLUS_ONE), raw)
        L = raw.new_zeros(*raw.shape[:-1], self.n, self.n)
        L[..., self._ti, self._tj] = vals
        return L

    @staticmethod
    def _scale_payload_block(factor: torch.Tensor, load: torch.Tensor) -> torch.Tensor:
        """``[F_0, sqrt(lambda) F_1]`` of a factor ``[F_0, F_1]`` (columns split in two): ``F F^T`` becomes
        ``F_0 F_0^T + lambda F_1 F_1^T``."""
        f0, f1 = factor.chunk(2, -1)
        return torch.cat([f0, load.sqrt().unsqueeze(-1) * f1], -1)

    def _inertia_factor(self, raw: torch.Tensor, load) -> torch.Tensor:
        """``L [B, n, n]``, or with the payload ratio ``[L_0, sqrt(lambda) L_1] [B, n, 2n]``: ``G = L L^T + eps I``."""
        if load is None:
            return self._factor(raw)
        return self._scale_payload_block(torch.cat([self._factor(r) for r in raw.chunk(2, -1)], -1), load)

    def inertia(self, q: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """``G = L L^T + eps I``: ``[B, n, n]``, symmetric positive definite."""
        net_ctx, load = self.split_context(ctx)
        L = self._inertia_factor(self.inertia_net(self._inertia_input(centered(q, self.points), net_ctx)), load)
        return L @ L.mT + self.eps * torch.eye(self.n, dtype=q.dtype, device=q.device)

    def momentum(self, q: torch.Tensor, v: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """``P = G V`` (Eq. 2)."""
        return (self.inertia(q, ctx) @ v.unsqueeze(-1)).squeeze(-1)

    # -- stored energy ---------------------------------------------------------------------------------------
    def energy(self, q: torch.Tensor, p: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """``H(Q, P; M, mu_r)`` [B] (Eq. 3)."""
        return self._energy(q, p, ctx, with_grad=False).H

    def potential(self, q: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        """``U(rho(Q), M, mu_r) >= 0`` [B]."""
        raw = self.potential_net(torch.cat([centered(q, self.points), self.split_context(ctx)[0]], -1))
        return F.softplus(raw)[..., 0]

    def energy_and_grad(self, q: torch.Tensor, p: torch.Tensor, ctx: torch.Tensor) -> EnergyEval:
        """``H`` and its exact gradient, in closed form (differentiable by autograd)."""
        return self._energy(q, p, ctx, with_grad=True)

    def _energy(self, q, p, ctx, with_grad: bool) -> EnergyEval:
        rho = centered(q, self.points)
        ctx, load = self.split_context(ctx)
        # kinetic 1/2 p^T G^{-1} p
        raw_l, acts_l = self.inertia_net.forward_cached(self._inertia_input(rho, ctx))
        L = self._inertia_factor(raw_l, load)
        chol = torch.linalg.cholesky(L @ L.mT + self.eps * torch.eye(self.n, dtype=q.dtype, device=q.device))
        # K = 1/2 |C^{-1} p|^2 with G = C C^T: a sum of squares, more accurate in float32 than 1/2 p^T G^{-1} p
        y = torch.linalg.solve_triangular(chol, p.unsqueeze(-1), upper=False)
        v = torch.linalg.solve_triangular(chol.mT, y, upper=True).squeeze(-1)
        kinetic = 0.5 * y.squeeze(-1).square().sum(-1)
        # potential
        x_u = torch.cat([rho, ctx], -1)
        raw_u, acts_u = self.potential_net.forward_cached(x_u)
        H = kinetic + F.softplus(raw_u)[..., 0]
        if not with_grad:
            return EnergyEval(H, None, v, chol)
        g_rho = self.potential_net.input_vjp(acts_u, torch.sigmoid(raw_u))[..., : self.n]
        if self.depends_on_q:
            # dK/dL_ij = -v_i (L^T v)_j on the lower triangle (from dG = dL L^T + L dL^T); for the block
            # sqrt(lambda) L_1 of the factor, the chain rule adds a factor sqrt(lambda)
            w = (L * v.unsqueeze(-1)).sum(-2)
            d_full = -(v.unsqueeze(-1) * w.unsqueeze(-2))  # [B, n, blocks * n]
            d_raws = []
            for b, (d_b, raw_b) in enumerate(zip(d_full.split(self.n, -1), raw_l.chunk(self.blocks, -1))):
                d_l = d_b[..., self._ti, self._tj]
                if b == 1:
                    d_l = d_l * load.sqrt()
                d_raws.append(torch.where(self._diag, d_l * torch.sigmoid(raw_b + _SOFTPLUS_ONE), d_l))
            d_raw = torch.cat(d_raws, -1)
            g_rho = g_rho + self.inertia_net.input_vjp(acts_l, d_raw)[..., : self.n]
        return EnergyEval(H, centered(g_rho, self.points), v, chol)

    # -- dissipation and control port ----------------------------------------------------------------------
    def dissipation_port(self, q: torch.Tensor, p: torch.Tensor, ctx: torch.Tensor):
        """``A [B, n, r]`` with ``R_P = A A^T`` and the port ``B_P [B, n, m]`` at the state ``(q, p)``."""
        ctx, load = self.split_context(ctx)
        if load is not None:
            p = p / (1.0 + load)
        x = torch.cat([centered(q, self.points), p, ctx], -1)
        A = self.dissipation_net(x).unflatten(-1, (self.n, self.rank))
        if load is not None:
            A = self._scale_payload_block(A, load)
        Bp = self.port_net(x).unflatten(-1, (self.n, self.control_dim))
        return A, Bp

    def dissipation(self, q, p, ctx) -> torch.Tensor:
        """The full ``R(Z) [B, 2n, 2n]`` (zero outside the P block); for inspection and tests."""
        A, _ = self.dissipation_port(q, p, ctx)
        R = q.new_zeros(q.shape[0], 2 * self.n, 2 * self.n)
        R[:, self.n :, self.n :] = A @ A.mT
        return R


class ControlEncoder(nn.Module):
    """``u_k = E_u(a_k, a_{k-1} .. a_{k-D}, o, mu_r[, M])``: latent control input from the command, the ``D``
    commands before it (``ELWMConfig.command_history``), the observation, the meta-information and, with
    ``ELWMConfig.port_sees_m``, the slow context ``M`` (constant over a rollout, so ``u`` stays an input of the
    port-Hamiltonian system, never a function of its state).

    The observation is the proprioceptive vector at the current time ``t`` (sensor readings after ``t`` are not
    available when planning), held over the rollout; the earlier commands *are* known at every step of a rollout
    (executed ones before ``t``, planned ones after), so the port can represent an actuation delay of up to
    ``D`` steps. All inputs are normalised by the caller.
    """

    def __init__(self, cfg):
        super().__init__()
        self.command_history = cfg.command_history
        self.sees_m = cfg.port_sees_m
        d_in = (1 + cfg.command_history) * cfg.action_dim + cfg.proprio_dim + cfg.meta_dim
        d_in += cfg.slow_dim if cfg.port_sees_m else 0
        self.net = TanhMLP([d_in, cfg.control_hidden, cfg.control_dim])

    def forward(self, actions, past_actions, obs, meta, slow=None) -> torch.Tensor:
        """actions ``[N, K, a]``, the ``D`` commands before the first one ``past_actions [N, D, a]`` (oldest
        first), obs ``[N, o]``, meta ``[N, mu]``, ``slow`` = ``M [N, m]`` (read only with ``port_sees_m``)
        -> ``u [N, K, m]``."""
        k, d = actions.shape[1], self.command_history
        seq = torch.cat([past_actions[:, -d:], actions], 1)  # [N, D + K, a]
        window = seq.unfold(1, d + 1, 1)[:, :k]  # [N, K, a, D + 1]: a_{k-D} .. a_k
        cmds = window.flip(-1).transpose(-1, -2).flatten(-2)  # a_k, a_{k-1}, .., a_{k-D}
        ctx = torch.cat([obs, meta, slow] if self.sees_m else [obs, meta], -1).unsqueeze(1).expand(-1, k, -1)
        return self.net(torch.cat([cmds, ctx], -1))
