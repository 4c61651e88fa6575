"""Shared fixtures. Real test data lives in ../shared/data (never copied here); tests skip without it."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]

# Under pytest-xdist (`make test` runs two workers), the cores are shared out between the workers, and
# the processes the tests start inherit the same share, so that threads never outnumber the cores.
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _share = str(max(1, (os.cpu_count() or 1) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])))
    os.environ.setdefault("OMP_NUM_THREADS", _share)
    import torch

    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
SHARED = Path(os.environ.get("SCATTER_RECON_SHARED", REPO.parent / "shared"))
DATA = SHARED / "data"


def need_shared(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared test data not present: {path}")
    return path


def make_synthetic(root: Path, *, frames: int = 8, pinhole: bool = True, seed: int = 1) -> dict[str, Path]:
    """A pycolmap.synthesize_dataset scene with rendered images: root/images, root/gt_bin, root/gt_txt."""
    import pycolmap

    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs = 1
    opts.num_cameras_per_rig = 1
    opts.num_frames_per_rig = frames
    opts.num_points3D = 300
    opts.num_points2D_without_point3D = 0
    if pinhole:
        opts.camera_model_id = pycolmap.CameraModelId.PINHOLE
        opts.camera_params = [1280.0, 1280.0, 512.0, 384.0]
    pycolmap.set_random_seed(seed)
    rec = pycolmap.synthesize_dataset(opts)
    images = root / "images"
    images.mkdir(parents=True)
    pycolmap.synthesize_images(pycolmap.SyntheticImageOptions(), rec, str(images))
    (root / "gt_bin").mkdir()
    (root / "gt_txt").mkdir()
    rec.write_binary(str(root / "gt_bin"))
    rec.write_text(str(root / "gt_txt"))
    return {"images": images, "bin": root / "gt_bin", "txt": root / "gt_txt"}


@pytest.fixture(scope="session")
def synthetic_pinhole(tmp_path_factory) -> dict[str, Path]:
    return make_synthetic(tmp_path_factory.mktemp("synthetic_pinhole"), pinhole=True)


@pytest.fixture(scope="session")
def synthetic_radial(tmp_path_factory) -> dict[str, Path]:
    return make_synthetic(tmp_path_factory.mktemp("synthetic_radial"), pinhole=False, seed=2)


def centre_alignment_error(est: dict[str, np.ndarray], ref: dict[str, np.ndarray], radius: float) -> float:
    """Max camera-centre error after a similarity alignment, as a fraction of ``radius``."""
    from pipelines.scene.colmap import centre_alignment_errors

    return float(centre_alignment_errors(est, ref, radius).max())


def assert_clean_failure(result, *fragments: str, work: Path | None = None) -> None:
    """A CliRunner result that failed with one line, no traceback, naming ``fragments``."""
    assert result.exit_code == 2, (result.exit_code, result.output)
    text = result.output.strip()
    assert "Traceback" not in text, text
    error_lines = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(error_lines) == 1, text
    for fragment in fragments:
        assert fragment in error_lines[0], (fragment, error_lines[0])
    if work is not None and work.exists():
        leftovers = [p for p in work.rglob("*") if ".staging-" in p.name or p.name == "manifest.json"]
        assert not leftovers, leftovers


@pytest.fixture(autouse=True)
def _default_verbosity():
    """The console is process-wide; a test that ran the CLI with -q must not silence the next one."""
    from pipelines.common.console import set_verbosity

    set_verbosity(0)
    yield
    set_verbosity(0)


# The longest files first: with `--dist loadfile` each file runs on one worker, so a long file that is
# handed out last would leave the other worker idle at the end.
_LONGEST_FIRST = ("test_quality.py", "test_calibrate.py", "test_train.py", "test_nerf.py", "test_dehaze.py")


def pytest_collection_modifyitems(config, items):
    def rank(item) -> int:
        name = Path(str(item.fspath)).name
        return _LONGEST_FIRST.index(name) if name in _LONGEST_FIRST else len(_LONGEST_FIRST)

    items.sort(key=rank)  # stable: the order inside a file is kept
