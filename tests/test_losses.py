"""Photometric losses and PSNR against hand-computed values and scikit-image."""

import math

import numpy as np
import pytest
import torch
from skimage.metrics import structural_similarity

from pipelines.losses import l1, photometric_loss, ssim
from pipelines.metrics import psnr


def test_l1_hand_computed():
    pred = torch.zeros(2, 2, 1)
    target = torch.tensor([[[1.0], [0.5]], [[0.0], [-0.5]]])
    # |0-1| + |0-0.5| + 0 + |0+0.5| = 2.0 over 4 values
    assert float(l1(pred, target)) == pytest.approx(0.5)


@pytest.mark.parametrize("shape", [(48, 64, 3), (23, 31, 1), (11, 11, 3)])
def test_ssim_matches_skimage(shape):
    rng = np.random.default_rng(sum(shape))
    a = rng.random(shape)
    b = np.clip(a + 0.2 * rng.standard_normal(shape), 0, 1)
    ref = structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                data_range=1, channel_axis=-1)
    got = float(ssim(torch.tensor(a, dtype=torch.float32), torch.tensor(b, dtype=torch.float32)))
    assert got == pytest.approx(ref, abs=1e-4)
    got64 = float(ssim(torch.tensor(a), torch.tensor(b)))
    assert got64 == pytest.approx(ref, abs=1e-9)


def test_ssim_identical_is_one_and_rejects_small_images():
    a = torch.rand(16, 16, 3)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError):
        ssim(torch.rand(8, 16, 3), torch.rand(8, 16, 3))


def test_photometric_loss_combines_terms():
    a, b = torch.rand(20, 20, 3), torch.rand(20, 20, 3)
    loss, l1_value, ssim_value = photometric_loss(a, b)
    assert float(loss) == pytest.approx(0.8 * float(l1(a, b)) + 0.2 * (1 - float(ssim(a, b))), rel=1e-6)
    assert float(l1_value) == pytest.approx(float(l1(a, b)))


def test_ssim_gradient_flows():
    a = torch.rand(16, 16, 3, requires_grad=True)
    b = torch.rand(16, 16, 3)
    ssim(a, b).backward()
    assert a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_psnr_hand_computed():
    a = torch.zeros(4, 4, 3)
    b = torch.full((4, 4, 3), 0.1)  # MSE = 0.01 -> 20 dB
    assert psnr(a, b) == pytest.approx(20.0)
    assert psnr(a, a) == math.inf
