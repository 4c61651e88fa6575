"""The train stage end to end on a tiny scene rendered from known Gaussians (no SfM needed).

The scene: random Gaussians in a box, 16 cameras on a ring, 64×48 images rendered with this project's
rasterizer; WORK/calibrate is a PINHOLE COLMAP text model of the true poses, WORK/seed/gaussians_init.ply
the 3DGS initialisation from noisy copies of the true centres.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pipelines.common.atomic import write_json
from pipelines.common.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from pipelines.common.errors import UserError

from pipelines.raster import available_backends

REPO = Path(__file__).resolve().parents[1]
# the native kernel when it builds here (its backward is bitwise repeatable), else the plain-torch twin
BACKEND = "cpu" if "cpu" in available_backends() else "torch"
CLI = [sys.executable, "-m", "scattercli.main"]


def make_workspace(work: Path, *, n_views: int = 16, width: int = 64, height: int = 48, n_gaussians: int = 200,
                   seed: int = 0, backend: str = BACKEND) -> Path:
    """WORK/calibrate and WORK/seed of a scene rendered from known Gaussians (`pipelines.synth.splats`)."""
    from pipelines.synth.splats import splat_workspace

    return splat_workspace(work, n_views=n_views, width=width, height=height, n_gaussians=n_gaussians, seed=seed,
                           backend=backend)


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_workspace(tmp_path_factory.mktemp("scene"))


def import_scene(scene: Path, work: Path) -> Path:
    """WORK/calibrate and WORK/seed of a `synth` scene with its true poses (calibrate --colmap)."""
    for args in (["calibrate", str(scene / "images"), "-o", str(work), "--colmap", str(scene / "sparse" / "0")],
                 ["seed", str(work)]):
        subprocess.run([*CLI, "-q", *args], check=True, env=_env(), timeout=300)
    return work


def _copy_scene(scene: Path, dest: Path) -> Path:
    import shutil

    for part in ("calibrate", "seed"):
        shutil.copytree(scene / part, dest / part)
    return dest


def _cfg(work: Path, **kw):
    from pipelines.model.strategy import DensifyConfig
    from pipelines.train import TrainConfig

    kw.setdefault("densify", DensifyConfig(refine_start=5, refine_stop=40, refine_every=10, reset_every=25))
    base = dict(work=work, max_steps=30, checkpoint_every=10, eval_every=15, log_every=5, sh_degree_interval=10,
                backend=BACKEND)
    base.update(kw)
    return TrainConfig(**base)


def _final_params(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_checkpoint(latest_checkpoint(run_dir / "ckpts"))["model"]["gaussians"]


# ---------------------------------------------------------------- stage behaviour


def test_train_writes_record_metrics_and_ply(scene, tmp_path):
    from pipelines.io.ply import read_gaussian_ply
    from pipelines.train import run

    work = _copy_scene(scene, tmp_path)
    run_dir = run(_cfg(work))
    assert run_dir == work / "train" / "3dgs"
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "done"
    assert set(manifest["inputs"]) == {"gaussians_init", "sparse"}
    assert manifest["config"]["max_steps"] == 30 and manifest["config"]["densify"]["reset_every"] == 25
    assert manifest["outputs"]["checkpoint"] == "ckpts/step-000000030.pt"
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [5, 10, 15, 20, 25, 30]
    assert all({"step", "loss", "num_gaussians"} <= set(r) for r in rows)
    assert [r["step"] for r in rows if "test_psnr" in r] == [15, 30]
    assert rows[-1]["test_psnr"] == pytest.approx(manifest["result"]["test_psnr"])
    assert max(r["num_gaussians"] for r in rows) > rows[0]["num_gaussians"]  # densification ran
    ply = read_gaussian_ply(run_dir / "point_cloud.ply")
    assert ply.sh_rest.shape[1:] == (15, 3) and len(ply) == rows[-1]["num_gaussians"]
    # only the newest keep_checkpoints (3) checkpoints stay
    assert [s for s, _ in list_checkpoints(run_dir / "ckpts")] == [10, 20, 30]


def test_checkpoint_holds_everything_and_loads_weights_only(scene, tmp_path):
    from pipelines.train import run

    run_dir = run(_cfg(_copy_scene(scene, tmp_path), max_steps=10, densify=None))
    path = latest_checkpoint(run_dir / "ckpts")
    data = torch.load(path, weights_only=True)
    assert data["format_version"] == 1 and data["step"] == 10
    assert {"model", "optimizer", "scheduler", "strategy_state", "rng_states", "config"} <= set(data)
    assert {"torch", "numpy", "python", "sampler", "densify"} <= set(data["rng_states"])
    assert set(data["strategy_state"]) == {"grad2d", "count", "max_radii"}
    assert [g["name"] for g in data["optimizer"]["param_groups"]] == [
        "means", "sh_dc", "sh_rest", "opacity_logits", "log_scales", "quats", "background"]
    assert not list((run_dir / "ckpts").glob(".*tmp"))


def test_learning_improves_test_psnr(scene, tmp_path):
    from pipelines.model.strategy import DensifyConfig
    from pipelines.train import run

    run_dir = run(_cfg(_copy_scene(scene, tmp_path), max_steps=80, eval_every=10,
                       densify=DensifyConfig(enabled=False)))
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    psnrs = [r["test_psnr"] for r in rows if "test_psnr" in r]
    assert psnrs[-1] > psnrs[0] + 1.0, psnrs


def test_skip_force_and_unfinished(scene, tmp_path, capsys):
    from pipelines.train import run

    work = _copy_scene(scene, tmp_path)
    run_dir = run(_cfg(work, max_steps=10, densify=None))
    stamp = (run_dir / "point_cloud.ply").stat().st_mtime_ns
    capsys.readouterr()
    run(_cfg(work, max_steps=10, densify=None))
    assert "up to date, skipped" in capsys.readouterr().err
    assert (run_dir / "point_cloud.ply").stat().st_mtime_ns == stamp
    run(_cfg(work, max_steps=10, densify=None, force=True))
    assert (run_dir / "point_cloud.ply").stat().st_mtime_ns != stamp
    # an unfinished run: the user must choose
    manifest = json.loads((run_dir / "manifest.json").read_text())
    write_json(run_dir / "manifest.json", {**manifest, "status": "running"})
    with pytest.raises(UserError, match="--resume .* --force"):
        run(_cfg(work, max_steps=10, densify=None))
    with pytest.raises(UserError, match="cannot resume.*max_steps"):
        run(_cfg(work, max_steps=12, densify=None, resume=True))


def test_same_command_same_numbers(scene, tmp_path):
    from pipelines.train import run

    work = _copy_scene(scene, tmp_path)
    a = run(_cfg(work, run_name="a"))
    b = run(_cfg(work, run_name="b"))
    pa, pb = _final_params(a), _final_params(b)
    for name in pa:
        assert torch.equal(pa[name], pb[name]), name
    strip = lambda p: [{k: v for k, v in json.loads(l).items() if k != "elapsed_s"} for l in p.read_text().splitlines()]
    assert strip(a / "metrics.jsonl") == strip(b / "metrics.jsonl")


def test_nan_stops_with_step_and_keeps_last_good_checkpoint(scene, tmp_path):
    from pipelines.train import run

    work = _copy_scene(scene, tmp_path)
    with pytest.raises(UserError, match=r"non-finite loss at step 25; last good checkpoint .*step-000000020\.pt"):
        run(_cfg(work, fail_at_step=25))
    run_dir = work / "train" / "3dgs"
    assert latest_checkpoint(run_dir / "ckpts").name == "step-000000020.pt"
    assert load_checkpoint(run_dir / "ckpts" / "step-000000020.pt")["step"] == 20
    assert json.loads((run_dir / "manifest.json").read_text())["status"] == "failed"
    # the hook is not part of the compared config: resuming without it finishes the run, as if never stopped
    run(_cfg(work, resume=True))
    reference = run(_cfg(work, run_name="ref"))
    for name, value in _final_params(reference).items():
        assert torch.equal(_final_params(run_dir)[name], value), name


# ---------------------------------------------------------------- interruption through the CLI


def _cli_args(work: Path, *extra: str) -> list[str]:
    return [*CLI, "train", str(work), "--max-steps", "300", "--checkpoint-every", "20", "--eval-every", "100",
            "--backend", BACKEND, "--refine-start", "10", "--refine-stop", "200", "--refine-every", "20",
            "--reset-every", "100", "--sh-degree-interval", "50", "--num-threads", "1", *extra]


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "120"}


def _wait_for_checkpoint(proc: subprocess.Popen, ckpts: Path, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not list_checkpoints(ckpts):
        assert proc.poll() is None, "training ended before its first checkpoint"
        assert time.monotonic() - t0 < timeout, "no checkpoint appeared"
        time.sleep(0.01)


@pytest.fixture(scope="module")
def uninterrupted(scene, tmp_path_factory) -> dict[str, torch.Tensor]:
    work = _copy_scene(scene, tmp_path_factory.mktemp("ref"))
    subprocess.run(_cli_args(work), check=True, env=_env(), capture_output=True, timeout=600)
    return _final_params(work / "train" / "3dgs")


def test_sigkill_then_resume_matches_uninterrupted_run(scene, tmp_path, uninterrupted):
    work = _copy_scene(scene, tmp_path)
    ckpts = work / "train" / "3dgs" / "ckpts"
    proc = subprocess.Popen(_cli_args(work), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _wait_for_checkpoint(proc, ckpts)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    killed_at = list_checkpoints(ckpts)[-1][0]
    assert killed_at < 300, "the run finished before it was killed"
    assert json.loads((work / "train" / "3dgs" / "manifest.json").read_text())["status"] == "running"

    again = subprocess.run(_cli_args(work), env=_env(), capture_output=True, text=True, timeout=600)
    assert again.returncode == 2 and "--resume" in again.stderr
    done = subprocess.run(_cli_args(work, "--resume"), env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert f"resumed from step-{killed_at:09d}.pt" in done.stderr
    final = _final_params(work / "train" / "3dgs")
    for name, value in uninterrupted.items():
        assert torch.equal(final[name], value), name
    rows = [json.loads(line) for line in (work / "train" / "3dgs" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(10, 301, 10))  # no duplicated or missing rows


def test_ctrl_c_writes_checkpoint_and_exits_cleanly(scene, tmp_path, uninterrupted):
    work = _copy_scene(scene, tmp_path)
    run_dir = work / "train" / "3dgs"
    proc = subprocess.Popen(_cli_args(work), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_checkpoint(proc, run_dir / "ckpts")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    error_lines = [line for line in err.splitlines() if "error" in line or "Traceback" in line]
    assert len(error_lines) == 1 and "interrupted at step" in error_lines[0], err
    step = int(error_lines[0].split("interrupted at step ")[1].split(";")[0])
    assert latest_checkpoint(run_dir / "ckpts").name == f"step-{step:09d}.pt"
    assert json.loads((run_dir / "manifest.json").read_text())["status"] == "interrupted"
    done = subprocess.run(_cli_args(work, "--resume"), env=_env(), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    final = _final_params(run_dir)
    for name, value in uninterrupted.items():
        assert torch.equal(final[name], value), name


def test_poisoned_learning_rate_stops_at_step_one(scene, tmp_path):
    from pipelines.model.gaussians import GaussianLearningRates
    from pipelines.train import run

    work = _copy_scene(scene, tmp_path)
    with pytest.raises(UserError, match="non-finite parameters at step 1; no checkpoint was written yet"):
        run(_cfg(work, learning_rates=GaussianLearningRates(opacity=float("inf"))))


def test_backend_cuda_without_cuda_fails_before_writing(scene, tmp_path):
    import torch

    from pipelines.train import run

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    work = _copy_scene(scene, tmp_path)
    with pytest.raises(UserError, match="--backend cuda: no CUDA device"):
        run(_cfg(work, max_steps=5, backend="cuda"))
    assert not (work / "train").exists()


@pytest.mark.cuda
@pytest.mark.skipif("cuda" not in available_backends(), reason="needs a CUDA device and gsplat")
def test_cuda_training_matches_cpu_training(scene, tmp_path):
    """The same run on gsplat and on the native CPU kernel reaches the same test PSNR (within 0.5 dB)."""
    from pipelines.train import run

    results = {}
    for backend in ("cpu", "cuda"):
        run_dir = run(_cfg(_copy_scene(scene, tmp_path / backend), max_steps=60, backend=backend))
        manifest = json.loads((run_dir / "manifest.json").read_text())
        results[backend] = manifest["result"]["test_psnr"]
    assert abs(results["cpu"] - results["cuda"]) < 0.5, results


def test_max_minutes_stops_like_a_finished_run_and_cpu_budget_is_the_default(scene, tmp_path):
    from pipelines.train import BUDGETS, TrainConfig, resolve, run

    work = _copy_scene(scene, tmp_path)
    run_dir = run(_cfg(work, max_steps=5000, max_minutes=1e-4))  # 6 ms: stops after its first steps
    manifest = json.loads((run_dir / "manifest.json").read_text())
    result = manifest["result"]
    assert manifest["status"] == "done" and result["stopped_by"] == "max_minutes"
    assert 1 <= result["steps"] < 5000 and result["test_psnr"] is not None and result["train_s"] >= 0.006
    assert latest_checkpoint(run_dir / "ckpts").name == f"step-{result['steps']:09d}.pt"
    with pytest.raises(UserError, match="--max-minutes"):
        run(_cfg(_copy_scene(scene, tmp_path / "b"), max_minutes=0.0))
    if not torch.cuda.is_available():
        cfg = resolve(TrainConfig(work=work))
        assert cfg.max_steps == BUDGETS["cpu"].max_steps == 3000
        assert cfg.densify.max_gaussians == BUDGETS["cpu"].max_gaussians == 50_000
        assert cfg.densify.refine_stop == 1500  # the 3DGS schedule compressed to 3000 steps
