"""benchmarks/device_check.sh, the GPU machine's one prepared check, run here where it can be: its wheel
list, its install step, and its fallbacks without CUDA and without time."""

from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest
import torch

from .test_train import REPO, make_workspace

SCRIPT = REPO / "benchmarks" / "device_check.sh"
WHEELS = REPO / "benchmarks" / "device_wheels.txt"


def _norm(name: str) -> str:
    return name.lower().replace("_", "-").replace(".", "-")


def _wheel_list() -> tuple[dict[str, str], set[str]]:
    """({name: version} of the pinned wheels, the names the device image already has)."""
    pins, image = {}, set()
    for line in WHEELS.read_text().splitlines():
        if line.startswith("# DEVICE_IMAGE:"):
            image = {_norm(n) for n in line.split(":", 1)[1].split()}
        elif line.strip() and not line.startswith("#"):
            name, version = line.strip().split("==")
            pins[_norm(name)] = version
    return pins, image


def test_the_wheel_list_is_what_the_device_image_lacks():
    """Every runtime dependency of the project (and the cuda extra) is either in the device image or pinned in
    the list, except open3d (seed runs at `prepare` time), OpenCV's contrib build (the image's
    opencv-python-headless is the same cv2 for what the code calls), viser (the viewer does not run in the
    device check, and nothing else imports it) and rawpy (RAW photos are developed by calibrate, which the
    device check does not run; pipelines/io/raw.py imports it inside its decoder only)."""
    from packaging.requirements import Requirement

    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    needed = {_norm(Requirement(r).name) for r in project["dependencies"] + project["optional-dependencies"]["cuda"]}
    pins, image = _wheel_list()
    assert image and pins
    left_here = {"open3d", "open3d-cpu", "opencv-contrib-python-headless", "viser", "rawpy"}
    assert needed - image - left_here == set(pins)
    assert "opencv-python-headless" in image  # what stands in for the contrib build there
    source = b"".join(p.read_bytes() for p in REPO.glob("pipelines/**/*.py"))
    assert not any(module in source for module in (b"ximgproc", b"xphoto", b"xfeatures2d", b"cv2.face"))
    importers = sorted(p.relative_to(REPO).as_posix() for p in REPO.glob("pipelines/**/*.py")
                       if b"import viser" in p.read_bytes() or b"from viser" in p.read_bytes())
    assert importers == ["pipelines/view.py"]
    raw_importers = sorted(p.relative_to(REPO).as_posix() for p in REPO.glob("pipelines/**/*.py")
                           if b"import rawpy" in p.read_bytes())
    assert raw_importers == ["pipelines/io/raw.py"]
    assert b"\nimport rawpy" not in (REPO / "pipelines/io/raw.py").read_bytes()  # not at module level


def _pypi_reachable() -> bool:
    probe = subprocess.run([sys.executable, "-m", "pip", "index", "versions", "plyfile"], capture_output=True,
                           text=True, timeout=60)
    return probe.returncode == 0 and "plyfile" in probe.stdout


def test_the_wheel_list_resolves_for_python_312_on_x86_64(tmp_path):
    """pip resolves the pinned wheels for CPython 3.12 / manylinux x86_64 (the GPU machine), and everything they
    require is in the list or in the device image (pip's report: metadata only, no wheel is downloaded)."""
    from packaging.markers import default_environment
    from packaging.requirements import Requirement

    if not _pypi_reachable():
        pytest.skip("PyPI is not reachable from here")
    pins, image = _wheel_list()
    report = tmp_path / "report.json"
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--dry-run", "--ignore-installed", "--no-deps", "--only-binary=:all:",
         "--python-version", "3.12", "--implementation", "cp", "--platform", "manylinux_2_28_x86_64",
         "--platform", "manylinux_2_17_x86_64", "--platform", "manylinux2014_x86_64", "--target", str(tmp_path / "t"),
         "--report", str(report), "-q", *(f"{n}=={v}" for n, v in pins.items())],
        capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    items = json.loads(report.read_text())["install"]
    assert {_norm(i["metadata"]["name"]): i["metadata"]["version"] for i in items} == pins
    env = {**default_environment(), "python_version": "3.12", "python_full_version": "3.12.3",
           "sys_platform": "linux", "platform_machine": "x86_64", "extra": ""}
    for item in items:
        assert item["download_info"]["url"].endswith(".whl")
        for spec in item["metadata"].get("requires_dist", []):
            req = Requirement(spec)
            if req.marker is None or req.marker.evaluate(env):
                assert _norm(req.name) in set(pins) | image, (item["metadata"]["name"], spec)


def _wheel(folder: Path, name: str, tag: str, module: str) -> Path:
    """A minimal valid wheel holding ``module.py``."""
    dist = f"{name}-1.0"
    files = {f"{module}.py": b"VALUE = 42\n",
             f"{dist}.dist-info/METADATA": f"Metadata-Version: 2.1\nName: {name}\nVersion: 1.0\n".encode(),
             f"{dist}.dist-info/WHEEL": f"Wheel-Version: 1.0\nGenerator: test\nRoot-Is-Purelib: true\nTag: {tag}\n".encode()}
    record = []
    for path, data in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(data).digest()).rstrip(b"=").decode()
        record.append(f"{path},sha256={digest},{len(data)}")
    record.append(f"{dist}.dist-info/RECORD,,")
    files[f"{dist}.dist-info/RECORD"] = ("\n".join(record) + "\n").encode()
    path = folder / f"{name}-1.0-{tag}.whl"
    with zipfile.ZipFile(path, "w") as z:
        for name_, data in files.items():
            z.writestr(name_, data)
    return path


def _run_check(tmp_path: Path, **env: str) -> tuple[subprocess.CompletedProcess, dict]:
    out = tmp_path / "out"
    full = {**{k: v for k, v in os.environ.items() if k not in ("OUT", "RANK", "WORLD_SIZE")},
            "PYTHON": sys.executable, "OUT": str(out), "DEVICE_DIR": str(tmp_path / "dev"), **env}
    done = subprocess.run(["bash", str(SCRIPT)], env=full, capture_output=True, text=True, timeout=600)
    return done, json.loads((out / "device_check.json").read_text())


@pytest.mark.skipif(torch.cuda.is_available(), reason="with CUDA the script does the real GPU check")
def test_without_cuda_the_script_installs_skips_the_gpu_steps_and_trains_on_the_cpu(tmp_path):
    dev = tmp_path / "dev"
    (dev / "wheels").mkdir(parents=True)
    _wheel(dev / "wheels", "scatter_probe", "py3-none-any", "scatter_probe")
    _wheel(dev / "wheels", "old_probe", "cp27-cp27mu-manylinux1_x86_64", "old_probe")  # fits no Python 3
    work = make_workspace(tmp_path / "scene")
    shutil.copytree(work, dev / "work-fog")
    done, summary = _run_check(tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    steps = summary["steps"]
    assert summary["ok"] and summary["cuda"] is False and summary["total_s"] < 570
    assert steps["env"]["status"] == "ok" and "cuda False" in steps["env"]["note"]
    install = steps["install"]
    assert install["status"] == "ok" and "installed 1 wheel(s)" in install["note"]
    assert "not for this interpreter: old_probe-1.0-cp27-cp27mu-manylinux1_x86_64.whl" in install["note"]
    site = Path(install["note"].split(" into ")[1].split(";")[0])
    assert (site / "scatter_probe.py").read_text() == "VALUE = 42\n" and not (site / "old_probe.py").exists()
    shutil.rmtree(site)
    assert steps["native"]["status"] == "ok" and "cpu" in steps["native"]["note"]
    for name in ("gsplat", "tests", "bench_cuda"):
        assert steps[name] == {"status": "skipped", "seconds": 0, "note": "no CUDA device"}, name
    for model in ("3dgs", "hybrid"):
        assert steps[f"train_{model}"]["status"] == "ok"
        run = summary[f"train_{model}"]
        assert run["status"] == "done" and run["steps"] == 20 and run["test_psnr"] > 5, run
    assert json.loads(done.stdout.strip().splitlines()[-1])["ok"] is True


def test_without_wheels_or_work_folder_it_says_how_to_prepare(tmp_path):
    done, summary = _run_check(tmp_path)
    assert done.returncode == 1  # the install step failed: nothing to install
    steps = summary["steps"]
    assert steps["install"]["status"] == "failed(3)" and "run: benchmarks/device_check.sh prepare" in steps["install"]["note"]
    assert steps["train_3dgs"]["status"] == "skipped" and "prepare" in steps["train_3dgs"]["note"]
    assert summary["ok"] is False


def test_out_of_time_every_step_is_skipped_and_the_summary_still_written(tmp_path):
    done, summary = _run_check(tmp_path, DEVICE_CHECK_BUDGET_S="5")
    assert all(s["status"] == "skipped" for s in summary["steps"].values()), summary
    assert summary["steps"]["env"]["note"] == "out of time (budget 5s)"
    assert done.returncode == 0 and summary["ok"] and summary["out_of_time"] == ["env", "install", "native"]
