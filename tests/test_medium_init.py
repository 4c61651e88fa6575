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


def _water_observations(sigma_d, sigma_b, veil, noise=0.003, seed=0, n_tracks=300, views=6):
    rng = np.random.default_rng(seed)
    clean = rng.uniform(0.05, 0.6, (n_tracks, 3))
    track = np.repeat(np.arange(n_tracks), views)
    distance = rng.uniform(2.0, 12.0, len(track))
    colour = (clean[track] * np.exp(-distance[:, None] * sigma_d) + veil * (1 - np.exp(-distance[:, None] * sigma_b))
              + rng.normal(0, noise, (len(track), 3)))
    return distance, colour, track


def test_the_water_fit_recovers_two_extinctions_and_keeps_one_where_one_holds():
    """SeaThru's form fitted to the tracks: β_D, β_B and B∞ per channel; where the data have one extinction
    the fit says so (σ_B = σ_D) rather than trading the veil against a second rate."""
    from pipelines.model.medium_init import fit_water_from_tracks

    sigmas = np.geomspace(1e-3, 3.0, 60)
    beta_d, beta_b, veil = np.array([0.3, 0.12, 0.08]), np.array([0.15, 0.06, 0.04]), np.array([0.05, 0.35, 0.45])
    fit = fit_water_from_tracks(*_water_observations(beta_d, beta_b, veil), sigmas)
    assert fit.sigma_direct == pytest.approx(beta_d, rel=0.15)
    assert fit.sigma_back[1:] == pytest.approx(beta_b[1:], rel=0.3)  # red's veil (0.05) says little of its rate
    assert fit.veil == pytest.approx(veil, abs=0.05)
    one = fit_water_from_tracks(*_water_observations(np.full(3, 0.1), np.full(3, 0.1), np.full(3, 0.7)), sigmas)
    assert np.allclose(one.sigma_back, one.sigma_direct) and one.sigma_direct == pytest.approx(np.full(3, 0.1), rel=0.1)


def test_water_starts_from_the_tracks_with_its_direct_extinction(tmp_path: Path):
    """Water starts from the one-extinction track fit (issue 33): on a synth water scene its σ is SeaThru's
    direct β_D within 20 % and its airlight the veil, where haze-lines' start is about half of β_D (which
    training did not recover: the clean surfaces stayed hazy)."""
    beta_d, beta_b, veil = (0.3, 0.12, 0.08), (0.25, 0.11, 0.07), (0.05, 0.25, 0.2)
    scene = synth(SynthConfig(out=tmp_path / "scene", preset="underwater", views=12, size=(96, 72),
                              beta_d=beta_d, beta_b=beta_b, veil=veil))
    dataset = load_dataset(scene)
    start = initial_medium(dataset, HybridOptions(kind="water", init="tracks"))
    assert np.asarray(start.sigma) == pytest.approx(beta_d, rel=0.2)
    assert start.sigma_back == start.sigma
    assert np.asarray(start.airlight) == pytest.approx(veil, abs=0.03)
    hazelines = initial_medium(dataset, HybridOptions(kind="water", init="hazelines"))
    assert np.all(np.abs(np.log(np.asarray(start.sigma) / beta_d)) <
                  np.abs(np.log(np.asarray(hazelines.sigma) / beta_d))), (start.sigma, hazelines.sigma)


def test_the_dehazed_seed_colours_are_the_clean_colours_of_the_points(homogeneous_fog: Path):
    """Each SfM point's colour taken out of a known homogeneous fog from all its observations: far closer to
    the clean colour than what the photos show of it (the points' own colour, which real SfM gives)."""
    from pipelines.model.medium import MediumInit
    from pipelines.model.medium_init import dehazed_track_colours

    dataset = load_dataset(homogeneous_fog)
    xyz, dehazed = dehazed_track_colours(dataset, MediumInit(airlight=(0.8, 0.8, 0.82), sigma=(0.1, 0.1, 0.1)))
    by_xyz = {tuple(np.round(t.xyz, 9)): t for t in dataset.tracks}
    clean_truth, observed = [], []
    import cv2

    for p in xyz:
        track = by_xyz[tuple(np.round(p, 9))]
        view, pixel = int(track.view_indices[0]), track.pixels[0]
        name = dataset.views[view].name
        clean = cv2.imread(str(homogeneous_fog / "gt" / "clean" / name))[..., ::-1] / 255.0
        clean_truth.append(clean[int(pixel[1]), int(pixel[0])])
        observed.append(track.rgb)
    error_dehazed = np.abs(dehazed - np.array(clean_truth)).mean()
    error_observed = np.abs(np.array(observed) - np.array(clean_truth)).mean()
    assert len(xyz) > 500 and error_dehazed < 0.35 * error_observed, (error_dehazed, error_observed)


def test_up_is_what_level_cameras_agree_on_whatever_their_pitch():
    """The x axes of cameras held level are horizontal: up is their common normal, exactly, where the mean
    image-up tilts with the pitch; a camera that never turns leaves the mean image-up within its plane."""
    from types import SimpleNamespace

    from pipelines.model.medium_init import up_direction
    from pipelines.synth.cameras import arc_cameras

    def dataset_of(cameras):
        views = []
        for c in cameras:
            m = np.eye(4)
            m[:3, :3], m[:3, 3] = c.R, c.t
            views.append(SimpleNamespace(cam_from_world=m))
        return SimpleNamespace(views=views)

    pitched = arc_cameras(12, 64, 48, 60.0, 6.0, 4.0, 100.0, -90.0, 0.4, (0.0, 0.5, 0.3))
    tilt = -np.mean([c.R[1] for c in pitched], axis=0)
    assert np.degrees(np.arccos(tilt[2] / np.linalg.norm(tilt))) > 20  # what the old estimate gave
    assert up_direction(dataset_of(pitched)) == pytest.approx([0.0, 0.0, 1.0], abs=1e-9)
    straight = [pitched[5]] * 4  # one pose: its x axis leaves a plane; the mean image-up within it
    up = up_direction(dataset_of(straight))
    assert abs(up @ pitched[5].R[0]) < 1e-9 and up @ tilt > 0.9 * np.linalg.norm(tilt)


def test_the_two_extinction_fit_reads_a_fog_veils_own_rate():
    """`--veil-ratio learn` (SPEC §1 revised): fog observations whose veil grows twice as fast as the direct
    signal decays give κ = σ_B / σ_D near 2 in the two-extinction fit, one extinction gives 1."""
    from pipelines.model.medium_init import fit_water_from_tracks

    rng = np.random.default_rng(0)
    n_tracks, views = 300, 6
    clean = rng.uniform(0.05, 0.6, (n_tracks, 3))
    track = np.repeat(np.arange(n_tracks), views)
    distance = rng.uniform(2.0, 12.0, len(track))
    sigmas = np.geomspace(1e-3, 3.0, 60)
    for ratio in (2.0, 1.0):
        sigma_d = np.array([0.05, 0.06, 0.08])
        t_d, t_b = np.exp(-distance[:, None] * sigma_d), np.exp(-distance[:, None] * ratio * sigma_d)
        colour = clean[track] * t_d + 0.8 * (1 - t_b) + rng.normal(0, 0.002, (len(track), 3))
        fit = fit_water_from_tracks(distance, colour, track, sigmas)
        assert fit.sigma_back / fit.sigma_direct == pytest.approx(np.full(3, ratio), rel=0.25), ratio


def test_the_veil_ratio_starts_at_one_in_a_one_extinction_fog(homogeneous_fog: Path):
    """synth's fog is Koschmieder's, one extinction for the signal and the veil: the fit says κ = 1 and σ as the
    one-extinction start does; without the option κ is exactly 1 and the start is today's."""
    dataset = load_dataset(homogeneous_fog)
    start = initial_medium(dataset, HybridOptions(kind="fog", init="tracks", veil_ratio="learn"))
    assert start.sigma_back is None  # fog keeps one field; the veil's extinction is κ σ_D
    assert np.asarray(start.veil_ratio) == pytest.approx(np.ones(3), rel=0.15)
    assert np.asarray(start.sigma) == pytest.approx(np.full(3, 0.1), rel=0.2)
    today = initial_medium(dataset, HybridOptions(kind="fog", init="tracks"))
    assert today.veil_ratio == (1.0, 1.0, 1.0)
