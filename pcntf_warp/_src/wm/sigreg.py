"""SIGReg (LeJEPA): sliced Epps-Pulley test of embeddings against the isotropic standard Gaussian.

The embeddings ``x [..., N, D]`` are projected on ``slices`` random unit directions drawn fresh at each call;
for each projection the Epps-Pulley statistic

    T = N * int |phi_hat(t) - exp(-t^2 / 2)|^2 exp(-t^2 / 2) dt

compares the empirical characteristic function ``phi_hat(t) = mean_i exp(i t x_i)`` with the Gaussian one, by
the trapezoid rule on ``knots`` points of ``[0, t_max]`` with the weights doubled for the symmetric half
``t < 0`` (``phi_hat(-t)`` is the conjugate of ``phi_hat(t)``). The result is averaged over the slices and over
any leading dimensions.

Scale: under the null (Gaussian samples) ``E[T] = int (1 - exp(-t^2)) exp(-t^2/2) dt ~ 1.05`` whatever ``N``;
for a fixed non-Gaussian distribution ``T`` grows linearly with ``N`` (a collapsed embedding, all samples equal
to zero, gives ``T = N int (1 - exp(-t^2/2))^2 exp(-t^2/2) dt ~ 0.40 N``).
The weight ``lambda_sig`` therefore interacts with the batch size, as in LeJEPA.
"""

from __future__ import annotations

import torch


def epps_pulley_weights(knots: int = 17, t_max: float = 3.0, dtype=torch.float32, device="cpu"):
    """Knots ``t [knots]`` and quadrature weights (trapezoid, doubled, times ``exp(-t^2/2)``)."""
    t = torch.linspace(0.0, t_max, knots, dtype=dtype, device=device)
    dt = t_max / (knots - 1)
    w = torch.full((knots,), 2.0 * dt, dtype=dtype, device=device)
    w[0] = w[-1] = dt
    return t, w * torch.exp(-0.5 * t * t)


def epps_pulley(proj: torch.Tensor, knots: int = 17, t_max: float = 3.0) -> torch.Tensor:
    """Epps-Pulley statistic of each column of ``proj [..., N, S]`` against N(0, 1): ``[..., S]``."""
    n = proj.shape[-2]
    t, w = epps_pulley_weights(knots, t_max, proj.dtype, proj.device)
    xt = proj.unsqueeze(-1) * t  # [..., N, S, T]
    cos_mean = torch.cos(xt).mean(-3)
    sin_mean = torch.sin(xt).mean(-3)
    err = (cos_mean - torch.exp(-0.5 * t * t)).square() + sin_mean.square()
    return n * (err @ w)


def random_directions(dim: int, slices: int, generator: torch.Generator | None = None, dtype=torch.float32,
                      device="cpu") -> torch.Tensor:
    """``[dim, slices]`` unit columns, uniformly distributed on the sphere."""
    d = torch.randn(dim, slices, generator=generator, dtype=dtype, device=device if generator is None else
                    generator.device)
    d = d.to(device)
    return d / d.norm(dim=0, keepdim=True)


def sigreg(x: torch.Tensor, slices: int = 256, knots: int = 17, t_max: float = 3.0,
           generator: torch.Generator | None = None) -> torch.Tensor:
    """SIGReg of embeddings ``x [..., N, D]``: the sliced Epps-Pulley statistic averaged over slices and leading
    dimensions (a scalar). ``generator`` draws the directions (pass one for reproducible values)."""
    dirs = random_directions(x.shape[-1], slices, generator, x.dtype, x.device)
    return epps_pulley(x @ dirs, knots, t_max).mean()
