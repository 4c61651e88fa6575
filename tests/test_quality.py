"""Medium separation on the bundled samples: `hybrid` against `3dgs`, same poses, steps and seed (#7).

A shorter version of `benchmarks/bench_quality.py` (which runs 2000 steps on both sample scenes and
reports the issue's full bars). What this asserts catches both known failures of medium models: a
medium that collapses to nothing leaves the clean render as foggy as 3dgs's (no clean-PSNR gain, no
depth gain); a medium that swallows the scene loses the foggy images' PSNR and the clean image with it.
The clean-PSNR margin asserted here is smaller than the issue's 8 dB, which the whole images of these
samples do not reach (see docs/results.md: the sky of gt/clean is hidden by the medium); under water
it is asserted over the surfaces, where the truth is observable at all.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from .test_train import BACKEND, REPO, import_scene

# Steps per scene at DOWNSCALE 2 (100×75, a quarter of the pixels; the bench runs the full 200×150):
# with the defaults before issue 21, at 600 steps the fog's learned airlight was still 0.054 off (bar 0.05).
STEPS = {"fog": 1000, "water": 600}
DOWNSCALE = 2
DARK_SKY_STEPS = 800


def _train_both(scene: Path, work: Path, medium: str, steps: int | None = None,
                downscale: int = DOWNSCALE) -> dict[str, dict]:
    from pipelines.evaluate import score_run
    from pipelines.model.hybrid import HybridOptions
    from pipelines.train import TrainConfig, load_run, run, sh_degree_at

    import_scene(scene, work)
    scores = {}
    steps = steps or STEPS[medium]
    for model in ("3dgs", "hybrid"):
        medium_cfg = HybridOptions(kind=medium) if model == "hybrid" else None
        run_dir = run(TrainConfig(work=work, model=model, max_steps=steps, seed=0, backend=BACKEND, eval_every=0,
                                  checkpoint_every=steps, model_options=medium_cfg, downscale=downscale))
        trained, dataset, cfg, step = load_run(run_dir)
        degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
        scores[model] = score_run(trained, dataset, gt_dir=scene / "gt", sh_degree=degree, backend=BACKEND).metrics
        scores[model]["run_dir"] = run_dir
    return scores


@pytest.fixture(scope="module")
def fog_runs(tmp_path_factory) -> dict[str, dict]:
    return _train_both(REPO / "sample_data" / "fog", tmp_path_factory.mktemp("fogq") / "work", "fog")


@pytest.fixture(scope="module")
def water_runs(tmp_path_factory) -> dict[str, dict]:
    return _train_both(REPO / "sample_data" / "underwater", tmp_path_factory.mktemp("waterq") / "work", "water")


def _summary(runs: dict[str, dict]) -> str:
    return json.dumps({m: {k: v for k, v in s.items() if k != "run_dir"} for m, s in runs.items()})


@pytest.mark.slow
def test_hybrid_separates_the_fog_that_3dgs_bakes_in(fog_runs):
    ref, hyb = fog_runs["3dgs"], fog_runs["hybrid"]
    summary = _summary(fog_runs)
    assert hyb["gt_clean_psnr"] >= ref["gt_clean_psnr"] + 2.0, summary
    assert hyb["gt_depth_absrel"] < ref["gt_depth_absrel"], summary
    # The sample has a sun: the veil its photos show (the least-squares A of the true in-scatter, 0.785,
    # 0.811, 0.857 at this size) holds the view-independent share of the sun's in-scatter, which
    # gt/medium.json's ambient A (0.72, 0.75, 0.80) leaves out and a model whose phase function is not the
    # renderer's cannot tell apart from the ambient light. The model is held to the photos' veil.
    assert hyb["airlight_err_effective_max"] <= 0.05, summary
    assert hyb["psnr"] >= ref["psnr"] - 0.5, summary


@pytest.mark.slow
def test_hybrid_medium_record_matches_the_model(fog_runs):
    run_dir = fog_runs["hybrid"]["run_dir"]
    info = json.loads((run_dir / "medium.json").read_text())
    assert info["airlight"] == pytest.approx(fog_runs["hybrid"]["airlight"], abs=1e-4)
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    # the fog sample's transmission to the surfaces is 0.6-0.9: the medium is neither empty nor opaque
    assert 0.5 < rows[-1]["mean_transmission"] < 0.95, rows[-1]


@pytest.mark.slow
def test_hybrid_water_separates_the_veil_from_the_surfaces(water_runs):
    ref, hyb = water_runs["3dgs"], water_runs["hybrid"]
    summary = _summary(water_runs)
    assert hyb["gt_clean_psnr_surfaces"] >= ref["gt_clean_psnr_surfaces"] + 2.0, summary
    assert hyb["gt_depth_absrel"] < ref["gt_depth_absrel"], summary
    assert hyb["airlight_err_max"] <= 0.05, summary  # the veiling light
    assert hyb["psnr"] >= ref["psnr"] - 0.5, summary


@pytest.fixture(scope="module")
def dark_sky_runs(tmp_path_factory) -> dict[str, dict]:
    """A scene of none of the samples' settings (issue 21): denser, height-dependent fog with a sky of no
    radiance of its own, the ground reaching twice as far as the objects, 12 views of 96×72."""
    from pipelines.synthesize import SynthConfig, run as synth

    root = tmp_path_factory.mktemp("darksky")
    scene = synth(SynthConfig(out=root / "scene", preset="fog", views=12, size=(96, 72), density=0.15,
                              height_scale=2.5, sun_scatter=2.0, hg_g=0.7, sky=(0.0, 0.0, 0.0), ground_half=14.0,
                              gt="test", seed=5))
    return _train_both(scene, root / "work", "fog", steps=DARK_SKY_STEPS, downscale=1)


def assert_takes_the_medium_off(runs: dict[str, dict], surfaces_gain: float = 3.0, fit_loss: float = 0.3) -> None:
    """hybrid's clean render on the surfaces at least ``surfaces_gain`` dB above 3dgs's, its fit to the photos
    at most ``fit_loss`` dB below."""
    ref, hyb = runs["3dgs"], runs["hybrid"]
    summary = _summary(runs)
    assert hyb["gt_clean_psnr_surfaces"] >= ref["gt_clean_psnr_surfaces"] + surfaces_gain, summary
    assert hyb["psnr"] >= ref["psnr"] - fit_loss, summary


@pytest.mark.slow
def test_hybrid_takes_a_dense_fog_under_a_dark_sky_off_the_surfaces(dark_sky_runs):
    assert_takes_the_medium_off(dark_sky_runs)
