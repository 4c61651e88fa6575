"""Per-view RGB gains read off the SfM tracks (`pipelines.model.view_gains`), before training: recovered on
jittered scenes, divided out of the medium's start, and where the colour maps start."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines.model.view_gains import fit_view_gains

SIGMAS = np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 40) / 6.0])


def test_the_gains_and_the_medium_come_back_from_synthetic_observations():
    """I_n = g_v (A + (J_k − A) e^{−σ d_n}) with known gains (σ 0.1 in 0.3, mean 1), some occluded
    observations: the fit returns the gains within 0.5 %."""
    rng = np.random.default_rng(0)
    views, tracks = 8, 400
    gains = np.exp(rng.normal(0, 0.12, (views, 3)))
    gains /= gains.mean(0)
    sigma, airlight = np.array([0.12, 0.1, 0.08]), np.array([0.75, 0.78, 0.82])
    clean = rng.uniform(0.1, 0.9, (tracks, 3))
    rows = [(k, v) for k in range(tracks) for v in rng.choice(views, size=rng.integers(2, 6), replace=False)]
    track, view = np.array(rows).T
    distance = rng.uniform(2, 12, len(track))
    t = np.exp(-distance[:, None] * sigma)
    colour = gains[view] * (airlight + (clean[track] - airlight) * t) + rng.normal(0, 0.003, (len(track), 3))
    occluded = rng.random(len(track)) < 0.05
    colour[occluded] = rng.uniform(0, 1, (int(occluded.sum()), 3))  # another surface in front
    found = fit_view_gains(distance, colour, track, view, SIGMAS * 6.0 / 12.0)
    got = np.array([found[v] for v in range(views)])
    assert float(np.abs(gains / gains.mean(0) - 1).max()) > 0.15  # gains worth finding
    np.testing.assert_allclose(got.mean(0), 1.0, atol=1e-9)  # the mean camera is the scene's
    assert float(np.abs(got / gains - 1).max()) < 0.005, got / gains


def _scene(tmp_path: Path, preset: str, jitter: float, **extra):
    from pipelines.calibrate import CalibrateConfig
    from pipelines.calibrate import run as calibrate
    from pipelines.scene.dataset import load_dataset
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    name = f"{preset}-{jitter}"
    scene = synth(SynthConfig(out=tmp_path / name, preset=preset, views=10, size=(64, 48), num_points=300,
                              gt="test", exposure_jitter=jitter, **extra))
    work = tmp_path / f"{name}-work"
    calibrate(CalibrateConfig(images=scene / "images", work=work, colmap=scene / "sparse" / "0"))
    return scene, load_dataset(work / "calibrate")


@pytest.mark.parametrize("preset, extra", [("fog", {"height_scale": 1000.0}), ("underwater", {})],
                         ids=["fog", "water"])
def test_jittered_photos_give_their_gains_back_and_start_the_medium_as_unjittered_ones(tmp_path, preset, extra):
    """A synth scene (homogeneous fog with sun, or water) whose photos have per-view RGB gains
    exp(N(0, 0.1²)): the gains read off the tracks are within 3 % of the recorded ones (after their
    mean). Divided out, the medium starts within 15 % of the extinction the unjittered photos give; read
    through the gains, one channel starts at least 2× off (the jitter looks like no haze at all)."""
    from pipelines.model.hybrid import HybridOptions
    from pipelines.model.medium_init import initial_medium
    from pipelines.model.view_gains import estimate_view_gains

    options = HybridOptions(kind="water" if preset == "underwater" else "fog")
    _, plain = _scene(tmp_path, preset, 0.0, **extra)
    scene, jittered = _scene(tmp_path, preset, 0.1, **extra)
    train = jittered.split("train")
    gains = estimate_view_gains(jittered, train)
    recorded = json.loads((scene / "gt" / "exposure.json").read_text())["gains"]
    true = np.array([recorded[jittered.names[v]] for v in train])
    true /= true.mean(0)
    found = np.array([gains[v] for v in train])
    assert float(np.abs(true - 1).max()) > 0.15
    assert float(np.abs(found / true - 1).max()) < 0.03, found / true
    reference = np.array(initial_medium(plain, options).sigma)
    divided = np.array(initial_medium(jittered, options, gains).sigma)
    through = np.array(initial_medium(jittered, options).sigma)
    assert float(np.abs(divided / reference - 1).max()) < 0.15, (divided, reference)
    assert float(np.abs(np.log(through / reference)).max()) > np.log(2), (through, reference)


def test_the_colour_maps_start_at_the_gains_and_only_with_affine_and_tracks(tmp_path):
    """``ViewAppearance(gains=...)`` starts each view's map at diag(g_v / mean g); `splat.start_gains` gives
    gains only for ``--appearance affine`` with ``--appearance-init tracks`` and a dataset with photos, and
    not when the model is built for a checkpoint."""
    from pipelines.model.appearance import ViewAppearance
    from pipelines.model.splat import SplatOptions, start_gains

    maps = ViewAppearance([3, 4], gains={3: np.array([1.1, 0.9, 1.0]), 4: np.array([0.9, 1.1, 1.0])})
    rgb = torch.rand(2, 5, 3)
    torch.testing.assert_close(maps.apply(rgb, 3), rgb * torch.tensor([1.1, 0.9, 1.0]))
    torch.testing.assert_close(maps.apply(rgb, 4), rgb * torch.tensor([0.9, 1.1, 1.0]))
    _, dataset = _scene(tmp_path, "underwater", 0.1)
    train = dataset.split("train")
    assert start_gains(dataset, train, SplatOptions()) is None  # --appearance none
    assert start_gains(dataset, train, SplatOptions(appearance="affine", appearance_init="identity")) is None
    gains = start_gains(dataset, train, SplatOptions(appearance="affine"))
    assert sorted(gains) == sorted(train) and max(float(abs(g - 1).max()) for g in gains.values()) > 0.05
    # render / eval build from options for a checkpoint, which holds the maps: no gains are read then
    from pipelines.model.hybrid import HybridOptions

    for options in (SplatOptions(appearance="affine"), HybridOptions(appearance="affine")):
        assert start_gains(dataset, train, options.for_checkpoint()) is None
    assert HybridOptions(appearance="affine").for_checkpoint().init == "default"
