"""`train --model hybrid`: the shared loop with a medium (issue #7), on the tiny scene of test_train,
seen through a synthetic homogeneous fog so that the medium has something to explain."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from pipelines.common.checkpoint import latest_checkpoint, load_checkpoint
from pipelines.common.errors import UserError

from .test_train import BACKEND, CLI, _copy_scene, _env, import_scene, make_workspace

FOG_SIGMA = 0.12
FOG_AIRLIGHT = np.array([0.7, 0.72, 0.76])


@pytest.fixture(scope="module")
def foggy_scene(tmp_path_factory) -> Path:
    """test_train's scene, its images re-rendered with a homogeneous fog: I = J t + A (1 − t), t = e^{−σ z}."""
    import cv2

    from pipelines.scene.views import camera_from_view
    from pipelines.raster import GaussianParams, rasterize
    from pipelines.scene.dataset import load_dataset

    work = make_workspace(tmp_path_factory.mktemp("fog"))
    rng = np.random.default_rng(0)  # the same draws as make_workspace's scene
    means = rng.uniform(-0.8, 0.8, (200, 3))
    colours = rng.uniform(0.1, 0.9, (200, 3))
    gt = GaussianParams(
        means=torch.tensor(means, dtype=torch.float32),
        quats=torch.tensor(rng.standard_normal((200, 4)), dtype=torch.float32),
        scales=torch.tensor(rng.uniform(0.04, 0.12, (200, 3)), dtype=torch.float32),
        opacities=torch.full((200,), 0.8))
    dataset = load_dataset(work / "calibrate")
    for view in dataset.views:
        cam = camera_from_view(view)
        dist = torch.tensor(np.linalg.norm(means - view.center, axis=1), dtype=torch.float32)[:, None]
        tau = torch.exp(-FOG_SIGMA * dist)
        airlight = torch.tensor(FOG_AIRLIGHT, dtype=torch.float32)
        with torch.no_grad():
            out = rasterize(gt, cam, tau * torch.tensor(colours, dtype=torch.float32) + (1 - tau) * airlight,
                            backend=BACKEND)
            rgb = out.colors + (1 - out.alpha) * airlight
        image = (rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(work / "calibrate" / "images" / view.name), image[:, :, ::-1])
    return work


def _cfg(work: Path, **kw):
    from pipelines.model.hybrid import HybridOptions
    from pipelines.model.strategy import DensifyConfig
    from pipelines.train import TrainConfig

    kw.setdefault("densify", DensifyConfig(refine_start=5, refine_stop=40, refine_every=10, reset_every=25))
    if kw.get("model", "hybrid") == "hybrid":
        kw.setdefault("model_options", HybridOptions(resolution=8, samples=16))
    base = dict(work=work, model="hybrid", max_steps=30, checkpoint_every=10, eval_every=15, log_every=5,
                sh_degree_interval=10, backend=BACKEND)
    base.update(kw)
    return TrainConfig(**base)


def _final(run_dir: Path) -> dict:
    return load_checkpoint(latest_checkpoint(run_dir / "ckpts"))["model"]


def _assert_same(a: dict, b: dict) -> None:
    for name, value in a["gaussians"].items():
        assert torch.equal(b["gaussians"][name], value), name
    for name, value in a["medium"]["params"].items():
        assert torch.equal(b["medium"]["params"][name], value), name


def test_hybrid_writes_medium_record_metrics_and_checkpoint(foggy_scene, tmp_path):
    from pipelines.train import run

    work = _copy_scene(foggy_scene, tmp_path)
    run_dir = run(_cfg(work))
    assert run_dir == work / "train" / "hybrid"
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "done"
    medium_cfg = manifest["config"]["model_options"]
    assert medium_cfg["kind"] == "fog" and medium_cfg["tv_weight"] > 0 and medium_cfg["lr"] == 5e-4
    assert manifest["outputs"]["medium"] == "medium.json"
    info = json.loads((run_dir / "medium.json").read_text())
    assert info["medium"] == "fog" and len(info["airlight"]) == 3
    assert all(0 < a <= 1.5 for a in info["airlight"])
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for row in rows:
        assert len(row["airlight"]) == 3 and 0 < row["mean_transmission"] <= 1
        assert row["loss_medium_tv"] >= 0 and row["loss"] >= row["loss_photo"]
    assert rows[-1]["test_psnr"] is not None
    ckpt = load_checkpoint(latest_checkpoint(run_dir / "ckpts"))
    assert ckpt["model_name"] == "hybrid"
    assert set(ckpt["model"]["medium"]["params"]) == {"grid", "log_sigma_scale", "height_rate", "log_ambient",
                                                      "log_sun", "sun_dir", "background_logit"}
    names = [g["name"] for g in ckpt["optimizer"]["param_groups"]]
    assert {"medium_grid", "medium_scale", "medium_lights", "medium_far"} <= set(names)


def test_medium_learns_and_is_not_a_constant(foggy_scene, tmp_path):
    """The medium's parameters move under the photometric loss (its gradient reaches them)."""
    from pipelines.train import run

    work = _copy_scene(foggy_scene, tmp_path)
    run_dir = run(_cfg(work, checkpoint_every=1, keep_checkpoints=0, max_steps=12))
    first = load_checkpoint(run_dir / "ckpts" / "step-000000001.pt")["model"]["medium"]["params"]
    last = _final(run_dir)["medium"]["params"]
    assert float((first["grid"] - last["grid"]).abs().max()) > 1e-4
    assert float((first["log_ambient"] - last["log_ambient"]).abs().max()) > 1e-5


def test_hybrid_nan_stop_then_resume_equals_uninterrupted(foggy_scene, tmp_path):
    from pipelines.train import run

    work = _copy_scene(foggy_scene, tmp_path)
    with pytest.raises(UserError, match=r"non-finite loss at step 25; last good checkpoint .*step-000000020\.pt"):
        run(_cfg(work, fail_at_step=25))
    run(_cfg(work, resume=True))
    reference = run(_cfg(work, run_name="ref"))
    _assert_same(_final(reference), _final(work / "train" / "hybrid"))
    strip = lambda p: [{k: v for k, v in json.loads(l).items() if k != "elapsed_s"} for l in p.read_text().splitlines()]
    assert strip(reference / "metrics.jsonl") == strip(work / "train" / "hybrid" / "metrics.jsonl")


def test_water_medium_and_exact_evaluation_train(foggy_scene, tmp_path):
    from pipelines.model.hybrid import HybridOptions
    from pipelines.train import run

    work = _copy_scene(foggy_scene, tmp_path)
    run_dir = run(_cfg(work, max_steps=10, model_options=HybridOptions(kind="water", resolution=6, samples=8,
                                                                        evaluation="gaussian")))
    info = json.loads((run_dir / "medium.json").read_text())
    assert info["medium"] == "water" and info["init"]["sigma_back"] is not None
    assert _final(run_dir)["medium"]["params"]["grid"].shape[-1] == 16  # σ_D, σ_B, ρ, SGGX


def test_medium_options_are_refused_for_3dgs(foggy_scene, tmp_path):
    from pipelines.model.full import FullOptions
    from pipelines.model.hybrid import HybridOptions
    from pipelines.train import run

    with pytest.raises(UserError, match="--model 3dgs takes SplatOptions, got HybridOptions"):
        run(_cfg(_copy_scene(foggy_scene, tmp_path), model="3dgs", model_options=HybridOptions()))
    with pytest.raises(UserError, match="--model hybrid takes HybridOptions, got FullOptions"):
        run(_cfg(_copy_scene(foggy_scene, tmp_path / "c"), model_options=FullOptions()))
    with pytest.raises(UserError, match="--medium-eval"):
        run(_cfg(_copy_scene(foggy_scene, tmp_path / "b"), model_options=HybridOptions(evaluation="nope")))


def test_cli_trains_hybrid_water_and_rejects_medium_for_3dgs(foggy_scene, tmp_path):
    work = _copy_scene(foggy_scene, tmp_path)
    base = [*CLI, "train", str(work), "--max-steps", "6", "--eval-every", "0", "--backend", BACKEND,
            "--num-threads", "1", "--medium-grid", "6", "--medium-samples", "8"]
    done = subprocess.run([*base, "--model", "hybrid", "--medium", "water"], env=_env(), capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert json.loads((work / "train" / "hybrid" / "medium.json").read_text())["medium"] == "water"
    bad = subprocess.run([*base, "--model", "3dgs"], env=_env(), capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "--model 3dgs does not take --medium-grid (it applies to hybrid, full)" in bad.stderr
    assert "Traceback" not in bad.stderr


def _synth_workspace(root: Path, preset: str, **medium) -> Path:
    """A small `synth` scene (12 views of 96×72, its SfM points and true poses imported) and its seed."""
    from pipelines.synthesize import SynthConfig, run as synth

    scene = synth(SynthConfig(out=root / "scene", preset=preset, views=12, size=(96, 72), **medium))
    return import_scene(scene, root / "work")


def test_medium_stays_empty_in_clear_air_and_stays_in_fog(tmp_path):
    """The default start (the SfM tracks' colours over distance) and 150 default steps: in clear air the
    medium starts all but empty and does not grow (measured: extinction 1.9e-4 -> 1.3e-4 per unit, mean
    transmission 0.998); in a homogeneous fog of 0.1 it starts near the truth and stays (0.11 -> 0.088,
    transmission 0.35-0.42). Scenes without SfM points start from haze-lines, and there clear air can keep a
    veil of the scene's mean colour (docs/results.md)."""
    from pipelines.model.hybrid import HybridOptions
    from pipelines.train import TrainConfig, run

    found = {}
    for preset, medium in (("clear", {}), ("fog", dict(density=0.1, height_scale=1e6, sun_scatter=0.0,
                                                       airlight=(0.8, 0.8, 0.82)))):
        work = _synth_workspace(tmp_path / preset, preset, **medium)
        run_dir = run(TrainConfig(work=work, model="hybrid", max_steps=150, seed=0, eval_every=0, log_every=50,
                                  checkpoint_every=150, backend=BACKEND, model_options=HybridOptions(kind="fog")))
        info = json.loads((run_dir / "medium.json").read_text())
        rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
        assert info["init"]["source"] == "tracks"
        found[preset] = (float(np.mean(info["init"]["sigma"])), float(np.mean(info["mean_sigma_direct"])),
                         rows[-1]["mean_transmission"])
    (clear_start, clear_end, clear_t), (fog_start, fog_end, fog_t) = found["clear"], found["fog"]
    assert clear_start < 2e-3 and clear_end <= clear_start and clear_t > 0.99, found
    assert fog_start == pytest.approx(0.1, rel=0.2) and fog_end > 100 * clear_end and fog_t < 0.6, found


def test_colour_hold_slows_only_the_colours_and_only_at_first():
    from pipelines.train.session import ExponentialDecay

    params = {name: torch.nn.Parameter(torch.zeros(1)) for name in ("means", "sh_dc", "grid")}
    groups = [{"name": "means", "params": [params["means"]], "lr": 1e-3, "lr_final": 1e-4},
              {"name": "sh_dc", "params": [params["sh_dc"]], "lr": 2e-3, "hold_steps": 100, "hold_scale": 0.1},
              {"name": "grid", "params": [params["grid"]], "lr": 5e-4, "lr_final": 5e-5}]
    optimizer = torch.optim.Adam(groups, lr=0.0)
    decay = ExponentialDecay(optimizer, max_steps=1000)
    decay.set_step(0)
    assert [g["lr"] for g in optimizer.param_groups] == pytest.approx([1e-3, 2e-4, 5e-4])
    decay.set_step(99)
    assert optimizer.param_groups[1]["lr"] == pytest.approx(2e-4)
    decay.set_step(100)
    assert optimizer.param_groups[1]["lr"] == pytest.approx(2e-3)
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-3 * 0.1 ** 0.1)


def test_the_hybrid_model_holds_its_colours_when_asked():
    from pipelines.model.gaussians import GaussianLearningRates
    from pipelines.model.hybrid import HybridModel, HybridOptions
    from pipelines.model.medium import MediumField, MediumInit

    n = 4
    raw = {"means": torch.zeros(n, 3), "sh_dc": torch.zeros(n, 3), "sh_rest": torch.zeros(n, 15, 3),
           "opacity_logits": torch.zeros(n), "log_scales": torch.zeros(n, 3), "quats": torch.ones(n, 4)}
    init = MediumInit((0.7, 0.7, 0.7), (0.1,) * 3)

    def groups(options: HybridOptions) -> dict[str, dict]:
        field = MediumField("fog", np.zeros(3), np.ones(3), 4, 1.0, init)
        model = HybridModel(dict(raw), 1.0, GaussianLearningRates(), field, options, init)
        return {g["name"]: g for g in model.param_groups()}

    held = groups(HybridOptions(colour_hold=50))
    assert {name for name, g in held.items() if g.get("hold_steps")} == {"sh_dc", "sh_rest"}
    assert held["sh_dc"]["hold_steps"] == 50 and held["sh_dc"]["hold_scale"] == pytest.approx(0.1)
    assert not any(g.get("hold_steps") for g in groups(HybridOptions()).values())
    with pytest.raises(ValueError, match="colour-hold"):
        HybridOptions(colour_hold=-1).check()


def test_native_medium_trains_like_its_torch_twin(foggy_scene, tmp_path):
    """Issue 24: 20 steps with the native medium kernels against the same 20 with the plain-torch twin.
    Stated tolerance: every logged loss within 1e-4 relative, the test PSNR within 0.01 dB, the Gaussians and
    the medium's lights within 1e-4 (parameters of order one), its extinction and albedo grid within 1e-3 (a
    tenth of the 20 × 5e-4 that Adam can move a grid node in this run; measured: 9e-5). The float32 sums run in
    another order, so not bit for bit. Left out of the parameter check: the SGGX rotation channels and the
    sun direction, whose gradient is zero analytically while the microflakes are isotropic (the start): there
    both kernels give rounding noise, which Adam (eps 1e-15) turns into steps of its learning rate whatever
    the noise's size, so the two runs differ there by up to steps × lr in both directions alike."""
    from dataclasses import replace

    from pipelines.model.hybrid import HybridOptions
    from pipelines.train import run

    work = _copy_scene(foggy_scene, tmp_path)
    runs = {}
    for kernel in ("native", "torch"):
        options = replace(HybridOptions(resolution=8, samples=16), kernel=kernel)
        runs[kernel] = run(_cfg(work, run_name=kernel, max_steps=20, model_options=options))
    rows = {k: [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()] for k, d in runs.items()}
    assert len(rows["native"]) == len(rows["torch"]) >= 4
    for a, b in zip(rows["native"], rows["torch"]):
        assert a["num_gaussians"] == b["num_gaussians"]
        assert abs(a["loss"] - b["loss"]) <= 1e-4 * abs(b["loss"]), (a["step"], a["loss"], b["loss"])
    manifests = {k: json.loads((d / "manifest.json").read_text()) for k, d in runs.items()}
    assert abs(manifests["native"]["result"]["test_psnr"] - manifests["torch"]["result"]["test_psnr"]) < 0.01
    assert manifests["native"]["config"]["model_options"]["kernel"] == "native"
    native, twin = _final(runs["native"]), _final(runs["torch"])
    for name, value in twin["gaussians"].items():
        torch.testing.assert_close(native["gaussians"][name], value, rtol=0, atol=1e-4, msg=name)
    a, b = native["medium"]["params"], twin["medium"]["params"]
    torch.testing.assert_close(a["grid"][..., :6], b["grid"][..., :6], rtol=0, atol=1e-3)  # fog: σ, albedo
    for name in ("log_sigma_scale", "log_ambient", "log_sun", "background_logit"):
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=1e-4, msg=name)


def test_what_no_gaussian_covers_looks_in_the_clean_render_as_in_the_photo(foggy_scene):
    """--clean-far photo: the clean image of a ray that passes every Gaussian is the far radiance A_∞ the photo
    shows there (the sky only as far as the medium lets it be seen), where --clean-far sky shows the far
    colour itself; covered pixels differ by exactly their residual transmittance times the difference."""
    from dataclasses import replace

    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model.hybrid import HybridOptions
    from pipelines.scene.dataset import load_dataset
    from pipelines.scene.views import camera_from_view
    from pipelines.train.config import model_spec, resolve

    dataset = load_dataset(foggy_scene / "calibrate")
    seed = read_gaussian_ply(foggy_scene / "seed" / "gaussians_init.ply")
    camera = camera_from_view(dataset.views[1])
    renders = {}
    for far in ("sky", "photo"):
        cfg = resolve(_cfg(foggy_scene, model_options=HybridOptions(resolution=8, samples=16, clean_far=far)))
        model = model_spec("hybrid").build(seed, dataset, cfg)
        with torch.no_grad():
            renders[far] = model.render(camera, sh_degree=0, backend=BACKEND, components=True)
        bg = model.medium.background
    sky, photo = renders["sky"], renders["photo"]
    far_radiance, _ = photo.medium_view.background()
    residual = 1 - photo.alpha
    assert torch.allclose(photo.clean - sky.clean, residual * (far_radiance - bg), atol=1e-6)
    uncovered = residual[..., 0] > 0.999
    assert uncovered.any() and (residual[..., 0] < 0.5).any()
    assert torch.allclose(photo.clean[uncovered], photo.rgb[uncovered], atol=2e-3)  # no medium to take off
    assert not torch.allclose(sky.clean[uncovered], sky.rgb[uncovered], atol=2e-3)
    with pytest.raises(ValueError, match="clean-far"):
        replace(HybridOptions(), clean_far="black").check()
