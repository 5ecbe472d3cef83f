"""SIGReg: near zero on isotropic Gaussian embeddings, large on collapsed or anisotropic ones."""

import torch

from pcntf_warp._src.wm.sigreg import epps_pulley, sigreg


def gen(seed):
    return torch.Generator().manual_seed(seed)


def test_sigreg_is_small_on_gaussian_samples_and_large_on_collapsed_ones():
    x = torch.randn(512, 24, generator=gen(0))
    gauss = sigreg(x, slices=256, generator=gen(1))
    collapsed = sigreg(torch.zeros(512, 24), slices=256, generator=gen(1))
    low_rank = sigreg(torch.randn(512, 2, generator=gen(2)) @ torch.randn(2, 24, generator=gen(3)), generator=gen(1))
    shrunk = sigreg(0.1 * x, slices=256, generator=gen(1))
    assert 0.5 < gauss < 1.6  # E[T] ~ 1.05 under the null
    assert abs(collapsed - 0.402 * 512) < 1.0  # N * int (1 - phi)^2 w
    assert shrunk > 50.0 and low_rank > 5.0
    assert collapsed > 100 * gauss


def test_epps_pulley_scales_with_the_sample_size_only_under_the_alternative():
    g = gen(4)
    null = [epps_pulley(torch.randn(n, 64, generator=g)).mean().item() for n in (128, 1024)]
    alt = [epps_pulley(torch.zeros(n, 1)).item() for n in (128, 1024)]
    assert abs(null[1] - null[0]) < 0.3  # O(1) under the null, whatever N
    assert abs(alt[1] / alt[0] - 8.0) < 1e-3  # exactly linear in N for a fixed non-Gaussian distribution


def test_sigreg_is_reproducible_with_a_generator_and_differentiable():
    x = torch.randn(64, 8, generator=gen(5), requires_grad=True)
    a = sigreg(x, slices=32, generator=gen(6))
    b = sigreg(x, slices=32, generator=gen(6))
    assert a.item() == b.item()
    a.backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().max() > 0


def test_sigreg_averages_over_leading_dimensions():
    x = torch.randn(3, 128, 8, generator=gen(7))
    whole = sigreg(x, slices=16, generator=gen(8))
    parts = [sigreg(x[i], slices=16, generator=gen(8)) for i in range(3)]
    assert torch.isclose(whole, torch.stack(parts).mean(), rtol=1e-5)
