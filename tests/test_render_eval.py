"""`render`, `eval` and `run` (issue #9) on a small synthetic fog scene with ground truth: every file a
user expects, read back with the libraries a user would read it with; the metrics against worked values;
the report page; the chain in one command, interrupted and resumed; and the one-line errors."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from .conftest import assert_clean_failure
from .test_train import BACKEND, CLI, _env

W, H = 64, 48


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A 10-view 64×48 fog scene from `synth` (true poses, exact tracks, gt/), as a scene folder."""
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    root = tmp_path_factory.mktemp("render_eval")
    return synth(SynthConfig(out=root / "scene", preset="fog", views=10, size=(W, H), num_points=300, gt="all"))


def _sparse(scene: Path) -> Path:
    return scene / "sparse" / "0" if (scene / "sparse" / "0").is_dir() else scene / "sparse"


def _train_cfg(work: Path, model: str, **kw):
    from pipelines.model.strategy import DensifyConfig
    from pipelines.train import TrainConfig
    from pipelines.train.config import model_spec

    if model != "3dgs":
        kw.setdefault("model_options", model_spec(model).options(resolution=8, samples=16, init="default"))
    return TrainConfig(work=work, model=model, max_steps=30, checkpoint_every=30, eval_every=0, log_every=5,
                       sh_degree_interval=10, backend=BACKEND,
                       densify=DensifyConfig(refine_start=5, refine_stop=20, refine_every=10, reset_every=25), **kw)


@pytest.fixture(scope="module")
def trained(scene, tmp_path_factory) -> Path:
    """The scene calibrated (imported), seeded, and trained for 30 steps as 3dgs and as hybrid."""
    from pipelines.calibrate import CalibrateConfig
    from pipelines.calibrate import run as calibrate
    from pipelines.seed import SeedConfig
    from pipelines.seed import run as seed
    from pipelines.train import run as train

    work = tmp_path_factory.mktemp("trained") / "work"
    calibrate(CalibrateConfig(images=scene / "images", work=work, colmap=_sparse(scene)))
    seed(SeedConfig(work=work))
    for model in ("3dgs", "hybrid"):
        train(_train_cfg(work, model))
    return work


@pytest.fixture(scope="module")
def rendered(trained) -> dict[str, Path]:
    from pipelines.render import RenderConfig, run

    return {model: run(RenderConfig(work=trained, run_name=model, frames=6, fps=10, medium_resolution=6,
                                    backend=BACKEND))
            for model in ("3dgs", "hybrid")}


@pytest.fixture(scope="module")
def evaluated(trained) -> dict[str, Path]:
    from pipelines.evaluate import EvalConfig, run

    return {model: run(EvalConfig(work=trained, run_name=model, backend=BACKEND)) for model in ("3dgs", "hybrid")}


def _test_names(work: Path) -> list[str]:
    from pipelines.scene.dataset import load_dataset

    dataset = load_dataset(work / "calibrate", load_images=False)
    return [Path(dataset.views[i].name).stem for i in dataset.split("test")]


# ---------------------------------------------------------------- render


def test_render_writes_every_image_of_every_test_view(trained, rendered):
    import cv2

    from pipelines.io.maps import read_depth_png16

    for model, out in rendered.items():
        manifest = json.loads((out / "manifest.json").read_text())
        assert manifest["status"] == "done" and manifest["extra"]["run"] == model
        assert manifest["extra"]["render_fps"] > 0
        scale = manifest["extra"]["depth"]["png_scale"]
        names = _test_names(trained)
        assert names
        for name in names:
            for kind in ("rgb", "clean", "medium", "depth_color"):
                image = cv2.imread(str(out / "test" / kind / f"{name}.png"), cv2.IMREAD_UNCHANGED)
                assert image is not None and image.shape == (H, W, 3) and image.dtype == np.uint8, (model, kind)
            alpha = cv2.imread(str(out / "test" / "alpha" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
            assert alpha.shape == (H, W)
            depth = np.load(out / "test" / "depth" / f"{name}.npy", allow_pickle=False)
            assert depth.dtype == np.float32 and depth.shape == (H, W)
            assert (depth >= 0).all() and (depth > 0).any()
            assert (depth[alpha == 0] == 0).all()  # nothing hit: depth 0
            back = read_depth_png16(out / "test" / "depth" / f"{name}.png", scale)
            assert np.abs(back - depth).max() <= 0.5 / scale + 1e-6 * depth.max()
            trans = np.load(out / "test" / "transmission" / f"{name}.npy", allow_pickle=False)
            assert trans.shape == (H, W, 3) and trans.dtype == np.float32
            medium = cv2.imread(str(out / "test" / "medium" / f"{name}.png"))
            if model == "3dgs":  # clear air: τ = 1, nothing added by a medium, clean = rgb
                assert (trans == 1).all() and medium.max() == 0
                rgb = cv2.imread(str(out / "test" / "rgb" / f"{name}.png"))
                clean = cv2.imread(str(out / "test" / "clean" / f"{name}.png"))
                assert np.array_equal(rgb, clean)
            else:
                assert 0 < trans.min() and trans.max() <= 1 and trans.min() < 1
                assert medium.max() > 0


def test_render_video_has_the_frames_asked_for(rendered):
    from pipelines.io.video import read_video_info

    frames, width, height, _ = read_video_info(rendered["hybrid"] / "video.mp4")
    assert frames == 6 and (width, height) == (2 * W, H)  # rgb | clean


def test_point_cloud_reads_back_and_renders_what_the_checkpoint_renders(trained, rendered):
    import open3d as o3d
    from plyfile import PlyData

    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model import gaussians as G
    from pipelines.model.splat import GaussianSplatModel
    from pipelines.scene.views import camera_from_view
    from pipelines.train import load_run, sh_degree_at

    path = rendered["3dgs"] / "point_cloud.ply"
    vertex = PlyData.read(str(path))["vertex"]
    assert len(vertex.properties) == 62 and all(p.val_dtype in ("f4", "float32") for p in vertex.properties)
    cloud = o3d.io.read_point_cloud(str(path))
    assert len(cloud.points) == vertex.count > 0
    assert np.allclose(np.asarray(cloud.points), np.stack([vertex["x"], vertex["y"], vertex["z"]], 1), atol=1e-6)

    model, dataset, cfg, step = load_run(trained / "train" / "3dgs")
    from_ply = GaussianSplatModel(G.params_from_ply(read_gaussian_ply(path), cfg.max_sh_degree), 1.0,
                                  cfg.learning_rates, tuple(model.background.tolist()))
    camera = camera_from_view(dataset.views[dataset.split("test")[0]])
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    with torch.no_grad():
        a = model.render(camera, sh_degree=degree, backend=BACKEND).rgb
        b = from_ply.render(camera, sh_degree=degree, backend=BACKEND).rgb
    assert torch.equal(a, b)


def test_clean_scene_export_is_what_a_plain_3dgs_viewer_draws_without_the_medium(trained, rendered):
    """What SuperSplat does with point_cloud.ply (the ordinary 3DGS composite over the background colour that
    clean_scene.json names) gives the hybrid run's clean image with `--clean-far sky`; with `--clean-far photo`
    (the default) only the rays the Gaussians leave uncovered differ, by their far radiance, which no constant
    background holds. cameras.json holds the calibrated cameras."""
    from dataclasses import replace

    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model import gaussians as G
    from pipelines.model.splat import GaussianSplatModel
    from pipelines.scene.views import camera_from_view
    from pipelines.train import load_run, sh_degree_at

    assert not (rendered["3dgs"] / "clean_scene.json").exists()
    out = rendered["hybrid"]
    record = json.loads((out / "clean_scene.json").read_text())
    assert record["ply"] == "point_cloud.ply" and record["background_hex"].startswith("#")
    model, dataset, cfg, step = load_run(trained / "train" / "hybrid")
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    assert record["sh_degree"] == degree
    sky = torch.tensor(record["background_rgb"])
    assert torch.allclose(sky, model.medium.background.detach().float(), atol=1e-6)
    assert model.config.clean_far == "photo"
    plain = GaussianSplatModel(G.params_from_ply(read_gaussian_ply(out / "point_cloud.ply"), cfg.max_sh_degree), 1.0,
                               cfg.learning_rates, tuple(sky.tolist()))
    for index in dataset.split("test"):
        camera = camera_from_view(dataset.views[index])
        with torch.no_grad():
            parts = model.render(camera, sh_degree=degree, backend=BACKEND, components=True)
            drawn = plain.render(camera, sh_degree=degree, backend=BACKEND).rgb
            photographed = model.render(camera, sh_degree=degree, backend=BACKEND).rgb
            model.config = replace(model.config, clean_far="sky")
            clean_sky = model.render(camera, sh_degree=degree, backend=BACKEND, components=True).clean
            model.config = replace(model.config, clean_far="photo")
        assert float((clean_sky - drawn).abs().max()) < 1e-5
        uncovered = 1 - parts.alpha
        assert bool(torch.all((parts.clean - drawn).abs() <= 1.5 * uncovered + 1e-5))
        assert float((photographed - drawn).abs().mean()) > 0.01  # and it is not the foggy picture

    cameras = json.loads((out / "cameras.json").read_text())
    assert [c["img_name"] for c in cameras] == [Path(v.name).stem for v in dataset.views]
    for record, view in zip(cameras, dataset.views):
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = np.array(record["rotation"]), np.array(record["position"])
        assert np.allclose(np.linalg.inv(c2w), view.cam_from_world, atol=1e-9)
        assert (record["fx"], record["fy"]) == (float(view.K[0][0]), float(view.K[1][1]))


def test_medium_grid_only_for_a_model_with_a_medium(rendered):
    assert not (rendered["3dgs"] / "medium.npz").exists()
    with np.load(rendered["hybrid"] / "medium.npz", allow_pickle=False) as grid:
        assert str(grid["kind"]) == "fog"
        assert grid["sigma_t"].shape == (6, 6, 6, 3) and grid["albedo"].shape == (6, 6, 6, 3)
        assert (grid["sigma_t"] > 0).all() and ((grid["albedo"] >= 0) & (grid["albedo"] <= 1)).all()
        assert np.allclose(grid["axis_x"][[0, -1]], [grid["box_min"][0], grid["box_max"][0]])
        for light in ("ambient", "sun_radiance", "sun_direction", "background", "airlight"):
            assert grid[light].shape == (3,)


def test_render_is_skipped_when_up_to_date_and_options_are_checked(trained, rendered):
    from pipelines.common.errors import UserError
    from pipelines.render import RenderConfig, run

    before = (rendered["3dgs"] / "manifest.json").stat().st_mtime_ns
    run(RenderConfig(work=trained, run_name="3dgs", frames=6, fps=10, medium_resolution=6, backend=BACKEND))
    assert (rendered["3dgs"] / "manifest.json").stat().st_mtime_ns == before
    with pytest.raises(UserError, match="--split"):
        run(RenderConfig(work=trained, split="val"))


# ---------------------------------------------------------------- eval


def test_eval_writes_every_metric_with_ground_truth(trained, evaluated):
    from pipelines.metrics import lpips

    for model, out in evaluated.items():
        metrics = json.loads((out / "metrics.json").read_text())
        per_view = json.loads((out / "per_view.json").read_text())
        assert metrics["run"] == model and metrics["test_views"] == len(per_view) == len(_test_names(trained))
        for key in ("psnr", "ssim", "delta_psnr", "psnr_std", "color_var", "depth_var", "gt_clean_psnr",
                    "gt_clean_ssim", "gt_depth_absrel", "gt_depth_fraction"):
            assert isinstance(metrics[key], float) and np.isfinite(metrics[key]), (model, key, metrics[key])
        assert metrics["anchors"] > 0 and 0 < metrics["gt_depth_fraction"] <= 1
        assert metrics["psnr"] == pytest.approx(np.mean([r["psnr"] for r in per_view]))
        # The affine colour fit is least squares with the identity among its choices: never below the PSNR.
        assert all(r["psnr_affine"] >= r["psnr"] - 1e-9 for r in per_view)
        assert metrics["delta_psnr"] == pytest.approx(max(r["psnr"] for r in per_view) -
                                                      min(r["psnr"] for r in per_view))
        if lpips.find_weights() is not None:
            assert 0 < metrics["lpips"] < 1 and all("lpips" in r for r in per_view)
        assert ("airlight_err" in metrics) == (model == "hybrid")


def test_report_opens_offline_and_references_only_files_that_exist(evaluated):
    from html.parser import HTMLParser

    from pipelines.io.report import referenced_files

    page = evaluated["hybrid"] / "report.html"
    text = page.read_text(encoding="utf-8")
    HTMLParser().feed(text)
    files = referenced_files(page)
    assert len(files) >= 3 + 5 and all(f.is_file() and f.stat().st_size > 0 for f in files)
    assert "http://" not in text and "https://" not in text
    assert all(evaluated["hybrid"] in f.resolve().parents for f in files)


def test_compare_writes_one_table_of_the_runs(trained, evaluated):
    from pipelines.evaluate import compare

    table = compare(trained, ["3dgs", "hybrid"], backend=BACKEND)
    text = table.read_text()
    header = text.splitlines()[0]
    assert "3dgs" in header and "hybrid" in header
    data = json.loads((trained / "eval" / "compare.json").read_text())
    for name in ("3dgs", "hybrid"):
        assert data["metrics"][name] == json.loads((evaluated[name] / "metrics.json").read_text())


class _Oracle:
    """A "model" whose renders are the scene's own ground truth (foggy photo, clean image, depth)."""

    def __init__(self, dataset, gt: Path):
        from pipelines.metrics.groundtruth import read_gt_clean, read_gt_depth

        self.device = torch.device("cpu")
        self.by_pose = {}
        for i, view in enumerate(dataset.views):
            depth = read_gt_depth(gt, view.name)
            self.by_pose[np.asarray(view.cam_from_world, np.float32).tobytes()] = (
                dataset.images[i], read_gt_clean(gt, view.name), np.where(np.isfinite(depth), depth, 0))

    def render(self, camera, *, sh_degree, backend, components):
        from pipelines.model.base import Render

        photo, clean, depth = self.by_pose[camera.viewmat.numpy().tobytes()]
        t = torch.from_numpy
        return Render(rgb=t(photo), alpha=t((depth > 0)[..., None].astype(np.float32)),
                      depth=t(depth[..., None].astype(np.float32)), means2d=None, radii=None, clean=t(clean))

    def artifacts(self):
        return {}


def test_scores_of_a_render_that_is_its_own_ground_truth(scene, trained):
    from pipelines.evaluate import PSNR_CAP, score_run
    from pipelines.scene.dataset import load_dataset

    dataset = load_dataset(trained / "calibrate")
    scores = score_run(_Oracle(dataset, scene / "gt"), dataset, sh_degree=0, gt_dir=scene / "gt")
    m = scores.metrics
    assert m["psnr"] == PSNR_CAP and m["delta_psnr"] == 0 and m["ssim"] == pytest.approx(1.0, abs=1e-6)
    assert m["gt_clean_psnr"] == PSNR_CAP and m["gt_clean_ssim"] == pytest.approx(1.0, abs=1e-6)
    assert m["gt_depth_absrel"] == 0.0 and m["gt_depth_fraction"] == 1.0
    # the true depth back-projects every anchor to one point up to the pixel it falls in
    assert m["depth_var"] < 1e-4


def test_colour_variance_of_a_constant_and_depth_variance_of_one_point_are_zero():
    from pipelines.metrics import color_variance, depth_variance

    valid = torch.ones(5, 4, dtype=torch.bool)
    assert color_variance(torch.full((5, 4, 3), 0.37, dtype=torch.float64), valid) == 0.0
    points = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64).expand(5, 4, 3).clone()
    assert depth_variance(points, valid, scene_scale=3.0) == 0.0


# ---------------------------------------------------------------- bad input


def test_render_and_eval_errors_name_what_is_wrong(trained, scene, tmp_path):
    from scattercli.main import cli

    runner = CliRunner()
    empty = tmp_path / "empty"
    (empty / "calibrate").mkdir(parents=True)
    for command in ("render", "eval"):
        result = runner.invoke(cli, [command, str(empty)])
        assert_clean_failure(result, "no train run here")
        result = runner.invoke(cli, [command, str(trained), "--run", "nope"])
        assert_clean_failure(result, "no train run named 'nope'", "3dgs, hybrid")
    wrong = tmp_path / "wrong_gt"
    (wrong / "clean").mkdir(parents=True)
    (wrong / "clean" / "other.png").write_bytes(b"")
    result = runner.invoke(cli, ["eval", str(trained), "--run", "3dgs", "--gt", str(wrong)])
    assert_clean_failure(result, str(wrong), "no ground truth for")
    assert not (trained / "eval" / "3dgs" / ".staging").exists()


# ---------------------------------------------------------------- run


def test_run_stops_when_calibrate_registers_too_few_and_goes_on_with_allow_partial(scene, tmp_path):
    # The scene's 10 posed views and 2 photos its model does not have: 10 of 12 (83 %) registered.
    import shutil

    from scattercli.main import cli

    images = tmp_path / "images"
    shutil.copytree(scene / "images", images)
    first = sorted(images.iterdir())[0]
    for i in range(2):
        shutil.copy(first, images / f"zz_extra_{i}{first.suffix}")
    work = tmp_path / "work"
    quick = ["--colmap", str(_sparse(scene)), "--model", "3dgs", "--max-steps", "5", "--path", "none",
             "--backend", BACKEND]
    stopped = CliRunner().invoke(cli, ["run", str(images), "-o", str(work), *quick])
    assert_clean_failure(stopped, "calibrate registered only 10 of 12 photos (83% < 90%)", "--allow-partial",
                         str(work / "calibrate" / "report.json"))
    assert json.loads((work / "calibrate" / "manifest.json").read_text())["status"] == "done"
    assert not (work / "seed").exists()  # nothing after calibrate ran
    went_on = CliRunner().invoke(cli, ["run", str(images), "-o", str(work), *quick, "--allow-partial"])
    assert went_on.exit_code == 0, went_on.output
    assert "up to date" in went_on.output  # calibrate was not run again
    assert json.loads((work / "eval" / "3dgs" / "metrics.json").read_text())["psnr"] > 0


def test_the_partial_calibration_error_gives_the_models_and_the_reasons(tmp_path):
    from pipelines.common.errors import UserError
    from scattercli.commands.run import check_registration

    report = {"registered": 26, "total": 41, "models": {"first_pass": [26, 17], "second_pass": [26, 15]},
              "mapper": {"reason": "incremental split [26, 17]; the global mapper registered no more (26)"},
              "second_pass": "tried 15 image(s) with 18 registered neighbours, registered 0"}
    (tmp_path / "report.json").write_text(json.dumps(report))
    with pytest.raises(UserError) as caught:
        check_registration(tmp_path)
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"{tmp_path / 'report.json'}: calibrate registered only 26 of 41")
    for part in ("(63% < 90%)", "models [26, 17]", "second pass models [26, 15]", "mapper: incremental split",
                 "second pass: tried 15 image(s)", "--allow-partial"):
        assert part in message, part
    report["registered"] = 37  # 90 %: goes on
    (tmp_path / "report.json").write_text(json.dumps(report))
    check_registration(tmp_path)


def test_run_chain_end_to_end_then_resumes_after_an_interrupt(scene, tmp_path):
    work = tmp_path / "work"
    args = [*CLI, "run", str(scene / "images"), "-o", str(work), "--colmap", str(_sparse(scene)), "--model", "3dgs",
            "--max-steps", "400", "--frames", "4", "--backend", BACKEND,
            "--train-args", "--checkpoint-every 5 --eval-every 0 --sh-degree-interval 50"]
    proc = subprocess.Popen(args, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ckpts = work / "train" / "3dgs" / "ckpts"
    t0 = time.monotonic()
    while not (ckpts.is_dir() and any(ckpts.glob("step-*.pt"))):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() - t0 < 120
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert json.loads((work / "train" / "3dgs" / "manifest.json").read_text())["status"] == "interrupted"
    assert not (work / "render").exists()

    from scattercli.main import cli

    done = CliRunner().invoke(cli, args[len(CLI):])  # the same command again, in this process
    assert done.exit_code == 0, done.output
    assert "resumed from" in done.output and "up to date" in done.output  # calibrate and seed skipped
    report = work / "eval" / "3dgs" / "report.html"
    assert report.is_file() and str(report) in done.output.replace("\n", "")
    manifest = json.loads((work / "train" / "3dgs" / "manifest.json").read_text())
    assert manifest["status"] == "done" and manifest["result"]["steps"] == 400
    assert (work / "render" / "3dgs" / "video.mp4").is_file()
    assert json.loads((work / "eval" / "3dgs" / "metrics.json").read_text())["psnr"] > 10


def test_ground_truth_beside_the_photos_scores_only_an_imported_model(scene, tmp_path):
    from pipelines.common.atomic import write_json
    from pipelines.common.workspace import default_gt_dir

    work = tmp_path / "work"
    record = {"stage": "calibrate", "status": "done", "config": {"images": str(scene / "images"), "colmap": None}}
    write_json(work / "calibrate" / "manifest.json", record)
    gt, note = default_gt_dir(work)
    assert gt is None and "SfM" in note and str(scene / "gt") in note
    record["config"]["colmap"] = str(_sparse(scene))
    write_json(work / "calibrate" / "manifest.json", record)
    assert default_gt_dir(work) == (scene / "gt", None)


def test_eval_scores_the_oracle_where_the_scene_has_its_inscatter(tmp_path):
    """gt_oracle_psnr_surfaces: the photo inverted with the scene's t and S, over the pixels with a surface;
    left out for a scene without gt/inscatter."""
    import cv2
    import torch

    from pipelines.evaluate import _gt_view

    rng = np.random.default_rng(0)
    clean = np.round(rng.uniform(0.1, 0.9, (12, 16, 3)) * 255) / 255
    t = np.full((12, 16, 3), 0.5, np.float32)
    inscatter = np.full((12, 16, 3), 0.3, np.float32)
    depth = np.full((12, 16), 4.0, np.float32)
    depth[:3] = np.inf  # sky rows
    photo = np.round((clean * t + inscatter) * 255) / 255
    gt = tmp_path / "gt"
    for sub in ("clean", "depth", "transmission", "inscatter"):
        (gt / sub).mkdir(parents=True)
    cv2.imwrite(str(gt / "clean" / "v.png"), np.round(clean[..., ::-1] * 255).astype(np.uint8))
    np.save(gt / "depth" / "v.npy", depth)
    np.save(gt / "transmission" / "v.npy", t)
    render = torch.from_numpy(clean * 0 + 0.5).float()
    without = _gt_view(render, depth, gt, "v.png", photo.astype(np.float32))
    assert "gt_oracle_psnr_surfaces" not in without and without["gt_clean_psnr_surfaces"] < 15
    np.save(gt / "inscatter" / "v.npy", inscatter)
    scored = _gt_view(render, depth, gt, "v.png", photo.astype(np.float32))
    # the 8-bit photo's rounding, doubled by 1 / t: about 50 dB, far above the grey render
    assert 45 < scored["gt_oracle_psnr_surfaces"] < 100


def test_psnr_affine_forgives_an_exposure_and_white_balance_change_but_not_structure():
    import torch

    from pipelines.metrics.image import affine_color_fit, psnr, psnr_affine

    rng = np.random.default_rng(0)
    photo = torch.from_numpy(rng.uniform(0.1, 0.8, (24, 32, 3)))
    # A camera's colour change: a 3x3 mix and an offset. The fit undoes it exactly; plain PSNR does not.
    mix = torch.tensor([[1.2, 0.05, 0.0], [0.0, 0.9, 0.1], [0.02, 0.0, 1.1]], dtype=torch.float64)
    shifted = photo @ mix.T + torch.tensor([0.03, -0.02, 0.05], dtype=torch.float64)
    assert psnr(shifted, photo) < 25.0
    assert psnr_affine(shifted, photo) > 80.0
    np.testing.assert_allclose(affine_color_fit(shifted, photo).numpy(), photo.numpy(), atol=1e-6)
    # Noise is not a colour change: the fit can only lower the error a little (it is least squares, so
    # never raise it).
    noisy = photo + torch.from_numpy(rng.normal(0, 0.05, photo.shape))
    assert psnr(noisy, photo) <= psnr_affine(noisy, photo) < psnr(noisy, photo) + 0.5
