"""`train --model full` (issue #8): the consistency terms in the shared loop, their ablations, the
caches they keep between steps, early stopping and the medium's bf16 path. The terms' maths is tested
against hand-worked values in test_consistency_terms.py; here, on a small synthetic foggy scene with
exact SfM tracks, what the training loop does with them."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines.common.checkpoint import latest_checkpoint
from pipelines.common.errors import UserError

from .test_train import BACKEND, CLI, _env
from .test_hybrid import _assert_same as _assert_same_model
from .test_hybrid import _final
from .test_train import _copy_scene as _copy


@pytest.fixture(scope="module")
def tracked_fog(tmp_path_factory) -> Path:
    """A 10-view 64×48 fog scene from `synth` (true poses, exact tracks), calibrated and seeded."""
    from pipelines.calibrate import CalibrateConfig
    from pipelines.calibrate import run as calibrate
    from pipelines.seed import SeedConfig
    from pipelines.seed import run as seed
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    root = tmp_path_factory.mktemp("full")
    scene = synth(SynthConfig(out=root / "scene", preset="fog", views=10, size=(64, 48), num_points=300,
                              gt="test"))
    work = root / "work"
    model_dir = scene / "sparse" / "0" if (scene / "sparse" / "0").is_dir() else scene / "sparse"
    calibrate(CalibrateConfig(images=scene / "images", work=work, colmap=model_dir))
    seed(SeedConfig(work=work))
    return work


def _cfg(work: Path, **kw):
    from pipelines.model.full import FullOptions
    from pipelines.model.hybrid import HybridOptions
    from pipelines.model.strategy import DensifyConfig
    from pipelines.train import TrainConfig

    kw.setdefault("densify", DensifyConfig(refine_start=5, refine_stop=40, refine_every=10, reset_every=25))
    # the medium's start is not under test here; haze-lines' airlight search would take ~6 s per run
    medium = dict(resolution=8, samples=16, init="default")
    if kw.get("model", "full") == "full":
        kw.setdefault("model_options", FullOptions(**medium, hl_batch=64, mf_points=64))
    else:
        kw.setdefault("model_options", HybridOptions(**medium))
    base = dict(work=work, model="full", max_steps=30, checkpoint_every=10, eval_every=0, log_every=5,
                sh_degree_interval=10, backend=BACKEND)
    base.update(kw)
    return TrainConfig(**base)


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_full_logs_every_term_and_the_ablations_remove_exactly_one(tracked_fog, tmp_path):
    from dataclasses import replace

    from pipelines.train import run

    work = _copy(tracked_fog, tmp_path)
    full = run(_cfg(work, max_steps=12))
    manifest = json.loads((full / "manifest.json").read_text())
    terms = manifest["config"]["model_options"]
    assert (terms["lambda_hl"], terms["lambda_mf"], terms["lambda_fr"], terms["lambda_mv"]) == (1.0, 0.5, 0.1, 0.1)
    assert terms["hl_form"] == "least-squares" and terms["appearance"] == "none"
    rows = _rows(full)
    for row in rows:
        for name in ("loss_hl", "loss_mf", "loss_fr", "loss_mv", "loss_photo", "loss_medium_tv"):
            assert np.isfinite(row[name]) and row[name] >= 0, (name, row)
    assert any(row["loss_hl"] > 1e-4 for row in rows) and any(row["loss_fr"] > 1e-6 for row in rows)
    assert any(row["loss_mv"] > 1e-6 for row in rows)
    # the logged loss is photo + Σ λ·term (TV included): the terms really enter it
    last = rows[-1]
    expected = last["loss_photo"] + 1e-3 * last["loss_medium_tv"] + last["loss_hl"] + 0.5 * last["loss_mf"] \
        + 0.1 * last["loss_fr"] + 0.1 * last["loss_mv"]
    assert abs(last["loss"] - expected) < 1e-5 * max(1.0, expected)
    base = _cfg(work, max_steps=12).model_options
    names = {"loss_hl", "loss_mf", "loss_fr", "loss_mv"}
    for flag, gone in (("haze_lines", "loss_hl"), ("microflake", "loss_mf"), ("frequency", "loss_fr"),
                       ("multiview", "loss_mv")):
        run_dir = run(_cfg(work, max_steps=12, run_name=f"no-{gone}", model_options=replace(base, **{flag: False})))
        for row in _rows(run_dir):
            assert gone not in row
            assert names - {gone} <= set(row)


def test_full_with_all_lambdas_zero_is_hybrid_bit_for_bit(tracked_fog, tmp_path):
    from dataclasses import replace

    from pipelines.train import run

    work = _copy(tracked_fog, tmp_path)
    hybrid = run(_cfg(work, model="hybrid", max_steps=20))
    zero = replace(_cfg(work).model_options, lambda_hl=0.0, lambda_mf=0.0, lambda_fr=0.0, lambda_mv=0.0)
    full = run(_cfg(work, model_options=zero, max_steps=20))
    _assert_same_model(_final(hybrid), _final(full))
    rows_h, rows_f = _rows(hybrid), _rows(full)
    assert [r["loss"] for r in rows_h] == [r["loss"] for r in rows_f]
    assert all(r["loss_hl"] > 0 and r["loss_mv"] > 0 for r in rows_f[1:])  # computed and logged, weighted by 0
    # and the terms at their defaults do change the result
    other = run(_cfg(work, run_name="full-default", max_steps=20))
    assert not torch.equal(_final(other)["gaussians"]["sh_dc"], _final(hybrid)["gaussians"]["sh_dc"])


def test_full_nan_stop_then_resume_equals_uninterrupted(tracked_fog, tmp_path):
    """The anchor and depth caches, the terms' generator and the per-view appearance (``--appearance
    affine``, whose colour maps and their Adam moments) are in the checkpoint."""
    from dataclasses import replace

    from pipelines.train import run

    work = _copy(tracked_fog, tmp_path)
    options = replace(_cfg(work).model_options, appearance="affine")
    with pytest.raises(UserError, match=r"non-finite loss at step 25"):
        run(_cfg(work, fail_at_step=25, model_options=options))
    run(_cfg(work, resume=True, model_options=options))
    reference = run(_cfg(work, run_name="ref", model_options=options))
    _assert_same_model(_final(reference), _final(work / "train" / "full"))
    strip = lambda p: [{k: v for k, v in r.items() if k != "elapsed_s"} for r in _rows(p)]
    assert strip(reference) == strip(work / "train" / "full")
    saved = _final(reference)["consistency"]
    assert bool((saved["anchors"]["values"][:, 12] > 0).any()) and bool(saved["depths"]["cached"].any())
    deviation = _final(reference)["appearance"]["deviation"]  # [V, 3, 4], moved off zero by training
    assert deviation.shape[1:] == (3, 4) and float(deviation.abs().max()) > 1e-4
    torch.testing.assert_close(_final(work / "train" / "full")["appearance"]["deviation"], deviation, rtol=0,
                               atol=0)


def test_haze_line_batch_uses_the_render_for_its_view_and_the_cache_for_the_others(tracked_fog):
    """Gradients of L_HL reach the rendered clean image only at this view's anchor pixels; entries of
    views not rendered yet are left out (an anchor needs two views), and after a render the view's entries
    are cached."""
    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model.registry import SPECS
    from pipelines.scene.dataset import load_dataset
    from pipelines.scene.views import camera_from_view
    from pipelines.train import resolve

    cfg = resolve(_cfg(tracked_fog))
    dataset = load_dataset(tracked_fog / "calibrate")
    train = dataset.split("train")
    model = SPECS["full"].build(read_gaussian_ply(tracked_fog / "seed" / "gaussians_init.ply"), dataset, cfg)
    model.attach(dataset, train)
    anchors = model.anchors
    assert set(anchors.view.tolist()) <= set(train)  # no test view's photo enters a loss
    assert len(anchors) > 50
    first, second = train[0], train[1]
    for view in (first, second):
        render = model.render(camera_from_view(dataset.views[view]), sh_degree=0, backend=BACKEND)
        clean = render.clean.detach().requires_grad_(True)
        from dataclasses import replace

        render = replace(render, clean=clean)
        value = model._haze_lines(render, view)
        value.backward()
        touched = clean.grad.abs().sum(-1) > 0
        if view == first:  # no other view cached yet: every anchor has one view, no shared colour to fit
            assert float(value.detach()) == 0.0 and not bool(touched.any())
            assert bool(anchors.cached[anchors.by_view[view]].all())
            continue
        assert float(value.detach()) > 0
        pixels = anchors.pixels[anchors.by_view[view]]
        allowed = torch.zeros_like(touched)
        for x, y in pixels.tolist():  # the 2×2 bilinear footprint of each anchor
            for yy in (int(y - 0.5), int(y - 0.5) + 1):
                for xx in (int(x - 0.5), int(x - 0.5) + 1):
                    allowed[min(max(yy, 0), 47), min(max(xx, 0), 63)] = True
        assert bool(touched.any()) and not bool((touched & ~allowed).any())
        assert bool(anchors.cached[anchors.by_view[view]].all())
    assert int(anchors.cached.sum()) == len(anchors.by_view[first]) + len(anchors.by_view[second])


def test_depth_cache_decides_in_front_of_the_surface():
    from types import SimpleNamespace

    from pipelines.model.full import _DepthCache

    view = SimpleNamespace(cam_from_world=np.eye(4), K=np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]),
                           width=64, height=48)
    cache = _DepthCache(SimpleNamespace(views=[view]), [0], cell_target=16, device=torch.device("cpu"))
    points = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 3.0], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    assert cache.in_front(points)[:, 0].tolist() == [False] * 4  # nothing cached yet
    depth = torch.full((48, 64, 1), 2.0)
    depth[:, 40:] = 0.0  # the right part of the image sees nothing
    cache.store(0, depth)
    assert cache.in_front(points)[:, 0].tolist() == [True, False, False, False]
    right = torch.tensor([[0.3 * 3.0, 0.0, 3.0]])  # projects to u = 47: a pixel that hit nothing
    assert cache.in_front(right)[:, 0].tolist() == [True]


def test_early_stopping_stops_when_validation_stalls(tracked_fog, tmp_path):
    from pipelines.model.gaussians import GaussianLearningRates
    from pipelines.model.hybrid import HybridOptions
    from pipelines.model.strategy import DensifyConfig
    from pipelines.train import run
    from pipelines.train.validation import validation_views

    assert validation_views([1, 2, 3, 4, 5, 6, 7, 9], 2) == [3, 7]
    frozen = GaussianLearningRates(means=1e-12, means_final=1e-12, sh_dc=1e-12, sh_rest=1e-12, opacity=1e-12,
                                   scales=1e-12, quats=1e-12, background=1e-12)
    work = _copy(tracked_fog, tmp_path)
    run_dir = run(_cfg(work, model="hybrid", max_steps=60, patience=2, val_every=5, val_views=2,
                       learning_rates=frozen, densify=DensifyConfig(enabled=False),
                       model_options=HybridOptions(resolution=8, samples=16, init="default", lr=1e-12,
                                                   lr_final=1e-12, scale_lr=1e-12, scale_lr_final=1e-12,
                                                   lights_lr=1e-12, lights_lr_final=1e-12, far_lr=1e-12,
                                                   far_lr_final=1e-12)))
    manifest = json.loads((run_dir / "manifest.json").read_text())
    stop = manifest["result"]["early_stopping"]
    assert stop["stopped_at"] == 15 and stop["best_step"] == 5 and manifest["result"]["steps"] == 15
    assert len(stop["validation_views"]) == 2
    rows = _rows(run_dir)
    assert rows[-1]["step"] == 15 and [r["step"] for r in rows if "val_loss" in r] == [5, 10, 15]
    assert latest_checkpoint(run_dir / "ckpts").name == "step-000000015.pt"
    # default: off below 5000 steps
    from pipelines.train import resolve

    assert resolve(_cfg(work, max_steps=100)).patience == 0 and resolve(_cfg(work, max_steps=5000)).patience == 5


def test_bf16_medium_matches_fp32_within_bf16_precision(tracked_fog):
    from dataclasses import replace

    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model.registry import SPECS
    from pipelines.scene.dataset import load_dataset
    from pipelines.scene.views import camera_from_view
    from pipelines.train import resolve

    cfg = resolve(_cfg(tracked_fog, model="hybrid"))
    dataset = load_dataset(tracked_fog / "calibrate")
    init = read_gaussian_ply(tracked_fog / "seed" / "gaussians_init.ply")
    camera = camera_from_view(dataset.views[1])
    renders = {}
    for precision in ("fp32", "bf16"):
        model = SPECS["hybrid"].build(init, dataset, replace(cfg, model_options=replace(cfg.model_options,
                                                                                        precision=precision)))
        assert model.medium_autocast().fast_dtype == torch.bfloat16
        assert model.medium_autocast()._enabled == (precision == "bf16")
        render = model.render(camera, sh_degree=0, backend=BACKEND)
        render.rgb.sum().backward()
        renders[precision] = (render.rgb.detach(), model.medium.params["grid"].grad.clone())
    (rgb32, grad32), (rgb16, grad16) = renders["fp32"], renders["bf16"]
    assert rgb16.dtype == torch.float32
    diff = float((rgb32 - rgb16).abs().max())
    assert 0 < diff < 2e-2, diff  # bf16 matmuls really ran, and only cost bf16's ~3 digits
    assert float(torch.nn.functional.cosine_similarity(grad32.flatten(), grad16.flatten(), dim=0)) > 0.99


def test_cli_full_ablation_flags_and_refusals(tracked_fog, tmp_path):
    work = _copy(tracked_fog, tmp_path)
    base = [*CLI, "train", str(work), "--max-steps", "4", "--eval-every", "0", "--backend", BACKEND,
            "--num-threads", "1", "--medium-grid", "6", "--medium-samples", "8", "--medium-init", "default"]
    done = subprocess.run([*base, "--model", "full", "--no-mf", "--lambda-hl", "0.5", "--log-every", "2"],
                          env=_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    manifest = json.loads((work / "train" / "full" / "manifest.json").read_text())
    assert manifest["config"]["model_options"]["microflake"] is False
    assert manifest["config"]["model_options"]["lambda_hl"] == 0.5
    rows = _rows(work / "train" / "full")
    assert all("loss_mf" not in r and "loss_hl" in r for r in rows)
    bad = subprocess.run([*base, "--model", "hybrid", "--no-hl"], env=_env(), capture_output=True, text=True,
                         timeout=300)
    assert bad.returncode == 2 and "--model hybrid does not take --no-hl (it applies to full)" in bad.stderr
    assert "Traceback" not in bad.stderr
    bad = subprocess.run([*base, "--model", "full", "--run", "neg", "--lambda-fr", "-1"], env=_env(),
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--lambda-fr must be ≥ 0" in bad.stderr


def test_terms_read_only_training_anchors_and_eval_only_held_out_ones(tracked_fog):
    """The terms' anchor table holds no held-out track (SPEC §6), and eval's colour and depth variances do
    not change when every training anchor is moved, but do when the held-out ones are."""
    from types import SimpleNamespace

    from pipelines.evaluate import score_run
    from pipelines.model.full import _Anchors
    from pipelines.scene.dataset import load_dataset

    dataset = load_dataset(tracked_fog / "calibrate")
    anchors = _Anchors(dataset, dataset.split("train"), torch.device("cpu"))
    held = set(dataset.anchors("held_out"))
    assert len(held) > 20 and anchors.tracks and not held & set(anchors.tracks)

    class Ramp:  # a clean image and a depth that both change across the image
        device = torch.device("cpu")

        def render(self, camera, **_):
            h, w = int(camera.height), int(camera.width)
            y, x = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
            clean = torch.stack([x / w, y / h, (x + y) / (w + h)], dim=-1).float()
            return SimpleNamespace(rgb=clean, clean=clean, depth=(1 + x / w)[..., None].float())

    def scores():
        return score_run(Ramp(), dataset, sh_degree=0, test_indices=[]).metrics

    before = scores()
    assert before["anchors"] == sum(len(dataset.tracks[k].view_indices) >= 3 for k in held)
    for k in dataset.anchors("train"):  # every training anchor seen elsewhere in its views
        dataset.tracks[k].pixels = dataset.tracks[k].pixels[::-1].copy()
    after_train = scores()
    assert (after_train["color_var"], after_train["depth_var"]) == (before["color_var"], before["depth_var"])
    for k in held:
        dataset.tracks[k].pixels = dataset.tracks[k].pixels[::-1].copy()
    after_held = scores()
    assert after_held["color_var"] != before["color_var"] and after_held["depth_var"] != before["depth_var"]


def test_full_is_more_consistent_than_hybrid_at_held_out_anchors(tracked_fog, tmp_path):
    """CI-sized: on the 64×48 fog scene, 300 steps each with the defaults, `full`'s colour variance at the
    held-out anchors (which no loss reads) is at least 15 % below `hybrid`'s and its depth variance below
    too. Its test PSNR is held to what it is today, 0.52 dB below hybrid's (measured; issue 34's goal of
    −0.1 dB is not met: the haze-line pull is what both buys the variance and costs the fit, docs/results.md)."""
    from pipelines.evaluate import EvalConfig
    from pipelines.evaluate import run as evaluate
    from pipelines.train import TrainConfig
    from pipelines.train import run as train

    work = _copy(tracked_fog, tmp_path / "work")
    scores = {}
    for model in ("hybrid", "full"):
        train(TrainConfig(work=work, model=model, run_name=model, max_steps=300, eval_every=0, log_every=100,
                          checkpoint_every=300, backend=BACKEND))
        out = evaluate(EvalConfig(work=work, run_name=model, lpips=False, backend=BACKEND))
        scores[model] = json.loads((out / "metrics.json").read_text())
    hybrid, full = scores["hybrid"], scores["full"]
    assert hybrid["anchors"] == full["anchors"] > 40
    assert full["color_var"] <= 0.85 * hybrid["color_var"], (full["color_var"], hybrid["color_var"])
    assert full["depth_var"] < hybrid["depth_var"], (full["depth_var"], hybrid["depth_var"])
    assert full["psnr"] >= hybrid["psnr"] - 0.7, (full["psnr"], hybrid["psnr"])
