"""Camera poses from the files other tools ship with a scene, and back: LLFF's ``poses_bounds.npy`` and
nerfstudio / instant-ngp's ``transforms.json``.

Everything is turned into COLMAP's convention (pipelines.scene.colmap): world-to-camera poses, OpenCV
camera axes (x right, y down, z forward). The two conventions read here:

    LLFF      N × 17 float array; row i = a 3 × 5 matrix [R | t | hwf] flattened row-major, then near, far.
              R's columns are the camera's axes in the world, in LLFF's order [down, right, backwards];
              t is the camera centre; hwf = (height, width, focal) of the images the poses were made for.
              Image i is the i-th image file of the folder, sorted by name. The principal point is the
              image centre.
    nerfstudio  {"frames": [{"file_path", "transform_matrix"}, ...], intrinsics}; transform_matrix is
              camera-to-world with OpenGL camera axes (x right, y up, z backwards); intrinsics
              fl_x fl_y cx cy w h (at the top or per frame) or camera_angle_x (and _y), distortion
              k1 k2 p1 p2 (an OPENCV camera) when present, else a PINHOLE one.

So, with C = the camera centre and x, y, z the OpenCV camera axes as world vectors:
LLFF's R = [y, x, −z] and nerfstudio's rotation = [x, −y, −z].

The imported poses have no 3-D points, and the seed stage needs them: `triangulate` extracts SIFT,
matches, and has pycolmap triangulate the tracks with the poses and intrinsics held fixed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..common import atomic
from ..common.errors import UserError

# Per-axis sign change between OpenCV and OpenGL camera axes (y and z flip), and the column order
# LLFF's rotation has in terms of OpenCV's axes.
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0])
DISTORTION_KEYS = ("k1", "k2", "p1", "p2")


@dataclass(frozen=True)
class PosedImage:
    """One image with its camera, in COLMAP's convention."""

    name: str  # the file's name in the image folder
    model: str  # COLMAP camera model: PINHOLE or OPENCV
    width: int
    height: int
    params: tuple[float, ...]  # COLMAP's parameter order for ``model``
    cam_from_world: np.ndarray  # [4, 4]


# ------------------------------------------------------------------------------------------ helpers


def _pose(c2w_rotation_cv: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """[4, 4] world-to-camera from a camera-to-world rotation (OpenCV axes as columns) and centre."""
    R = np.asarray(c2w_rotation_cv, np.float64)
    T = np.eye(4)
    T[:3, :3] = R.T
    T[:3, 3] = -R.T @ np.asarray(centre, np.float64)
    return T


def _camera_to_world(cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation with the OpenCV axes as columns, centre) of a [4, 4] world-to-camera matrix."""
    R = np.asarray(cam_from_world, np.float64)[:3, :3]
    t = np.asarray(cam_from_world, np.float64)[:3, 3]
    return R.T, -R.T @ t


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) from the file's header; a UserError naming the file when it is no image."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as image:
            return int(image.width), int(image.height)
    except (OSError, UnidentifiedImageError):
        raise UserError("cannot be read as an image", path) from None


def _orthonormal(R: np.ndarray, what: str, source: Path) -> None:
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise UserError(f"{what}: the rotation is not orthonormal and right-handed", source)


# ------------------------------------------------------------------------------------------ LLFF


def read_llff(path: Path, image_dir: Path, names: list[str]) -> tuple[list[PosedImage], dict]:
    """The poses of ``poses_bounds.npy`` for the sorted image files ``names`` of ``image_dir``.

    Intrinsics are scaled from hwf to the images' own size (an ``images_4/`` folder holds images a
    quarter of hwf's size). Returns the images and a record for the report (bounds, scale).
    """
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise UserError("LLFF pose file not found", path) from None
    except (ValueError, OSError) as exc:
        raise UserError(f"not a numpy .npy file ({exc})", path) from None
    if data.ndim != 2 or data.shape[1] != 17 or not np.issubdtype(data.dtype, np.number):
        raise UserError(f"LLFF poses must be an N×17 array, got shape {data.shape}", path)
    if len(data) != len(names):
        raise UserError(f"{len(data)} poses for {len(names)} images in {image_dir} (LLFF pairs the i-th row "
                        "with the i-th image by name)", path)
    data = data.astype(np.float64)
    if not np.isfinite(data).all():
        raise UserError("LLFF poses hold NaN or infinite values", path)
    width, height = image_size(Path(image_dir) / names[0])
    out, scales = [], set()
    for i, (name, row) in enumerate(zip(names, data)):
        m = row[:15].reshape(3, 5)
        h, w, f = m[:, 4]
        if min(h, w, f) <= 0:
            raise UserError(f"row {i}: height, width and focal must be positive, got {h:g}, {w:g}, {f:g}", path)
        sx, sy = width / w, height / h
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise UserError(f"row {i}: hwf {h:g}×{w:g} is not the aspect ratio of {name} ({height}×{width})", path)
        # LLFF's columns are [down, right, backwards]: OpenCV's x is the 2nd, y the 1st, z the negated 3rd.
        down, right, back = m[:, 0], m[:, 1], m[:, 2]
        rotation = np.stack([right, down, -back], axis=1)
        _orthonormal(rotation, f"row {i}", path)
        focal = f * sx
        out.append(PosedImage(name=name, model="PINHOLE", width=width, height=height,
                              params=(focal, focal, width / 2.0, height / 2.0),
                              cam_from_world=_pose(rotation, m[:, 3])))
        scales.add(round(sx, 6))
    record = {"format": "llff", "source": str(path.resolve()), "poses": len(data),
              "intrinsics_scale": sorted(scales), "near_far": [float(data[:, 15].min()), float(data[:, 16].max())]}
    return out, record


def write_llff(path: Path, images: list[PosedImage], bounds: np.ndarray | None = None) -> Path:
    """``poses_bounds.npy`` for ``images`` (written in their order: give them sorted by name).

    LLFF has one focal length and the principal point at the centre; a camera that differs is refused.
    ``bounds`` is [N, 2] near/far per image (default 0.1 and 100).
    """
    rows = []
    for k, image in enumerate(images):
        fx, fy, cx, cy = image.params[:4]
        if image.model != "PINHOLE" or abs(fx - fy) > 1e-9 * fx or abs(cx - image.width / 2) > 1e-9 \
                or abs(cy - image.height / 2) > 1e-9:
            raise ValueError(f"{image.name}: LLFF holds one focal length and a centred principal point only")
        rotation, centre = _camera_to_world(image.cam_from_world)
        x, y, z = rotation.T
        m = np.column_stack([y, x, -z, centre, [image.height, image.width, fx]])
        near_far = (0.1, 100.0) if bounds is None else tuple(bounds[k])
        rows.append(np.concatenate([m.reshape(-1), near_far]))
    with atomic.atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as fh:
            np.save(fh, np.array(rows, dtype=np.float64))
    return Path(path)


# ------------------------------------------------------------------------------------------ nerfstudio


def _match_name(file_path: str, names: list[str], source: Path) -> str:
    """The image of the folder a frame's file_path names: by file name, else by stem (instant-ngp leaves
    the extension out)."""
    base = Path(file_path).name
    if base in names:
        return base
    same_stem = [n for n in names if Path(n).stem == base or Path(n).stem == Path(base).stem]
    if len(same_stem) == 1:
        return same_stem[0]
    if not same_stem:
        raise UserError(f"frame {file_path!r} names no image of the folder", source)
    raise UserError(f"frame {file_path!r} matches {len(same_stem)} images of the folder ({', '.join(same_stem)})",
                    source)


def _intrinsics(frame: dict, top: dict, width: int, height: int, source: Path) -> tuple[str, tuple[float, ...]]:
    """(COLMAP model, params) of one frame: its own keys first, then the file's top level."""

    def get(key: str):
        value = frame.get(key, top.get(key))
        return None if value is None else float(value)

    w, h = get("w"), get("h")
    sx = 1.0 if w is None else width / w
    sy = 1.0 if h is None else height / h
    fx, fy = get("fl_x"), get("fl_y")
    if fx is None:
        angle_x = get("camera_angle_x")
        if angle_x is None:
            raise UserError("no focal length: give fl_x (and fl_y) or camera_angle_x", source)
        fx = 0.5 * (width / sx) / math.tan(0.5 * angle_x)
    if fy is None:
        angle_y = get("camera_angle_y")
        fy = fx if angle_y is None else 0.5 * (height / sy) / math.tan(0.5 * angle_y)
    cx = get("cx")
    cy = get("cy")
    cx = width / sx / 2.0 if cx is None else cx
    cy = height / sy / 2.0 if cy is None else cy
    pinhole = (fx * sx, fy * sy, cx * sx, cy * sy)
    model = frame.get("camera_model", top.get("camera_model"))
    if model not in (None, "OPENCV", "PINHOLE"):
        raise UserError(f"camera_model {model!r} is not supported (OPENCV or PINHOLE)", source)
    distortion = [get(k) or 0.0 for k in DISTORTION_KEYS]
    if any(distortion):
        return "OPENCV", pinhole + tuple(distortion)
    return "PINHOLE", pinhole


def read_transforms(path: Path, image_dir: Path, names: list[str]) -> tuple[list[PosedImage], dict]:
    """The poses of a nerfstudio / instant-ngp ``transforms.json`` for the images of ``image_dir``.

    Frames are matched to the folder's images by file name (or stem); images without a frame are left
    out of the model, and a frame without an image is a UserError.
    """
    path = Path(path)
    doc = atomic.read_json(path)
    frames = doc.get("frames") if isinstance(doc, dict) else None
    if not isinstance(frames, list) or not frames:
        raise UserError("no frames: a transforms.json holds a non-empty \"frames\" list", path)
    sizes: dict[str, tuple[int, int]] = {}
    out, seen = [], set()
    for k, frame in enumerate(frames):
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise UserError(f"frame {k}: needs file_path and transform_matrix", path)
        name = _match_name(str(frame["file_path"]), names, path)
        if name in seen:
            raise UserError(f"two frames name {name}", path)
        seen.add(name)
        c2w = np.asarray(frame["transform_matrix"], dtype=np.float64)
        if c2w.shape not in ((4, 4), (3, 4)) or not np.isfinite(c2w).all():
            raise UserError(f"frame {k} ({name}): transform_matrix must be a finite 4×4 matrix", path)
        rotation = c2w[:3, :3] @ _GL_FROM_CV  # OpenGL camera axes to OpenCV's: flip y and z
        _orthonormal(rotation, f"frame {k} ({name})", path)
        if name not in sizes:
            sizes[name] = image_size(Path(image_dir) / name)
        width, height = sizes[name]
        model, params = _intrinsics(frame, doc, width, height, path)
        out.append(PosedImage(name=name, model=model, width=width, height=height, params=params,
                              cam_from_world=_pose(rotation, c2w[:3, 3])))
    out.sort(key=lambda image: image.name)
    record = {"format": "nerfstudio", "source": str(path.resolve()), "poses": len(out),
              "images_without_pose": [n for n in names if n not in seen]}
    return out, record


def transforms_document(images: list[PosedImage], file_paths: dict[str, str], *, ply_file_path: str | None = None,
                        test_names: list[str] | None = None) -> dict:
    """A nerfstudio ``transforms.json`` document: per-frame intrinsics (so cameras may differ),
    camera-to-world in OpenGL axes, ``file_path`` from ``file_paths`` (name → path relative to the file)."""
    frames = []
    for image in images:
        rotation, centre = _camera_to_world(image.cam_from_world)
        c2w = np.eye(4)
        c2w[:3, :3] = rotation @ _GL_FROM_CV
        c2w[:3, 3] = centre
        fx, fy, cx, cy = image.params[:4]
        frame = {"file_path": file_paths[image.name], "transform_matrix": c2w.tolist(),
                 "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": image.width, "h": image.height,
                 "camera_model": image.model}
        if image.model == "OPENCV":
            frame.update(dict(zip(DISTORTION_KEYS, image.params[4:8])))
        frames.append(frame)
    doc: dict = {"camera_model": "OPENCV" if any(i.model == "OPENCV" for i in images) else "PINHOLE",
                 "frames": frames}
    if ply_file_path is not None:
        doc["ply_file_path"] = ply_file_path
    if test_names is not None:
        test = set(test_names)
        doc["train_filenames"] = [file_paths[i.name] for i in images if i.name not in test]
        doc["val_filenames"] = doc["test_filenames"] = [file_paths[i.name] for i in images if i.name in test]
    return doc


def write_transforms(path: Path, images: list[PosedImage], file_paths: dict[str, str], **kw) -> Path:
    return atomic.write_json(Path(path), transforms_document(images, file_paths, **kw))


# ------------------------------------------------------------------------------------------ COLMAP


def from_reconstruction(rec) -> list[PosedImage]:
    """The registered images of a pycolmap model, sorted by name (PINHOLE, SIMPLE_PINHOLE as PINHOLE, OPENCV)."""
    from . import colmap as colmap_io

    out = []
    for image in rec.images.values():
        if not colmap_io.is_registered(image):
            continue
        cam = rec.cameras[image.camera_id]
        params = tuple(float(p) for p in cam.params)
        model = cam.model_name
        if model == "SIMPLE_PINHOLE":
            model, params = "PINHOLE", (params[0], params[0], params[1], params[2])
        if model not in ("PINHOLE", "OPENCV"):
            raise ValueError(f"camera {cam.camera_id} is {model}: only PINHOLE and OPENCV are written")
        out.append(PosedImage(name=image.name, model=model, width=int(cam.width), height=int(cam.height),
                              params=params, cam_from_world=colmap_io.cam_from_world(image)))
    return sorted(out, key=lambda i: i.name)


def from_views(views) -> list[PosedImage]:
    """PosedImages of pipelines.scene.colmap.View objects (pinhole cameras), in their order."""
    return [PosedImage(name=v.name, model="PINHOLE", width=int(v.width), height=int(v.height),
                       params=(float(v.K[0, 0]), float(v.K[1, 1]), float(v.K[0, 2]), float(v.K[1, 2])),
                       cam_from_world=np.asarray(v.cam_from_world, np.float64)) for v in views]


def _camera_key(image: PosedImage) -> tuple:
    return (image.model, image.width, image.height, image.params)


def build_reconstruction(images: list[PosedImage], image_ids: dict[str, int], camera_ids: dict[str, int]):
    """A pycolmap Reconstruction of the posed images (no points), with the database's image and camera ids."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    for image in images:
        cid = camera_ids[image.name]
        if not rec.exists_camera(cid):
            rec.add_camera_with_trivial_rig(pycolmap.Camera(model=image.model, width=image.width,
                                                            height=image.height, params=list(image.params),
                                                            camera_id=cid))
    for image in images:
        pose = pycolmap.Rigid3d(np.asarray(image.cam_from_world, np.float64)[:3, :4])
        rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, camera_id=camera_ids[image.name],
                                                        image_id=image_ids[image.name]), pose)
    return rec


def triangulate(images: list[PosedImage], image_dir: Path, work: Path, opts, device, seed: int = 0):
    """SIFT, matching and pycolmap's point triangulation with the poses and intrinsics fixed.

    ``opts`` is a pipelines.scene.sfm.SfmOptions (features, matcher, threads); ``work`` an empty folder
    that receives ``database.db``. Returns (the model with its points, the matcher's record).
    """
    import dataclasses
    import functools
    import shutil

    import pycolmap

    from . import colmap as colmap_io
    from . import sfm

    names = [image.name for image in images]
    shared = len({_camera_key(i) for i in images}) == 1
    # one camera row per distinct camera: shared when every image has the same, else one per image
    opts = dataclasses.replace(opts, images=Path(image_dir), camera_model=images[0].model, single_camera=shared)
    database = Path(work) / "database.db"
    sfm.insert_in_order(opts, names, image_dir, database)
    by_name = {i.name: i for i in images}
    with colmap_io.open_database(database) as db:
        rows = {row.name: row for row in db.read_all_images()}
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        for name, row in rows.items():  # the imported intrinsics replace the reader's guesses
            cam = cameras[row.camera_id]
            cam.model = by_name[name].model
            cam.width, cam.height = by_name[name].width, by_name[name].height
            cam.params = list(by_name[name].params)
            cam.has_prior_focal_length = True
            db.update_camera(cam)
    extraction = sfm.sift_options(opts, "default", device)
    sfm.extract(opts, names, image_dir, database, extraction, device, "extract features")
    matching = sfm.match_options(opts, device, guided=False)
    similarity = functools.cache(lambda: sfm.bag_of_words_similarity(names, database, seed))
    choice = sfm.choose_matcher(opts, names, similarity)
    pairs = sfm.image_pairs(choice, names, similarity)
    sfm.match(database, names, pairs, matching, device, Path(work), f"match ({choice['used']})",
              sfm.verification_options(opts), seed)
    choice["pairs"] = len(pairs)
    rec = build_reconstruction(images, {n: rows[n].image_id for n in names}, {n: rows[n].camera_id for n in names})
    out = Path(work) / ".triangulated"
    out.mkdir()
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = 1 if not opts.fast else -1
    options.ba_refine_focal_length = False
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
    result = colmap_io.in_worker(lambda token: pycolmap.triangulate_points(
        rec, database, image_dir, out, clear_points=True, options=options, refine_intrinsics=False,
        cancellation_token=token), seed=seed, cancellable=True)
    shutil.rmtree(out)
    return result, choice
