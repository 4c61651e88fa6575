"""The medium's warm start from the SfM tracks (`--medium-init tracks`, issue 21): a surface point seen
from several distances changes colour only through the medium, so (σ, A) are fitted to all views at once."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pipelines.model.hybrid import HybridOptions
from pipelines.model.medium_init import _box_means, fit_from_tracks, initial_medium
from pipelines.scene.dataset import load_dataset
from pipelines.synthesize import SynthConfig, run as synth

SIGMAS = np.concatenate([[0.0], np.geomspace(1e-3, 3.0, 120)])


def _observations(sigma: np.ndarray, airlight: np.ndarray, n_tracks: int = 300, views: int = 6, noise: float = 0.0,
                  seed: int = 0):
    rng = np.random.default_rng(seed)
    clean = rng.uniform(0.05, 0.6, (n_tracks, 3))
    track = np.repeat(np.arange(n_tracks), views)
    distance = rng.uniform(2.0, 12.0, len(track))
    t = np.exp(-distance[:, None] * sigma)
    colour = clean[track] * t + airlight * (1 - t) + rng.normal(0, noise, (len(track), 3))
    return distance, colour, track


def test_the_fit_recovers_a_homogeneous_medium():
    sigma, airlight = np.array([0.08, 0.1, 0.12]), np.array([0.7, 0.75, 0.8])
    fit = fit_from_tracks(*_observations(sigma, airlight, noise=0.004), SIGMAS)
    assert fit.sigma == pytest.approx(sigma, rel=0.08)
    assert fit.airlight == pytest.approx(airlight, abs=0.03)
    assert np.all(fit.residual < 0.5 * fit.residual_clear)  # the medium explains the change with distance


def test_the_fit_finds_no_medium_in_clear_air_and_ignores_outliers():
    distance, colour, track = _observations(np.zeros(3), np.zeros(3), noise=0.004)
    fit = fit_from_tracks(distance, colour, track, SIGMAS)
    assert np.all(fit.residual ** 2 > 0.95 * fit.residual_clear ** 2)  # nothing worth a medium
    hazy_d, hazy_c, hazy_t = _observations(np.full(3, 0.1), np.full(3, 0.8), noise=0.002)
    hazy_c[::37] = 1.0  # a few observations of the wrong thing (an occluder, a specular glint)
    fit = fit_from_tracks(hazy_d, hazy_c, hazy_t, SIGMAS)
    assert fit.sigma == pytest.approx(np.full(3, 0.1), rel=0.1) and fit.observations < len(hazy_d)


def test_box_means_average_fractional_windows_exactly():
    rng = np.random.default_rng(1)
    image = rng.uniform(size=(9, 11, 3))
    table = np.zeros((10, 12, 3))
    table[1:, 1:] = image.cumsum(0).cumsum(1)
    # an integer window is the plain mean of its pixels; a window inside one pixel is that pixel
    got = _box_means(table, np.array([5.0, 3.5]), np.array([4.0, 2.5]), np.array([2.0, 0.25]))
    assert got[0] == pytest.approx(image[2:6, 3:7].reshape(-1, 3).mean(0))
    assert got[1] == pytest.approx(image[2, 3])


@pytest.fixture(scope="module")
def homogeneous_fog(tmp_path_factory) -> Path:
    return synth(SynthConfig(out=tmp_path_factory.mktemp("homog") / "scene", preset="fog", views=12,
                             size=(96, 72), density=0.1, height_scale=1e6, sun_scatter=0.0,
                             airlight=(0.8, 0.8, 0.82)))


def test_the_warm_start_matches_a_homogeneous_scene(homogeneous_fog: Path):
    dataset = load_dataset(homogeneous_fog)
    start = initial_medium(dataset, HybridOptions(kind="fog", init="tracks"))
    assert np.asarray(start.sigma) == pytest.approx(np.full(3, 0.1), rel=0.2)
    assert np.asarray(start.airlight) == pytest.approx([0.8, 0.8, 0.82], abs=0.08)
