"""The one adapter between scatter-recon and pycolmap: its model classes, its database, its calls run in a
worker thread, and importing or undistorting a model.

Conventions, fixed here: poses are COLMAP's ``cam_from_world`` (world-to-camera), camera axes are
OpenCV's (x right, y down, z forward), pixel (0, 0) is the *corner* of the top-left pixel (so the centre
of pixel (i, j) is at (j + 0.5, i + 0.5)), as in COLMAP.
"""

from __future__ import annotations

import shutil
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common.console import console
from ..common.errors import UserError

MODEL_FILES = ("cameras", "images", "points3D")
PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


def model_format(sparse_dir: Path) -> str:
    """'bin' or 'txt', or a UserError naming the missing files."""
    sparse_dir = Path(sparse_dir)
    if not sparse_dir.is_dir():
        raise UserError("COLMAP model folder not found", sparse_dir)
    for ext in ("bin", "txt"):
        if all((sparse_dir / f"{name}.{ext}").is_file() for name in MODEL_FILES):
            return ext
    have = sorted(p.name for p in sparse_dir.iterdir() if p.is_file())
    missing_bin = [f"{n}.bin" for n in MODEL_FILES if not (sparse_dir / f"{n}.bin").is_file()]
    missing_txt = [f"{n}.txt" for n in MODEL_FILES if not (sparse_dir / f"{n}.txt").is_file()]
    missing = missing_bin if len(missing_bin) <= len(missing_txt) else missing_txt
    raise UserError(
        f"incomplete COLMAP model: missing {', '.join(missing)} (found: {', '.join(have) or 'nothing'})",
        sparse_dir,
    )


def read_model(sparse_dir: Path):
    """Read a COLMAP model (bin or txt) with pycolmap; any failure is a one-line UserError."""
    import pycolmap

    sparse_dir = Path(sparse_dir)
    fmt = model_format(sparse_dir)
    try:
        rec = pycolmap.Reconstruction()
        if fmt == "bin":
            rec.read_binary(str(sparse_dir))
        else:
            rec.read_text(str(sparse_dir))
    except Exception as exc:  # pycolmap raises RuntimeError/ValueError with multi-line text
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"unreadable COLMAP {fmt} model ({first})", sparse_dir) from None
    if rec.num_images() == 0:
        raise UserError("COLMAP model holds no images", sparse_dir)
    return rec


def cam_from_world(image) -> np.ndarray:
    """[4, 4] world-to-camera matrix of a pycolmap image (a method in pycolmap ≥ 3.12, a property before)."""
    pose = image.cam_from_world
    if callable(pose):
        pose = pose()
    mat = np.eye(4)
    mat[:3, :4] = np.asarray(pose.matrix(), dtype=np.float64)
    return mat


def is_registered(image) -> bool:
    has_pose = getattr(image, "has_pose", None)
    if has_pose is None:
        return bool(getattr(image, "registered", True))
    return bool(has_pose() if callable(has_pose) else has_pose)


def intrinsics(camera) -> np.ndarray:
    """[3, 3] K of a pinhole-type camera (PINHOLE or SIMPLE_PINHOLE)."""
    if camera.model_name not in PINHOLE_MODELS:
        raise ValueError(f"camera {camera.camera_id} is {camera.model_name}, not a pinhole model")
    K = np.asarray(camera.calibration_matrix(), dtype=np.float64)
    return K


@dataclass(frozen=True)
class View:
    """One registered image of a pinhole model."""

    name: str
    image_id: int
    K: np.ndarray  # [3, 3]
    cam_from_world: np.ndarray  # [4, 4]
    width: int
    height: int

    @property
    def center(self) -> np.ndarray:  # [3] camera centre in world coordinates
        R, t = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -R.T @ t


def views(rec) -> list[View]:
    """Registered images of a pinhole model, sorted by name."""
    out = []
    for image_id, image in rec.images.items():
        if not is_registered(image):
            continue
        cam = rec.cameras[image.camera_id]
        out.append(
            View(
                name=image.name,
                image_id=int(image_id),
                K=intrinsics(cam),
                cam_from_world=cam_from_world(image),
                width=int(cam.width),
                height=int(cam.height),
            )
        )
    return sorted(out, key=lambda v: v.name)


def camera_centers(rec) -> dict[str, np.ndarray]:
    """Image name → camera centre (world) for every registered image."""
    out = {}
    for image in rec.images.values():
        if is_registered(image):
            T = cam_from_world(image)
            out[image.name] = -T[:3, :3].T @ T[:3, 3]
    return out


def scene_normalization(centers: np.ndarray) -> dict[str, object]:
    """Centre and radius of the camera centres (radius = max distance from their mean)."""
    centers = np.asarray(centers, dtype=np.float64).reshape(-1, 3)
    center = centers.mean(axis=0)
    dists = np.linalg.norm(centers - center, axis=1)
    radius = float(dists.max()) if len(dists) else 1.0
    return {"center": center.tolist(), "radius": radius if radius > 0 else 1.0, "mean_distance": float(dists.mean())}


def umeyama_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity (s, R, t) with dst ≈ s·R·src + t (Umeyama 1991)."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var_s = (xs**2).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t


def centre_alignment_errors(est: dict[str, np.ndarray], ref: dict[str, np.ndarray], radius: float) -> np.ndarray:
    """Per-camera centre errors after a similarity alignment (Umeyama) of ``est`` onto ``ref``, over ``radius``.

    Only the names both have are compared.
    """
    names = sorted(set(est) & set(ref))
    A = np.array([est[n] for n in names])
    B = np.array([ref[n] for n in names])
    s, R, t = umeyama_similarity(A, B)
    err = np.linalg.norm((s * (R @ A.T)).T + t - B, axis=1)
    return err / radius


# ---- running pycolmap, its database, importing and undistorting a model, statistics ----


def is_pinhole(rec) -> bool:
    """Whether every camera of the model is already undistorted (PINHOLE or SIMPLE_PINHOLE)."""
    return {cam.model_name for cam in rec.cameras.values()} <= set(PINHOLE_MODELS)


def check_model_images(rec, names: list[str], image_dir: Path, model_dir: Path) -> None:
    """A one-line UserError when the model registers images that are not in the folder."""
    registered = [im.name for im in rec.images.values() if is_registered(im)]
    missing = sorted(set(registered) - set(names))
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise UserError(f"model names {len(missing)} image(s) not in {image_dir}: {shown}", model_dir)


def open_database(database: Path):
    """pycolmap's own Database (never Python's sqlite3: two SQLite copies in one process corrupt the file)."""
    import pycolmap

    return pycolmap.Database.open(str(database))


def in_worker(call, poll=None, interval: float = 0.25, seed: int = 0, cancellable: bool = False):
    """Run a GIL-releasing pycolmap call in a worker thread; the main thread polls for progress.

    ``call(token)`` gets a pycolmap CancellationToken: on Ctrl-C the token is cancelled (``cancellable``
    calls only), the worker is waited for, and KeyboardInterrupt propagates (the stage's staging folder
    is discarded).
    COLMAP's random generator is per thread, so the worker seeds its own with ``seed``.
    """
    import pycolmap

    token = pycolmap.CancellationToken()
    result: dict = {}
    began = threading.Event()

    def target() -> None:
        began.set()
        try:
            pycolmap.set_random_seed(seed)
            result["value"] = call(token)
        except BaseException as exc:  # re-raised in the caller's thread
            result["error"] = exc

    # Not a daemon: Python ends daemon threads at exit in the middle of their C++ frames, which aborts
    # the process; an ordinary thread is waited for.
    worker = threading.Thread(target=target, name="pycolmap", daemon=False)
    try:
        worker.start()  # a Ctrl-C can land inside start(), after the thread exists
        while worker.is_alive():
            worker.join(interval)
            if poll is not None:
                poll()
    except KeyboardInterrupt:
        # Wait for pycolmap to wind down before the stage deletes its staging folder. Cancelling
        # feature extraction aborts the process (pycolmap 4.2), so only mapping, which can take
        # minutes, is cancelled; extraction and matching run in short chunks.
        if cancellable:
            token.cancel()
        began.wait(2.0)
        while worker.is_alive():
            try:
                worker.join(0.5)
            except KeyboardInterrupt:
                pass
        raise
    if "error" in result:
        raise result["error"]
    return result.get("value")


def copy_pinhole(rec, image_dir: Path, staging: Path) -> None:
    """Already undistorted: copy the images and write the model as PINHOLE (SIMPLE_PINHOLE f → fx = fy = f)."""
    import pycolmap

    for cam in rec.cameras.values():
        if cam.model_name == "SIMPLE_PINHOLE":
            f, cx, cy = cam.params
            cam.model = pycolmap.CameraModelId.PINHOLE
            cam.params = [f, f, cx, cy]
    (staging / "images").mkdir()
    for image in rec.images.values():
        if is_registered(image):
            target = staging / "images" / image.name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(Path(image_dir) / image.name, target)
    (staging / "sparse").mkdir()
    rec.write_binary(str(staging / "sparse"))


def undistort(model_dir: Path, image_dir: Path, staging: Path) -> None:
    import pycolmap

    out = staging / ".undistort"
    with console.status("undistorting images to PINHOLE"):
        in_worker(lambda _token: pycolmap.undistort_images(out, model_dir, image_dir))
    shutil.move(str(out / "images"), staging / "images")
    shutil.move(str(out / "sparse"), staging / "sparse")
    shutil.rmtree(out)


def model_statistics(rec, names: list[str]) -> dict:
    registered = sorted(im.name for im in rec.images.values() if is_registered(im))
    reg_set = set(registered)
    return {
        "registered": len(registered),
        "total": len(names),
        "unregistered": [n for n in names if n not in reg_set],
        "num_points3D": int(rec.num_points3D()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0,
        "cameras": {int(cid): {"model": cam.model_name, "width": int(cam.width), "height": int(cam.height)}
                    for cid, cam in rec.cameras.items()},
    }


def normalization(sparse_dir: Path) -> dict:
    rec = read_model(sparse_dir)
    centers = np.array(list(camera_centers(rec).values()))
    return scene_normalization(centers)
