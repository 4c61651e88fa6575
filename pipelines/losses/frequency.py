"""Frequency regularisation (SPEC §3, L_FR): radial low/high masks on the orthonormal 2-D FFT of images.

Images are channels-last [H, W, C]; the FFT runs per channel over the H, W axes. Because images are real,
the work is done on the half spectrum of ``torch.fft.rfft2``: the full spectrum is conjugate-symmetric,
F(−m, −k) = conj F(m, k), and the radial masks are symmetric too, so every half-spectrum column other than
k = 0 (and k = W/2 for even W) stands for two columns of the full one and is counted twice.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

FREQUENCY_CUTOFF = 0.05  # r_c in cycles per pixel (SPEC §3 default)


def radial_frequency(
    height: int, width: int, *, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
) -> Tensor:  # [H, W]
    """r(m, k) = sqrt(f_y(m)² + f_x(k)²) in cycles per pixel, f = torch.fft.fftfreq, laid out like fft2's output."""
    fy = torch.fft.fftfreq(height, dtype=torch.float64)
    fx = torch.fft.fftfreq(width, dtype=torch.float64)
    radius = torch.sqrt(fy[:, None] ** 2 + fx[None, :] ** 2)
    return radius.to(device=device, dtype=dtype)


@functools.lru_cache(maxsize=32)
def _mask_tables(height: int, width: int, cutoff: float, device: torch.device, dtype: torch.dtype) -> dict[str, Tensor]:
    """Full masks [H, W], half-spectrum masks [H, W//2 + 1] and the same weighted by column multiplicity."""
    # a first call under inference_mode must not cache inference tensors: autograd could not save them later
    with torch.inference_mode(False):
        # thresholds in float64 so that a mask does not depend on the dtype it is returned in
        radius = radial_frequency(height, width, dtype=torch.float64)
        dc = radius == 0
        low = (radius <= cutoff) & ~dc
        high = ~low & ~dc
        half = width // 2 + 1
        multiplicity = torch.ones(half, dtype=torch.float64)
        multiplicity[1:(width - 1) // 2 + 1] = 2.0  # columns with a distinct mirror column W − k
        tables = {
            "low": low, "high": high, "low_half": low[:, :half], "high_half": high[:, :half],
            "low_weighted": low[:, :half] * multiplicity, "high_weighted": high[:, :half] * multiplicity,
        }
        return {name: t.to(device=device, dtype=dtype).contiguous() for name, t in tables.items()}


def _tables(height: int, width: int, cutoff: float, device: torch.device | str | None,
            dtype: torch.dtype) -> dict[str, Tensor]:
    if height < 1 or width < 1:
        raise ValueError(f"image size must be positive, got {height}×{width}")
    if not cutoff >= 0:
        raise ValueError(f"cutoff must be a non-negative frequency in cycles per pixel, got {cutoff}")
    return _mask_tables(int(height), int(width), float(cutoff), torch.device(device or "cpu"), dtype)


def frequency_masks(
    height: int, width: int, cutoff: float = FREQUENCY_CUTOFF, *,
    device: torch.device | str | None = None, dtype: torch.dtype = torch.float32,
) -> tuple[Tensor, Tensor]:  # ([H, W] low, [H, W] high)
    """M_low = 1 for 0 < r ≤ r_c, M_high = 1 − M_low, the DC bin (r = 0) in neither: M_low + M_high + δ_DC = 1.

    Laid out like torch.fft.fft2's output; fresh copies, so that callers may modify them.
    """
    tables = _tables(height, width, cutoff, device, dtype)
    return tables["low"].clone(), tables["high"].clone()


def _spectrum(image: Tensor) -> Tensor:  # [H, W, C] -> [C, H, W//2 + 1] complex
    if image.dim() != 3:
        raise ValueError(f"image must be [H, W, C], got {list(image.shape)}")
    if image.is_complex():
        raise ValueError("image must be real")
    if image.dtype in (torch.float16, torch.bfloat16):  # FFTs of these are unsupported or size-restricted
        image = image.float()
    # channels first: transforms over the two innermost axes beat strided ones over H, W of [H, W, C]
    return torch.fft.rfft2(image.permute(2, 0, 1), norm="ortho")


def fft_split(image: Tensor, cutoff: float = FREQUENCY_CUTOFF) -> tuple[Tensor, Tensor]:  # [H, W, C] -> 2 × [H, W, C]
    """Band-limited parts of an image (eq. 8–9's E_low, E_high), per channel:

        E_low = F⁻¹(F(E) ⊙ M_low),   E_high = F⁻¹(F(E) ⊙ M_high),   E = E_low + E_high + mean(E)

    with F the orthonormal 2-D FFT over H, W and mean(E) the per-channel mean (the DC bin).
    """
    spectrum = _spectrum(image)
    h, w, _ = image.shape
    tables = _tables(h, w, cutoff, image.device, spectrum.real.dtype)
    low = torch.fft.irfft2(spectrum * tables["low_half"], s=(h, w), norm="ortho")
    high = torch.fft.irfft2(spectrum * tables["high_half"], s=(h, w), norm="ortho")
    return low.permute(1, 2, 0), high.permute(1, 2, 0)


def _weighted_energy(image: Tensor, cutoff: float, bands: tuple[str, ...]) -> tuple[Tensor, ...]:
    spectrum = _spectrum(image)
    h, w, c = image.shape
    tables = _tables(h, w, cutoff, image.device, spectrum.real.dtype)
    power = (spectrum.real ** 2 + spectrum.imag ** 2).sum(dim=0)  # [H, W//2 + 1], channels summed first
    bins = h * w * c
    return tuple((power * tables[f"{band}_weighted"]).sum() / bins for band in bands)


def band_energy(image: Tensor, cutoff: float = FREQUENCY_CUTOFF) -> tuple[Tensor, Tensor]:  # [H, W, C] -> ([], [])
    """(mean |F(E) ⊙ M_low|², mean |F(E) ⊙ M_high|²), F the orthonormal 2-D FFT per channel, means over all
    H·W·C bins of the full spectrum. By Parseval, low + high + mean |F(E) ⊙ δ_DC|² = mean E².
    """
    low, high = _weighted_energy(image, cutoff, ("low", "high"))
    return low, high


@functools.lru_cache(maxsize=32)
def _low_band_basis(height: int, width: int, cutoff: float, device: torch.device, dtype: torch.dtype
                    ) -> tuple[Tensor, Tensor, Tensor] | None:
    """The DFT factors of the rows and half-spectrum columns that hold every low-band bin: [cos | sin] [W, 2K]
    over the columns k ≤ W/2 with f_x(k) ≤ r_c, [cos; sin] [2M, H] over the rows m with |f_y(m)| ≤ r_c, and
    the low-band weights (mask × column multiplicity) [M, K] there. None where that rectangle is over a
    quarter of the half spectrum (a cutoff that large: the FFT is cheaper)."""
    with torch.inference_mode(False):
        fy = torch.fft.fftfreq(height, dtype=torch.float64)
        fx = torch.fft.rfftfreq(width, dtype=torch.float64)
        rows = torch.nonzero(fy.abs() <= cutoff).flatten()
        cols = torch.nonzero(fx <= cutoff).flatten()
        if len(rows) * len(cols) * 4 > height * (width // 2 + 1):
            return None
        weights = _mask_tables(height, width, cutoff, torch.device("cpu"), torch.float64)["low_weighted"]
        ang_x = 2 * torch.pi * torch.outer(torch.arange(width, dtype=torch.float64), cols.double()) / width
        ang_y = 2 * torch.pi * torch.outer(rows.double(), torch.arange(height, dtype=torch.float64)) / height
        out = (torch.cat([torch.cos(ang_x), torch.sin(ang_x)], 1), torch.cat([torch.cos(ang_y), torch.sin(ang_y)], 0),
               weights[rows][:, cols])
        return tuple(t.to(device=device, dtype=dtype).contiguous() for t in out)


def _low_band_sum(images: Tensor, basis: tuple[Tensor, Tensor, Tensor]) -> Tensor:  # [B, H, W, C] -> [B]
    """Σ over the low-band bins (full spectrum, all channels) of |F|², F the orthonormal 2-D DFT, from the
    few low-band coefficients only: F(m, k) = Σ_y Σ_x e^{−2πi (m y / H + k x / W)} E(y, x) / √(HW), the
    columns first (K ≪ W), then the rows."""
    x_basis, y_basis, weights = basis
    b, h, w, c = images.shape
    k, m = weights.shape[1], weights.shape[0]
    cols = (images.transpose(2, 3).reshape(b * h * c, w) @ x_basis).view(b, h, c, 2 * k)  # Σ_x cos, Σ_x sin
    both = torch.einsum("mh,bhcj->bmcj", y_basis, cols)  # [B, 2M, C, 2K]
    cc, cs = both[:, :m, :, :k], both[:, :m, :, k:]  # Σ cos_y cos_x E, Σ cos_y sin_x E
    sc, ss = both[:, m:, :, :k], both[:, m:, :, k:]
    # e^{−i(θ+φ)} = cos θ cos φ − sin θ sin φ − i (sin θ cos φ + cos θ sin φ); |·|² ignores the sign
    real, imag = cc - ss, sc + cs
    power = (real * real + imag * imag).sum(dim=2)  # [B, M, K]
    return (power * weights).sum(dim=(1, 2)) / (h * w)


def frequency_loss(
    surface: Tensor,  # [H, W, 3] attenuated surface signal Î_surf
    medium: Tensor,  # [H, W, 3] medium signal Î_vol (back-scatter + background)
    cutoff: float = FREQUENCY_CUTOFF,
) -> Tensor:  # []
    """L_FR = mean |F(Î_surf) ⊙ M_low|² + mean |F(Î_vol) ⊙ M_high|²: low frequencies belong to the medium,
    high ones to the surfaces (F orthonormal 2-D FFT per channel, means over all H·W·C bins).

    The low band is a few rows and columns of the spectrum (r_c = 0.05: about 2 % of the bins), so both
    parts are computed from those coefficients alone, by two small DFT products instead of an FFT of the
    whole image (an FFT of a prime width, such as a 197-pixel photo, falls back to Bluestein's algorithm):
    the high band by Parseval, Σ |F ⊙ M_high|² = Σ E² − Σ_c |F_c(0, 0)|² − Σ |F ⊙ M_low|², with
    |F_c(0, 0)|² = (Σ E_c)² / (HW) (these two sums in float64: the high band is their small difference). The
    same value as the FFT form (`band_energy`) to rounding. Cutoffs whose low band is over a quarter of the
    spectrum take the FFT.
    """
    if surface.shape != medium.shape or surface.dim() != 3:
        raise ValueError(f"surface and medium must both be [H, W, C], got {list(surface.shape)} "
                         f"and {list(medium.shape)}")
    h, w, c = surface.shape
    out_dtype = torch.float32 if surface.dtype in (torch.float16, torch.bfloat16) else surface.dtype
    basis = _low_band_basis(int(h), int(w), float(cutoff), surface.device, out_dtype) if cutoff >= 0 else None
    if basis is None:
        return _frequency_loss_fft(surface, medium, cutoff)
    low = _low_band_sum(torch.stack([surface, medium]).to(out_dtype), basis).double()  # [2]
    # the medium's whole energy and its DC bins in float64: the high band is their small difference
    m = medium.double()
    dc = (m.sum(dim=(0, 1)) ** 2).sum() / (h * w)
    high_medium = (m * m).sum() - dc - low[1]
    return ((low[0] + high_medium) / (h * w * c)).to(out_dtype)


def _frequency_loss_fft(surface: Tensor, medium: Tensor, cutoff: float) -> Tensor:
    """L_FR by one rFFT of both images (large cutoffs)."""
    h, w, c = surface.shape
    both = torch.stack([surface, medium]).float() if surface.dtype in (torch.float16, torch.bfloat16) \
        else torch.stack([surface, medium])
    spectrum = torch.fft.rfft2(both.permute(0, 3, 1, 2), norm="ortho")  # [2, C, H, W//2 + 1]
    tables = _tables(h, w, cutoff, surface.device, spectrum.real.dtype)
    power = (spectrum.real ** 2 + spectrum.imag ** 2).sum(dim=1)  # [2, H, W//2 + 1], channels summed
    return ((power[0] * tables["low_weighted"]).sum() + (power[1] * tables["high_weighted"]).sum()) / (h * w * c)
