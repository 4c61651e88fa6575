"""The consistency terms (SPEC §3: L_HL in the paper's literal form, L_MF, L_FR) and metrics (SPEC §6) against values worked out by hand."""

import math

import pytest
import torch
from torch.autograd import gradcheck

from pipelines.losses import (band_energy, fft_split, frequency_loss, frequency_masks, haze_line_loss_paper,
                              microflake_consistency)
from pipelines.losses.frequency import radial_frequency
from pipelines.metrics import backproject, color_variance, delta_psnr, depth_variance
from pipelines.model.medium import sggx_phase

F64 = torch.float64


def _random_tracks(gen: torch.Generator, anchors: int, views: int, min_len: int = 1) -> torch.Tensor:  # [A, V]
    """Each anchor seen in a random number (min_len..V) of randomly chosen views."""
    lengths = torch.randint(min_len, views + 1, (anchors,), generator=gen)
    order = torch.rand(anchors, views, generator=gen).argsort(dim=1)
    return order < lengths[:, None]


def _garbage(values: torch.Tensor, valid: torch.Tensor, scale: float = 1e6) -> torch.Tensor:
    """values with every invalid (anchor, view) entry replaced by large finite junk."""
    junk = scale * (torch.rand(values.shape, dtype=values.dtype) - 0.5)
    return torch.where(valid[..., None], values, junk)


# ---------------------------------------------------------------------------------------------- haze lines


def _haze_scene(seed: int = 0, anchors: int = 30, views: int = 6):
    """Observations exactly on their haze lines, I = τ J + (1 − τ) A_v, one J per anchor, A per view."""
    gen = torch.Generator().manual_seed(seed)
    valid = _random_tracks(gen, anchors, views)
    clean_colour = torch.rand(anchors, 1, 3, generator=gen, dtype=F64)
    transmission = 0.1 + 0.9 * torch.rand(anchors, views, 3, generator=gen, dtype=F64)
    airlight = torch.rand(1, views, 3, generator=gen, dtype=F64)
    backscatter = (1 - transmission) * airlight
    observed = transmission * clean_colour + backscatter
    # per-view clean renders that differ but average (over each anchor's valid views) to J
    noise = 0.1 * torch.randn(anchors, views, 3, generator=gen, dtype=F64) * valid[..., None]
    noise = noise - noise.sum(dim=1, keepdim=True) / valid.sum(dim=1)[:, None, None]
    clean = (clean_colour + noise).expand(anchors, views, 3).clone()
    return observed, clean, transmission, backscatter, valid, airlight


def _haze_reference(observed, clean, transmission, backscatter, valid) -> float:
    """The paper's L_HL by explicit loops over anchors and views."""
    per_anchor = []
    for a in range(valid.shape[0]):
        views = [v for v in range(valid.shape[1]) if valid[a, v]]
        if not views:
            continue
        shared = sum(clean[a, v] for v in views) / len(views)
        per_anchor.append(sum(float(((observed[a, v] - transmission[a, v] * shared - backscatter[a, v]) ** 2).sum())
                              for v in views) / len(views))
    return sum(per_anchor) / len(per_anchor)


def test_haze_lines_zero_on_haze_lines_and_offset_gives_its_norm():
    observed, clean, transmission, backscatter, valid, _ = _haze_scene()
    loss = haze_line_loss_paper(observed, clean, transmission, backscatter, valid)
    assert abs(float(loss)) < 1e-12
    offset = torch.tensor([0.03, -0.02, 0.05], dtype=F64)
    shifted = haze_line_loss_paper(observed + offset, clean, transmission, backscatter, valid)
    # clean averages to J in every anchor, so every residual is exactly δ
    assert float(shifted) == pytest.approx(0.03**2 + 0.02**2 + 0.05**2, abs=1e-14)


def test_haze_lines_fog_form_matches_spec_loop():
    observed, clean, transmission, backscatter, valid, airlight = _haze_scene(seed=1)
    gen = torch.Generator().manual_seed(5)
    observed = observed + 0.05 * torch.randn(observed.shape, generator=gen, dtype=F64)
    got = float(haze_line_loss_paper(observed, clean, transmission, backscatter, valid))
    # SPEC's own form I − A − α (J − A) with S = (1 − α) A is the same residual
    spec_residual_sum, used = 0.0, 0
    for a in range(valid.shape[0]):
        views = valid[a].nonzero().flatten().tolist()
        shared = clean[a, views].mean(dim=0)
        r = [observed[a, v] - airlight[0, v] - transmission[a, v] * (shared - airlight[0, v]) for v in views]
        spec_residual_sum += sum(float((x * x).sum()) for x in r) / len(views)
        used += 1
    assert got == pytest.approx(spec_residual_sum / used, rel=1e-12)
    assert got == pytest.approx(_haze_reference(observed, clean, transmission, backscatter, valid), rel=1e-12)
    assert got > 1e-4


def test_haze_lines_hand_computed():
    # one anchor, two views: J = mean((.2,.4,.6), (.4,.6,.8)) = (.3,.5,.7)
    clean = torch.tensor([[[0.2, 0.4, 0.6], [0.4, 0.6, 0.8]]], dtype=F64)
    transmission = torch.tensor([[[0.5] * 3, [0.8] * 3]], dtype=F64)
    backscatter = torch.tensor([[[0.1, 0.1, 0.1], [0.0, 0.1, 0.2]]], dtype=F64)
    observed = torch.tensor([[[0.3, 0.4, 0.5], [0.3, 0.5, 0.8]]], dtype=F64)
    valid = torch.ones(1, 2, dtype=torch.bool)
    # r1 = (.3,.4,.5) − .5 (.3,.5,.7) − .1 = (.05,.05,.05) -> .0075; r2 = (.06, 0, .04) -> .0052
    loss = haze_line_loss_paper(observed, clean, transmission, backscatter, valid)
    assert float(loss) == pytest.approx((0.0075 + 0.0052) / 2, abs=1e-15)
    # add an anchor seen once (residual (.1, 0, 0) -> .01) and one seen nowhere (not counted)
    clean2 = torch.cat([clean, torch.tensor([[[0.5] * 3, [9.0] * 3]], dtype=F64),
                        torch.full((1, 2, 3), 7.0, dtype=F64)])
    trans2 = torch.cat([transmission, torch.ones(1, 2, 3, dtype=F64), torch.ones(1, 2, 3, dtype=F64)])
    back2 = torch.cat([backscatter, torch.zeros(1, 2, 3, dtype=F64), torch.ones(1, 2, 3, dtype=F64)])
    obs2 = torch.cat([observed, torch.tensor([[[0.6, 0.5, 0.5], [-4.0] * 3]], dtype=F64),
                      torch.full((1, 2, 3), 3.0, dtype=F64)])
    valid2 = torch.tensor([[True, True], [True, False], [False, False]])
    loss2 = haze_line_loss_paper(obs2, clean2, trans2, back2, valid2)
    assert float(loss2) == pytest.approx(((0.0075 + 0.0052) / 2 + 0.01) / 2, abs=1e-15)


def test_haze_lines_ignore_garbage_in_invalid_entries():
    observed, clean, transmission, backscatter, valid, _ = _haze_scene(seed=2)
    observed = observed + 0.02
    inputs = [observed, clean, transmission, backscatter]
    clean_inputs = [t.clone().requires_grad_(True) for t in inputs]
    junk_inputs = [_garbage(t, valid).requires_grad_(True) for t in inputs]
    loss = haze_line_loss_paper(*clean_inputs, valid)
    junk_loss = haze_line_loss_paper(*junk_inputs, valid)
    assert float(junk_loss.detach()) == pytest.approx(float(loss.detach()), rel=1e-13)
    assert float(loss.detach()) > 1e-4
    loss.backward()
    junk_loss.backward()
    for a, b in zip(clean_inputs, junk_inputs):
        torch.testing.assert_close(b.grad, a.grad, rtol=1e-12, atol=1e-15)
        assert float(b.grad[~valid].abs().max()) == 0.0
    assert float(junk_inputs[1].grad[valid].abs().sum()) > 0  # every clean entry gets a gradient through J


def test_haze_lines_gradcheck():
    gen = torch.Generator().manual_seed(3)
    anchors, views = 4, 3
    valid = _random_tracks(gen, anchors, views)
    valid[-1] = False  # an anchor without views
    observed = torch.rand(anchors, views, 3, generator=gen, dtype=F64)
    clean = torch.rand(anchors, views, 3, generator=gen, dtype=F64, requires_grad=True)
    transmission = torch.rand(anchors, views, 3, generator=gen, dtype=F64, requires_grad=True)
    backscatter = torch.rand(anchors, views, 3, generator=gen, dtype=F64, requires_grad=True)
    assert gradcheck(lambda c, t, b: haze_line_loss_paper(observed, c, t, b, valid),
                     (clean, transmission, backscatter), eps=1e-6, atol=1e-8)


def test_haze_lines_without_anchor_is_connected_zero_and_rejects_bad_shapes():
    clean = torch.rand(3, 2, 3, requires_grad=True)
    valid = torch.zeros(3, 2, dtype=torch.bool)
    loss = haze_line_loss_paper(torch.rand(3, 2, 3), clean, torch.rand(3, 2, 3), torch.rand(3, 2, 3), valid)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert clean.grad is not None and float(clean.grad.abs().sum()) == 0.0
    with pytest.raises(ValueError):
        haze_line_loss_paper(torch.rand(3, 2, 3), clean, torch.rand(3, 2, 3), torch.rand(3, 3, 3), valid)
    with pytest.raises(ValueError):
        haze_line_loss_paper(torch.rand(3, 2, 3), clean, torch.rand(3, 2, 3), torch.rand(3, 2, 3), valid.float())


# ---------------------------------------------------------------------------------------------- microflakes


def _unit(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True)


def _microflake_radiance(log_scales, quats, seed: int, points: int, views: int):
    """ρ (L_amb + E f_p(ω_l → ω_o,v)) for random view directions, and f_p itself."""
    gen = torch.Generator().manual_seed(seed)
    omega_out = _unit(torch.randn(points, views, 3, generator=gen, dtype=F64))
    omega_light = _unit(torch.tensor([0.3, -0.5, 0.8], dtype=F64))
    phase = sggx_phase(log_scales.repeat_interleave(views, 0), quats.repeat_interleave(views, 0), omega_light,
                       omega_out.reshape(-1, 3)).reshape(points, views)
    albedo = torch.rand(points, 1, 3, generator=gen, dtype=F64)
    ambient = torch.tensor([0.2, 0.3, 0.4], dtype=F64)
    sun = torch.tensor([2.0, 1.5, 1.0], dtype=F64)
    return albedo * (ambient + sun * phase[..., None]), phase


def test_microflake_isotropic_sggx_is_view_consistent():
    points, views = 12, 5
    log_scales = torch.zeros(points, 3, dtype=F64)
    quats = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=F64).expand(points, 4)
    radiance, phase = _microflake_radiance(log_scales, quats, seed=0, points=points, views=views)
    torch.testing.assert_close(phase, torch.full_like(phase, 1 / (4 * math.pi)), rtol=1e-12, atol=0)
    valid = _random_tracks(torch.Generator().manual_seed(1), points, views, min_len=2)
    assert abs(float(microflake_consistency(radiance, valid))) < 1e-12


def test_microflake_anisotropic_sggx_is_view_dependent():
    points, views = 12, 5
    gen = torch.Generator().manual_seed(2)
    log_scales = torch.log(torch.tensor([[0.05, 1.0, 2.0]], dtype=F64)).expand(points, 3)
    quats = _unit(torch.randn(points, 4, generator=gen, dtype=F64))
    radiance, phase = _microflake_radiance(log_scales, quats, seed=3, points=points, views=views)
    valid = torch.ones(points, views, dtype=torch.bool)
    loss = float(microflake_consistency(radiance, valid))
    assert float(phase.std()) > 0.01  # a flattened SGGX scatters very differently toward different cameras
    reference = float(((radiance - radiance.mean(dim=1, keepdim=True)) ** 2).sum(dim=2).mean())
    assert loss == pytest.approx(reference, rel=1e-12)
    assert loss > 1e-4


def test_microflake_hand_computed_and_single_views_ignored():
    radiance = torch.tensor([
        [[1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [5.0, 5.0, 5.0]],  # 2 valid: mean (.5,0,1), ‖dev‖² 1.25 each
        [[0.0, 1.0, 1.0], [0.3, 1.0, 1.0], [0.6, 1.0, 1.0]],  # 3 valid, R spread 0, .3, .6 -> .09, 0, .09
        [[9.0, 9.0, 9.0], [1.0, 2.0, 3.0], [4.0, 4.0, 4.0]],  # 1 valid: no spread to measure, excluded
    ], dtype=F64)
    valid = torch.tensor([[True, True, False], [True, True, True], [False, True, False]])
    assert float(microflake_consistency(radiance[:1], valid[:1])) == pytest.approx(1.25, abs=1e-15)
    assert float(microflake_consistency(radiance, valid)) == pytest.approx((1.25 + 0.06) / 2, abs=1e-15)
    lonely = microflake_consistency(radiance[2:].requires_grad_(True), valid[2:])
    assert float(lonely.detach()) == 0.0
    lonely.backward()  # connected even with no qualifying point


def test_microflake_gradcheck_and_garbage():
    gen = torch.Generator().manual_seed(4)
    valid = _random_tracks(gen, 5, 4)
    radiance = torch.rand(5, 4, 3, generator=gen, dtype=F64, requires_grad=True)
    assert gradcheck(lambda r: microflake_consistency(r, valid), (radiance,), eps=1e-6, atol=1e-8)
    junk = _garbage(radiance.detach(), valid).requires_grad_(True)
    assert float(microflake_consistency(junk, valid).detach()) == pytest.approx(
        float(microflake_consistency(radiance, valid).detach()), rel=1e-13)
    microflake_consistency(junk, valid).backward()
    assert float(junk.grad[~valid].abs().max()) == 0.0
    with pytest.raises(ValueError):
        microflake_consistency(torch.rand(5, 4, 2), valid)


# ---------------------------------------------------------------------------------------------- frequency


def _cosine_image(height, width, cycles_y, cycles_x, amplitudes, offsets=(0.0, 0.0, 0.0)):
    """offset_c + a_c cos(2π (cy·y/H + cx·x/W) + φ_c): a whole number of periods, one FFT bin pair."""
    y = torch.arange(height, dtype=F64)[:, None, None]
    x = torch.arange(width, dtype=F64)[None, :, None]
    phases = torch.tensor([0.0, 0.7, -1.9], dtype=F64)
    wave = torch.tensor(amplitudes, dtype=F64) * torch.cos(2 * math.pi * (cycles_y * y / height + cycles_x * x / width)
                                                           + phases)
    return torch.tensor(offsets, dtype=F64) + wave, wave


def _naive_masks(height, width, cutoff):
    radius = torch.sqrt(torch.fft.fftfreq(height, dtype=F64)[:, None] ** 2
                        + torch.fft.fftfreq(width, dtype=F64)[None, :] ** 2)
    low = (radius > 0) & (radius <= cutoff)
    high = (radius > 0) & ~low
    return low, high


def _naive_frequency_loss(surface, medium, cutoff):
    low, high = _naive_masks(surface.shape[0], surface.shape[1], cutoff)
    fs = torch.fft.fft2(surface, dim=(0, 1), norm="ortho")
    fm = torch.fft.fft2(medium, dim=(0, 1), norm="ortho")
    return (fs * low[..., None]).abs().pow(2).mean() + (fm * high[..., None]).abs().pow(2).mean()


def test_low_frequency_cosine_has_no_high_band():
    # (1/40, 1/50) cycles per pixel: r = 0.032 < 0.05
    image, wave = _cosine_image(40, 50, 1, 1, amplitudes=(0.3, 0.2, 0.1), offsets=(0.5, 0.4, 0.6))
    low_energy, high_energy = band_energy(image)
    assert abs(float(high_energy)) < 1e-10
    # a cosine of amplitude a carries H·W·a²/2 of non-DC energy; means over H·W·C bins
    assert float(low_energy) == pytest.approx((0.3**2 + 0.2**2 + 0.1**2) / 2 / 3, rel=1e-12)
    low, high = fft_split(image)
    torch.testing.assert_close(low, wave, rtol=0, atol=1e-10)
    assert float(high.abs().max()) < 1e-10


def test_high_frequency_cosine_has_no_low_band():
    image, wave = _cosine_image(30, 50, 0, 10, amplitudes=(0.3, 0.2, 0.1))  # r = 10/50 = 0.2
    low_energy, high_energy = band_energy(image)
    assert abs(float(low_energy)) < 1e-10
    assert float(high_energy) == pytest.approx((0.3**2 + 0.2**2 + 0.1**2) / 2 / 3, rel=1e-12)
    low, high = fft_split(image)
    torch.testing.assert_close(high, wave, rtol=0, atol=1e-10)
    assert float(low.abs().max()) < 1e-10
    # Nyquist in both axes (even sizes): cos(π (x + y) + φ) = cos φ · (−1)^(x+y), a checkerboard, all high band
    checker, _ = _cosine_image(8, 6, 4, 3, amplitudes=(1.0, 1.0, 1.0))
    checker_low, checker_high = band_energy(checker)
    assert abs(float(checker_low)) < 1e-12
    assert float(checker_high) == pytest.approx((1 + math.cos(0.7) ** 2 + math.cos(1.9) ** 2) / 3, rel=1e-12)


@pytest.mark.parametrize("shape", [(16, 20, 3), (15, 21, 3), (9, 8, 1), (1, 7, 2)])
def test_parseval_and_split_reconstruct_the_image(shape):
    gen = torch.Generator().manual_seed(sum(shape))
    image = torch.rand(shape, generator=gen, dtype=F64)
    low_energy, high_energy = band_energy(image, cutoff=0.1)
    channel_mean = image.mean(dim=(0, 1))
    # |F_c(0, 0)|² = H·W·mean_c², averaged over the H·W·C bins
    dc_energy = (channel_mean ** 2).mean()
    assert float(low_energy + high_energy + dc_energy) == pytest.approx(float((image ** 2).mean()), rel=1e-12)
    low, high = fft_split(image, cutoff=0.1)
    torch.testing.assert_close(low + high + channel_mean, image, rtol=0, atol=1e-10)
    low_mask, high_mask = _naive_masks(shape[0], shape[1], 0.1)
    spectrum = torch.fft.fft2(image, dim=(0, 1), norm="ortho")
    naive_low = torch.fft.ifft2(spectrum * low_mask[..., None], dim=(0, 1), norm="ortho").real
    torch.testing.assert_close(low, naive_low, rtol=0, atol=1e-12)


@pytest.mark.parametrize("shape", [(8, 8), (9, 7), (10, 7), (7, 10), (1, 6), (5, 1), (12, 2)])
@pytest.mark.parametrize("cutoff", [0.05, 0.2, 0.5, 0.8])
def test_rfft_path_equals_full_fft_definition(shape, cutoff):
    gen = torch.Generator().manual_seed(shape[0] * 31 + shape[1])
    surface = torch.rand(*shape, 3, generator=gen, dtype=F64)
    medium = torch.rand(*shape, 3, generator=gen, dtype=F64)
    expected = _naive_frequency_loss(surface, medium, cutoff)
    torch.testing.assert_close(frequency_loss(surface, medium, cutoff), expected, rtol=1e-12, atol=1e-15)
    low_mask, high_mask = _naive_masks(*shape, cutoff)
    spectrum = torch.fft.fft2(surface, dim=(0, 1), norm="ortho")
    low_energy, high_energy = band_energy(surface, cutoff)
    assert float(low_energy) == pytest.approx(float((spectrum * low_mask[..., None]).abs().pow(2).mean()), rel=1e-12,
                                              abs=1e-15)
    assert float(high_energy) == pytest.approx(float((spectrum * high_mask[..., None]).abs().pow(2).mean()),
                                               rel=1e-12)
    got32 = frequency_loss(surface.float(), medium.float(), cutoff)
    assert got32.dtype == torch.float32
    assert float(got32) == pytest.approx(float(expected), rel=1e-5)


@pytest.mark.parametrize("shape, dtype", [((148, 197), torch.float32), ((120, 160), F64), ((37, 53), F64)])
def test_frequency_loss_from_the_low_band_equals_the_fft_form_in_value_and_gradient(shape, dtype):
    """L_FR from the low band's few DFT coefficients and Parseval against its FFT form (`band_energy`, the
    whole spectrum), on a photo-sized prime width and smaller images: values and gradients."""
    gen = torch.Generator().manual_seed(shape[1])
    smooth = torch.nn.functional.interpolate(torch.rand(1, 3, 8, 8, generator=gen, dtype=F64), size=shape,
                                             mode="bilinear", align_corners=False)[0].permute(1, 2, 0)
    surface = (0.6 * smooth + 0.1 * torch.rand(*shape, 3, generator=gen, dtype=F64)).to(dtype).requires_grad_()
    medium = (0.3 * smooth + 0.02 * torch.rand(*shape, 3, generator=gen, dtype=F64)).to(dtype).requires_grad_()
    got = frequency_loss(surface, medium)
    assert got.dtype == dtype
    (g_surface, g_medium) = torch.autograd.grad(got, (surface, medium))
    s64, m64 = (t.detach().double().requires_grad_() for t in (surface, medium))
    expected = band_energy(s64)[0] + band_energy(m64)[1]
    (e_surface, e_medium) = torch.autograd.grad(expected, (s64, m64))
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert float(got.detach()) == pytest.approx(float(expected.detach()), rel=tol)
    torch.testing.assert_close(g_surface.double(), e_surface, rtol=tol, atol=tol * float(e_surface.abs().max()))
    torch.testing.assert_close(g_medium.double(), e_medium, rtol=tol, atol=tol * float(e_medium.abs().max()))


def test_masks_exclude_dc_and_are_disjoint():
    low, high = frequency_masks(20, 20, 0.05)
    assert low.shape == (20, 20) and low.dtype == torch.float32
    assert float(low[0, 0]) == 0.0 and float(high[0, 0]) == 0.0
    assert float((low * high).sum()) == 0.0
    dc = torch.zeros(20, 20)
    dc[0, 0] = 1
    torch.testing.assert_close(low + high + dc, torch.ones(20, 20), rtol=0, atol=0)
    # on a 20×20 grid the bins are multiples of 0.05: only (±1, 0) and (0, ±1) lie within r ≤ 0.05
    assert low.nonzero().tolist() == [[0, 1], [0, 19], [1, 0], [19, 0]]
    radius = radial_frequency(4, 5, dtype=F64)
    assert float(radius[0, 0]) == 0.0 and float(radius[0, 1]) == pytest.approx(0.2)
    assert float(radius[3, 0]) == pytest.approx(0.25) and float(radius[2, 2]) == pytest.approx(math.hypot(0.5, 0.4))
    low[:] = 1  # callers get copies: the cached masks stay intact
    assert float(frequency_masks(20, 20, 0.05)[0].sum()) == 4.0
    assert frequency_masks(20, 20, 0.05, dtype=F64)[1].dtype == F64
    with pytest.raises(ValueError):
        frequency_masks(20, 20, -0.1)


def test_frequency_loss_gradcheck_and_masks_cached_under_inference_mode():
    gen = torch.Generator().manual_seed(7)
    surface = torch.rand(6, 7, 3, generator=gen, dtype=F64, requires_grad=True)
    medium = torch.rand(6, 7, 3, generator=gen, dtype=F64, requires_grad=True)
    assert gradcheck(lambda s, m: frequency_loss(s, m, 0.2), (surface, medium), eps=1e-6, atol=1e-8)
    assert gradcheck(lambda s: fft_split(s, 0.2), (surface,), eps=1e-6, atol=1e-8)
    # masks first built under inference_mode (an evaluation pass) must still serve training later
    with torch.inference_mode():
        band_energy(torch.rand(11, 13, 3), 0.15)
    image = torch.rand(11, 13, 3, requires_grad=True)
    frequency_loss(image, image, 0.15).backward()
    assert image.grad is not None and float(image.grad.abs().sum()) > 0
    with pytest.raises(ValueError):
        frequency_loss(torch.rand(6, 7, 3), torch.rand(6, 8, 3))
    with pytest.raises(ValueError):
        band_energy(torch.rand(6, 7))


# ---------------------------------------------------------------------------------------------- metrics


def test_delta_psnr_hand_computed():
    result = delta_psnr([30.0, 31.5, 29.0])
    assert result["delta_psnr"] == pytest.approx(2.5)
    # mean 181/6, deviations −1/6, 8/6, −7/6 -> variance (1 + 64 + 49) / 36 / 3 = 19/18
    assert result["psnr_std"] == pytest.approx(math.sqrt(19 / 18))
    assert delta_psnr([27.0]) == {"delta_psnr": 0.0, "psnr_std": 0.0}
    with pytest.raises(ValueError):
        delta_psnr([])


def test_color_variance_hand_computed():
    samples = torch.zeros(3, 4, 3, dtype=F64)
    valid = torch.zeros(3, 4, dtype=torch.bool)
    samples[0, :3] = torch.tensor([[0.1, 0.5, 0.7], [0.2, 0.5, 0.7], [0.3, 0.5, 0.7]], dtype=F64)
    samples[0, 3] = 100.0  # not an observation
    valid[0, :3] = True
    samples[1, :2] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])  # two views: too few, ignored
    valid[1, :2] = True
    # var(R) over (.1, .2, .3) = (.01 + 0 + .01) / 3, G and B constant -> averaged over RGB
    assert color_variance(samples, valid) == pytest.approx(0.02 / 3 / 3, rel=1e-12)
    samples[2] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    valid[2] = True  # G over (0, 0, 1, 1): variance 1/4
    assert color_variance(samples, valid) == pytest.approx((0.02 / 9 + 0.25 / 3) / 2, rel=1e-12)
    assert color_variance(samples, valid, min_views=2) == pytest.approx((0.02 / 9 + 0.25 + 0.25 / 3) / 3, rel=1e-12)
    assert math.isnan(color_variance(samples, valid & False))
    assert math.isnan(color_variance(samples, valid, min_views=5))


def _random_pose(gen: torch.Generator) -> torch.Tensor:  # [4, 4]
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=F64))
    rotation = q * torch.sign(torch.diagonal(r))
    if torch.det(rotation) < 0:
        rotation[:, 0] = -rotation[:, 0]
    pose = torch.eye(4, dtype=F64)
    pose[:3, :3] = rotation
    pose[:3, 3] = torch.randn(3, generator=gen, dtype=F64)
    return pose


def test_backproject_round_trips_projection():
    gen = torch.Generator().manual_seed(8)
    pose = _random_pose(gen)
    K = torch.tensor([[800.0, 0.0, 320.5], [0.0, 780.0, 240.25], [0.0, 0.0, 1.0]], dtype=F64)
    world = 5 * torch.randn(200, 3, generator=gen, dtype=F64)
    cam = world @ pose[:3, :3].T + pose[:3, 3]
    in_front = cam[:, 2] > 0.5
    world, cam = world[in_front], cam[in_front]
    pixels = torch.stack([800.0 * cam[:, 0] / cam[:, 2] + 320.5, 780.0 * cam[:, 1] / cam[:, 2] + 240.25], dim=1)
    torch.testing.assert_close(backproject(cam[:, 2], pixels, K, pose), world, rtol=0, atol=1e-9)
    torch.testing.assert_close(backproject(cam[:, 2], pixels, K, pose[:3]), world, rtol=0, atol=1e-9)


def test_backproject_hand_computed():
    K = torch.tensor([[2.0, 0.0, 2.0], [0.0, 4.0, 1.5], [0.0, 0.0, 1.0]], dtype=F64)
    pose = torch.eye(4, dtype=F64)
    pose[0, 3] = 1.0  # t = (1, 0, 0): the camera centre is at x = −1
    # pixel (4, 3.5) at z = 2: X = 2 (4 − 2)/2 = 2, Y = 2 (3.5 − 1.5)/4 = 1; the principal point (2, 1.5) is on axis
    pixels = torch.tensor([[4.0, 3.5], [2.0, 1.5]], dtype=F64)
    points = backproject(torch.tensor([2.0, 3.0], dtype=F64), pixels, K, pose)
    torch.testing.assert_close(points, torch.tensor([[1.0, 1.0, 2.0], [-1.0, 0.0, 3.0]], dtype=F64))
    with pytest.raises(ValueError):
        backproject(torch.ones(2), torch.ones(2, 3), K, pose)


def test_depth_variance_hand_computed():
    centroid = torch.tensor([1.0, 2.0, 3.0], dtype=F64)
    offsets = torch.tensor([[0.3, 0.0, 0.0], [-0.3, 0.4, 0.0], [0.0, -0.4, 0.0]], dtype=F64)  # sum 0
    points = torch.zeros(3, 4, 3, dtype=F64)
    valid = torch.zeros(3, 4, dtype=torch.bool)
    points[0, :3] = centroid + offsets
    points[0, 3] = -50.0
    valid[0, :3] = True
    points[1, :2] = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])  # two views: ignored
    valid[1, :2] = True
    # ‖offsets‖² = .09, .25, .16 -> mean 1/6, over scene_scale² = 4
    assert depth_variance(points, valid, scene_scale=2.0) == pytest.approx(1 / 6 / 4, rel=1e-12)
    points[2] = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    valid[2] = True  # four points ±1 from their centroid along z: mean squared distance 1
    assert depth_variance(points, valid, scene_scale=2.0) == pytest.approx((1 / 6 + 1.0) / 2 / 4, rel=1e-12)
    assert math.isnan(depth_variance(points, valid, scene_scale=2.0, min_views=5))
    with pytest.raises(ValueError):
        depth_variance(points, valid, scene_scale=0.0)
