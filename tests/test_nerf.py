"""`--model nerf`: the NeRF baseline's maths, training on a sample scene, render/eval, and exact resume."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines.common.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from pipelines.model.nerf import composite, positional_encoding, sample_pdf, stratified_depths
from pipelines.scene.rays import RaySampler, image_pixels, pixel_rays

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "sample_data" / "fog"
CLI = [sys.executable, "-m", "scattercli.main"]
# a small network, so that the CPU trains it in seconds (the maths is the default's)
SMALL = ["--ray-batch", "256", "--nerf-width", "32", "--nerf-depth", "4", "--nerf-samples", "24",
         "--nerf-fine-samples", "24"]


# ---------------------------------------------------------------- the maths


def test_positional_encoding_is_x_then_sines_then_cosines():
    x = torch.tensor([[0.25, -0.5, 1.0]])
    out = positional_encoding(x, 2)
    angles = [math.pi * s * v for s in (1, 2) for v in (0.25, -0.5, 1.0)]
    expected = [0.25, -0.5, 1.0] + [math.sin(a) for a in angles] + [math.cos(a) for a in angles]
    assert out.shape == (1, 15)
    assert torch.allclose(out[0], torch.tensor(expected), atol=1e-6)
    assert torch.equal(positional_encoding(x, 0), x)


def test_composite_of_a_homogeneous_medium_is_beer_lambert():
    near, far = torch.tensor([1.0, 2.0]), torch.tensor([5.0, 3.0])
    t = stratified_depths(near, far, 16, perturb=True)
    assert bool((t >= near[:, None]).all() and (t <= far[:, None]).all())
    assert bool((t[:, 1:] > t[:, :-1]).all())
    sigma, norm = 0.7, torch.tensor([1.0, 1.3])  # ‖d‖ > 1: a ray off the optical axis travels farther per unit z
    weights, colour = composite(t, far, torch.full_like(t, sigma), torch.full((*t.shape, 3), 0.4), norm)
    expected = 1 - torch.exp(-sigma * (far - t[:, 0]) * norm)  # the whole ray after its first sample
    assert torch.allclose(weights.sum(-1), expected, atol=1e-6)
    assert torch.allclose(colour, 0.4 * expected[:, None], atol=1e-6)


def test_sample_pdf_puts_samples_where_the_weight_is():
    edges = torch.linspace(0, 4, 5).expand(3, 5).contiguous()
    weights = torch.tensor([[0.0, 0.0, 1.0, 0.0], [1.0, 1.0, 1.0, 1.0], [0.0, 0.0, 0.0, 1.0]])
    samples = sample_pdf(edges, weights, 64, perturb=False)
    assert samples.shape == (3, 64)
    assert bool((samples[:, 1:] >= samples[:, :-1]).all())
    assert float(((samples[0] >= 2) & (samples[0] <= 3)).float().mean()) > 0.99
    assert float(((samples[2] >= 3) & (samples[2] <= 4)).float().mean()) > 0.99
    # a uniform pdf gives evenly spaced depths
    assert torch.allclose(samples[1], torch.linspace(4 / 128, 4 - 4 / 128, 64), atol=1e-3)
    random = sample_pdf(edges, weights, 256, perturb=True)
    assert float(((random[0] >= 2) & (random[0] <= 3)).float().mean()) > 0.99


def test_pixel_rays_reach_their_pixel_at_z_depth_t():
    from scipy.spatial.transform import Rotation

    rot = torch.tensor(Rotation.from_euler("xyz", [0.3, -0.2, 0.9]).as_matrix(), dtype=torch.float32)
    from pipelines.raster import Camera

    viewmat = torch.eye(4)
    viewmat[:3, :3], viewmat[:3, 3] = rot, torch.tensor([0.5, -1.0, 2.0])
    K = torch.tensor([[80.0, 0, 33.0], [0, 75.0, 21.0], [0, 0, 1]])
    pixels = image_pixels(64, 48)
    assert pixels.shape == (64 * 48, 2) and torch.equal(pixels[1], torch.tensor([1.5, 0.5]))
    origins, dirs = pixel_rays(Camera(viewmat=viewmat, K=K, width=64, height=48), pixels)
    points = origins + 2.5 * dirs
    cam = points @ rot.T + viewmat[:3, 3]
    assert torch.allclose(cam[:, 2], torch.full((len(pixels),), 2.5), atol=1e-5)
    projected = (cam[:, :2] / cam[:, 2:]) * torch.tensor([80.0, 75.0]) + torch.tensor([33.0, 21.0])
    assert torch.allclose(projected, pixels, atol=1e-3)


def test_ray_sampler_covers_every_view_and_resumes_exactly():
    sampler = RaySampler([3, 5, 9], [(4, 3), (8, 2), (5, 5)], batch=4000, seed=7)
    views, pixels = sampler.next()
    assert set(views.tolist()) == {3, 5, 9} and bool((views[1:] >= views[:-1]).all())
    for v, (w, h) in ((3, (4, 3)), (5, (8, 2)), (9, (5, 5))):
        px = pixels[views == v]
        assert int(px[:, 0].max()) == w - 1 and int(px[:, 1].max()) == h - 1 and int(px.min()) == 0
    # uniform over pixels: view 9 holds 25 of the 53 pixels
    assert abs(float((views == 9).float().mean()) - 25 / 53) < 0.03
    state = sampler.state_dict()
    a = sampler.next()
    sampler.load_state_dict(state)
    b = sampler.next()
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])


# ---------------------------------------------------------------- training on the fog sample


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "120"}


def _cli(*args: str, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    done = subprocess.run([*CLI, *args], env=_env(), capture_output=True, text=True, timeout=timeout)
    if check:
        assert done.returncode == 0, done.stderr
    return done


@pytest.fixture(scope="module")
def fog(tmp_path_factory) -> Path:
    """The fog sample imported with its true poses, seeded."""
    if not (SAMPLE / "images").is_dir():
        pytest.skip("sample_data/fog is not in this checkout")
    work = tmp_path_factory.mktemp("nerf-fog")
    _cli("calibrate", str(SAMPLE / "images"), "-o", str(work), "--colmap", str(SAMPLE / "sparse" / "0"))
    _cli("seed", str(work))
    return work


def _train_args(work: Path, *extra: str) -> list[str]:
    return ["train", str(work), "--model", "nerf", "--downscale", "4", "--backend", "cpu", "--num-threads", "1",
            *SMALL, *extra]


@pytest.fixture(scope="module")
def trained(fog) -> Path:
    _cli(*_train_args(fog, "--max-steps", "300", "--eval-every", "100", "--checkpoint-every", "100"))
    return fog / "train" / "nerf"


def test_nerf_learns_the_sample_scene(trained):
    rows = [json.loads(line) for line in (trained / "metrics.jsonl").read_text().splitlines()]
    tests = [(r["step"], r["test_psnr"]) for r in rows if r.get("test_psnr") is not None]
    assert [s for s, _ in tests] == [100, 200, 300]
    assert tests[-1][1] > tests[0][1] + 0.3, tests  # test PSNR rises over the run
    # and well above the best flat image: the training views' mean colour, scored on the test views
    from pipelines.metrics import psnr
    from pipelines.scene.dataset import load_dataset

    dataset = load_dataset(trained.parent.parent / "calibrate", downscale=4)
    mean = np.mean([dataset.images[i].reshape(-1, 3).mean(0) for i in dataset.split("train")], axis=0)
    flat = np.mean([psnr(torch.from_numpy(np.broadcast_to(mean, dataset.images[i].shape).copy()),
                         torch.from_numpy(dataset.images[i])) for i in dataset.split("test")])
    assert tests[-1][1] > flat + 2.0, (tests, flat)
    coarse = [r["loss_coarse"] for r in rows]
    assert coarse[-1] < coarse[0]  # the coarse network learns too (its loss is logged)
    manifest = json.loads((trained / "manifest.json").read_text())
    assert manifest["status"] == "done" and manifest["config"]["model_options"]["ray_batch"] == 256
    assert manifest["config"]["densify"]["enabled"] is False  # no Gaussians, no density control
    assert "point_cloud" not in manifest["outputs"] and not (trained / "point_cloud.ply").exists()
    ckpt = load_checkpoint(latest_checkpoint(trained / "ckpts"))  # weights_only load
    assert set(ckpt["model"]) == {"coarse", "fine", "background"}


def test_nerf_depth_is_finite_and_inside_the_bounds(trained):
    from pipelines.scene.views import camera_from_view
    from pipelines.train import load_run

    model, dataset, _, _ = load_run(trained)
    view = dataset.views[dataset.split("test")[0]]
    camera = camera_from_view(view)
    with torch.no_grad():
        out = model.render(camera, components=True)
    near, far = model.bounds(camera)
    depth, alpha = out.depth[..., 0], out.alpha[..., 0]
    assert out.rgb.shape == (view.height, view.width, 3) and bool(torch.isfinite(out.rgb).all())
    assert bool(torch.isfinite(depth).all())
    hit = alpha > 0.5
    assert float(hit.float().mean()) > 0.5  # a foggy scene: nearly every ray ends in something
    assert bool((depth[hit] >= near).all() and (depth[hit] <= far).all())
    assert torch.equal(out.clean, out.rgb) and float(out.medium.abs().max()) == 0  # clear air
    # single pixels (what eval reads at the anchors of non-test views) are the image's values
    pixels = torch.tensor([[0, 0], [5, 3], [view.width - 1, view.height - 1], [7, 7]])
    clean, z = model.render_pixels(camera, pixels)
    assert torch.allclose(clean, out.clean[pixels[:, 1], pixels[:, 0]], atol=1e-5)
    assert torch.allclose(z, depth[pixels[:, 1], pixels[:, 0]], rtol=1e-5, atol=1e-5)


def test_render_and_eval_take_a_nerf(trained):
    work = trained.parent.parent
    _cli("render", str(work), "--run", "nerf", "--path", "none", "--backend", "cpu")
    out = work / "render" / "nerf" / "test"
    names = sorted(p.stem for p in (out / "rgb").glob("*.png"))
    assert names and names == sorted(p.stem for p in (out / "depth").glob("*.npy"))
    assert not (work / "render" / "nerf" / "point_cloud.ply").exists()
    depth = np.load(out / "depth" / f"{names[0]}.npy")
    assert np.isfinite(depth).all() and (depth > 0).mean() > 0.5
    _cli("eval", str(work), "--run", "nerf", "--no-lpips", "--backend", "cpu")
    metrics = json.loads((work / "eval" / "nerf" / "metrics.json").read_text())
    final = json.loads((trained / "manifest.json").read_text())["result"]["test_psnr"]
    assert metrics["psnr"] == pytest.approx(final, abs=1e-3)  # the same renders the training loop scored
    assert metrics["color_var"] > 0 and metrics["depth_var"] > 0


def test_the_viewer_shows_a_nerf_as_render_writes_it(trained):
    """`view` renders a NeRF through the same frame function: a test camera gives render's PNG, and a
    browser camera at a new pose and a wide window gives a picture; a model without a medium offers
    rgb and depth."""
    import cv2

    from pipelines.model.frames import display
    from pipelines.scene.views import camera_from_view
    from pipelines.view import Scene, ViewConfig, Viewer

    from .test_view import _free_port

    work = trained.parent.parent
    _cli("render", str(work), "--run", "nerf", "--path", "none", "--backend", "cpu")  # skipped when up to date
    scene = Scene(ViewConfig(work=work, run_name="nerf", backend="cpu"))
    view = scene.dataset.views[scene.dataset.split("test")[0]]
    written = cv2.imread(str(work / "render" / "nerf" / "test" / "rgb" / f"{Path(view.name).stem}.png"))[..., ::-1]
    assert np.array_equal(display(scene.frame(camera_from_view(view)), "rgb"), written)
    c2w = np.linalg.inv(np.asarray(view.cam_from_world, dtype=np.float64))
    c2w[:3, 3] -= 0.1 * c2w[:3, 2] * scene.dataset.scene_radius  # a step back
    frame = scene.frame(scene.camera(c2w, 0.9, 16 / 9, scale=0.25))
    assert frame["rgb"].shape[1] > frame["rgb"].shape[0] and frame["rgb"].std() > 0.01
    assert display(frame, "depth").shape == frame["rgb"].shape
    viewer = Viewer(scene, "127.0.0.1", _free_port(), work / "view")
    try:
        assert viewer.mode.options == ("rgb", "depth") and viewer.blend.disabled
    finally:
        viewer.stop()


def test_options_of_nerf_refused_for_other_models(fog):
    done = _cli("train", str(fog), "--model", "3dgs", "--ray-batch", "64", check=False)
    assert done.returncode == 2 and "--ray-batch" in done.stderr and "Traceback" not in done.stderr


def test_sigkill_then_resume_is_exact(fog, tmp_path):
    import shutil

    for part in ("calibrate", "seed"):
        shutil.copytree(fog / part, tmp_path / part)
    args = _train_args(tmp_path, "--max-steps", "60", "--checkpoint-every", "10", "--eval-every", "0",
                       "--run", "killed")
    proc = subprocess.Popen([*CLI, *args], env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpts = tmp_path / "train" / "killed" / "ckpts"
    while not list_checkpoints(ckpts):
        assert proc.poll() is None, "training ended before its first checkpoint"
        try:
            proc.wait(timeout=0.05)
        except subprocess.TimeoutExpired:
            pass
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    killed_at = list_checkpoints(ckpts)[-1][0]
    assert killed_at < 60, "the run finished before it was killed"
    done = _cli(*args, "--resume")
    assert f"resumed from step-{killed_at:09d}.pt" in done.stderr
    reference = _cli(*_train_args(tmp_path, "--max-steps", "60", "--checkpoint-every", "10", "--eval-every", "0",
                                  "--run", "whole"))
    assert reference.returncode == 0
    a = load_checkpoint(latest_checkpoint(ckpts))["model"]
    b = load_checkpoint(latest_checkpoint(tmp_path / "train" / "whole" / "ckpts"))["model"]
    for net in ("coarse", "fine"):
        for name, value in b[net].items():
            assert torch.equal(a[net][name], value), (net, name)
    assert torch.equal(a["background"], b["background"])
