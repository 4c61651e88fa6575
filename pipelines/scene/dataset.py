"""The calibrated scene a model trains on: undistorted images, pinhole cameras, SfM tracks.

Read from ``WORK/calibrate/`` (or any folder with ``images/`` and a PINHOLE COLMAP model in ``sparse/``
or ``sparse/0/``, such as a ``scatter-recon synth`` scene).
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from ..common.errors import UserError
from ..io import encoding as encodings
from ..io.images import read_image
from . import colmap as colmap_io

TEST_EVERY = 8  # every 8th image, sorted by name (0, 8, 16, ...), is held out for testing
# every 5th SfM track, in the order of the point ids (0, 5, 10, ... of that order), is a held-out anchor
# (SPEC §6): no loss reads it, and the consistency metrics read only those
HELD_OUT_ANCHOR_EVERY = 5
# Decoded photos kept in memory per process (as 8-bit pixels, a quarter of their float size); beyond this
# the least recently used are decoded again when next needed. 4 GiB holds ~700 1920×1080 photos.
DEFAULT_IMAGE_CACHE_MB = 4096


def test_indices(n_views: int) -> list[int]:
    """Indices of the held-out views among ``n_views`` sorted by name: 0, 8, 16, ..."""
    return list(range(0, n_views, TEST_EVERY))


@dataclass
class Track:
    """One SfM point and where each view sees it."""

    xyz: np.ndarray  # [3]
    rgb: np.ndarray  # [3] in [0, 1]
    view_indices: np.ndarray  # [L] indices into Dataset.views
    pixels: np.ndarray  # [L, 2] COLMAP pixel coordinates (x, y), (0, 0) = corner of the top-left pixel
    id: int = -1  # the SfM point's id (COLMAP's point3D_id); Dataset.tracks is sorted by it


@dataclass
class Dataset:
    root: Path
    views: list[colmap_io.View]  # sorted by name
    # float32 [H, W, 3] in [0, 1], same order as views: a LazyImages (decoded on first use, then cached
    # up to a byte budget) or, without images, an empty list
    images: Sequence[np.ndarray] = field(repr=False)
    tracks: list[Track] = field(repr=False)
    scene_center: np.ndarray = None  # [3]
    scene_radius: float = 1.0
    scale: float = 1.0  # image down-scale factor applied (1 = full size)
    # how the files' values relate to light (SPEC §1a); ``images`` and the tracks' colours are already
    # decoded to linear light, and every image written is encoded back with it
    encoding: str = "linear"

    @property
    def names(self) -> list[str]:
        return [v.name for v in self.views]

    def split(self, which: str) -> list[int]:
        """Indices of 'train' or 'test' views (every TEST_EVERY-th by name is test)."""
        test = test_indices(len(self.views)) if len(self.views) >= 2 else []
        if which == "test":
            return test
        if which == "train":
            return [i for i in range(len(self.views)) if i not in set(test)] or list(range(len(self.views)))
        if which == "all":
            return list(range(len(self.views)))
        raise ValueError(f"unknown split {which!r}")

    def anchors(self, which: str) -> list[int]:
        """Indices into ``tracks`` of the 'train' anchors (the ones a loss may read), the 'held_out' ones
        (every HELD_OUT_ANCHOR_EVERY-th track by point id, for the consistency metrics only) or 'all'."""
        if which == "all":
            return list(range(len(self.tracks)))
        if which not in ("train", "held_out"):
            raise ValueError(f"unknown anchor set {which!r}")
        order = sorted(range(len(self.tracks)), key=lambda k: self.tracks[k].id)
        held = {k for rank, k in enumerate(order) if rank % HELD_OUT_ANCHOR_EVERY == 0}
        return sorted(held) if which == "held_out" else [k for k in range(len(self.tracks)) if k not in held]

    def depth_range(self, indices: list[int]) -> tuple[float, float]:
        """One colour range for the depth maps of views ``indices``: the 2nd-98th percentile of the SfM
        points' depths in those views (so every view shares a colour scale), or (0, 1) without points."""
        wanted = set(indices)
        depths = []
        for track in self.tracks:
            for v in track.view_indices:
                if int(v) in wanted:
                    m = np.asarray(self.views[int(v)].cam_from_world)
                    depths.append(float(m[2, :3] @ track.xyz + m[2, 3]))
        depths = np.asarray([d for d in depths if d > 0])
        if len(depths) < 2:
            return 0.0, 1.0
        lo, hi = np.percentile(depths, [2, 98])
        return float(lo), float(max(hi, lo + 1e-6))


def find_model_dir(root: Path) -> Path:
    for candidate in (root / "sparse", root / "sparse" / "0"):
        if candidate.is_dir() and any(candidate.glob("cameras.*")):
            return candidate
    raise UserError("no COLMAP model in sparse/ or sparse/0/", root)


SCENE_RECORD = "metadata.json"  # a scene folder's record: ``encoding`` (calibrate's, or synth's scene metadata)


def read_encoding(root: Path) -> tuple[str, str]:
    """(encoding, where it was read) of the scene folder ``root`` (SPEC §1a): the ``encoding`` of
    ``root/metadata.json``; a `synth` scene written before scenes said so is linear (it rendered in linear
    light and wrote the values as they were); a folder with no record holds photos, which are sRGB."""
    import json

    path = Path(root) / SCENE_RECORD
    if not path.is_file():
        return "srgb", "no metadata.json: photos are taken as sRGB"
    try:
        record = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"not valid JSON ({exc})", path) from None
    value = record.get("encoding") if isinstance(record, dict) else None
    if value is None:
        if isinstance(record, dict) and str(record.get("generator", "")).startswith("scatter-recon synth"):
            return "linear", f"{path}: a synth scene rendered in linear light"
        return "srgb", f"{path} names no encoding: photos are taken as sRGB"
    if value not in encodings.ENCODINGS:
        raise UserError(f"unknown encoding {value!r} (expected one of {', '.join(encodings.ENCODINGS)})", path)
    return value, str(path)


def choose_encoding(given: str, images: Path) -> tuple[str, str]:
    """(encoding, why) for an ``--encoding`` option of ``images`` (a folder of photos): srgb or linear as given,
    or for ``auto`` what the scene record beside the folder says (`read_encoding` of its parent; one that
    cannot be read is warned about and the photos taken as sRGB). A UserError for any other value."""
    from ..common.console import warn

    if given not in ("auto", *encodings.ENCODINGS):
        raise UserError(f"unknown encoding {given!r}; choose auto, {', '.join(encodings.ENCODINGS)}")
    if given != "auto":
        return given, "--encoding"
    try:
        return read_encoding(Path(images).parent)
    except UserError as exc:
        warn(f"{exc}; taking the photos as sRGB")
        return "srgb", "default for photos"


class LazyImages(Sequence):
    """The views' photos as float32 [H, W, 3] in [0, 1], read and downscaled when first asked for, and decoded
    to linear light under ``encoding`` (an 8-bit table lookup; ``linear``: value / 255).

    The decoded 8-bit pixels are kept in a least-recently-used cache of at most ``cache_bytes`` (0: none), so
    hundreds of full-resolution views never need to be in memory at once; a photo read again is the same
    array bit for bit. ``stats`` counts reads and cache hits."""

    def __init__(self, paths: list[Path], views: list, downscale: int, cache_bytes: int, encoding: str = "linear"):
        self.paths, self.views, self.downscale = paths, views, downscale
        self.encoding = encodings.check(encoding)
        # float32 [256]: 8-bit value -> linear light (for linear, value / 255 bit for bit)
        self.table = encodings.decode_table(encoding)
        self.cache_bytes = max(0, int(cache_bytes))
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._held = 0
        self.stats = {"reads": 0, "hits": 0}

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        return self.table[self.raw(i)]

    def raw(self, i: int) -> np.ndarray:
        """Photo ``i``'s 8-bit pixels [H, W, 3] (the cached array itself: do not write to it)."""
        i = range(len(self))[i]  # negative indices, and an IndexError past the end
        pixels = self._cache.get(i)
        if pixels is not None:
            self._cache.move_to_end(i)
            self.stats["hits"] += 1
            return pixels
        pixels = _decode(self.paths[i], self.downscale, self.views[i])
        self.stats["reads"] += 1
        if pixels.nbytes <= self.cache_bytes:
            self._cache[i] = pixels
            self._held += pixels.nbytes
            while self._held > self.cache_bytes:
                _, old = self._cache.popitem(last=False)
                self._held -= old.nbytes
        return pixels

    def pixels(self, i: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Photo ``i``'s colours [P, 3] at integer (row, col), as ``self[i][rows, cols]`` without converting the
        whole photo."""
        return self.table[self.raw(i)[rows, cols]]

    @property
    def cached_bytes(self) -> int:
        return self._held


def load_dataset(root: Path, downscale: int = 1, load_images: bool = True,
                 image_cache_mb: float = DEFAULT_IMAGE_CACHE_MB) -> Dataset:
    """Load ``root`` (e.g. ``WORK/calibrate``). ``downscale`` divides image size and intrinsics. Photos are
    read lazily (``LazyImages``, at most ``image_cache_mb`` of decoded pixels kept); each is checked for
    existence here, and its size against the model when it is first read. Photos and track colours come in
    linear light under the folder's encoding (`read_encoding`)."""
    root = Path(root)
    if downscale < 1:
        raise UserError(f"downscale must be ≥ 1, got {downscale}")
    rec = colmap_io.read_model(find_model_dir(root))
    try:
        views = colmap_io.views(rec)
    except ValueError as exc:
        raise UserError(f"{exc}; run `scatter-recon calibrate` to undistort", root) from None
    if not views:
        raise UserError("the COLMAP model has no registered images", root)
    index_of_image = {v.image_id: i for i, v in enumerate(views)}
    encoding, _ = read_encoding(root)
    images: Sequence[np.ndarray] = []
    if load_images:
        paths = [root / "images" / v.name for v in views]
        for path, view in zip(paths, views):
            _check_header(path, view)
        images = LazyImages(paths, list(views), downscale, int(image_cache_mb * 2**20), encoding)
    if downscale > 1:
        views = [_scaled(v, downscale) for v in views]
    tracks = read_tracks(rec, index_of_image, downscale, encoding)
    centers = np.array([v.center for v in views])
    norm = colmap_io.scene_normalization(centers)
    return Dataset(root=root, views=views, images=images, tracks=tracks,
                   scene_center=np.asarray(norm["center"]), scene_radius=float(norm["radius"]), scale=downscale,
                   encoding=encoding)


def read_tracks(rec, index_of_image: dict[int, int], downscale: int = 1, encoding: str = "linear") -> list[Track]:
    """The SfM points of a COLMAP reconstruction as tracks, in the order of their point ids; a track keeps
    the elements whose image is in ``index_of_image`` (image id -> view index), pixels divided by
    ``downscale``, and a point with none of them is left out. Colours are decoded to linear light."""
    tracks = []
    for point_id in sorted(rec.points3D):
        point = rec.points3D[point_id]
        idx, pix = [], []
        for el in point.track.elements:
            if el.image_id in index_of_image:
                idx.append(index_of_image[el.image_id])
                pix.append(np.asarray(rec.images[el.image_id].points2D[el.point2D_idx].xy, np.float64) / downscale)
        if idx:
            tracks.append(Track(np.asarray(point.xyz, np.float64), encodings.decode_8bit(point.color, encoding),
                                np.asarray(idx, np.int64), np.asarray(pix, np.float64), int(point_id)))
    return tracks


def _check_header(path: Path, view: colmap_io.View) -> None:
    """The photo exists and its header gives the model's size (read without decoding the pixels)."""
    from PIL import Image, UnidentifiedImageError

    if not path.is_file():
        raise UserError("image of the COLMAP model is missing", path)
    try:
        with Image.open(path) as im:
            width, height = im.size
    except (UnidentifiedImageError, OSError):
        raise UserError("cannot be read as an image (corrupt, truncated or unsupported format)", path) from None
    if (height, width) != (view.height, view.width):
        raise UserError(f"image is {width}×{height} but the model says {view.width}×{view.height}", path)


def _decode(path: Path, downscale: int, view: colmap_io.View) -> np.ndarray:
    """The photo's 8-bit pixels [H, W, 3] at the dataset's size."""
    import cv2

    image = read_image(path)
    if image.shape[:2] != (view.height, view.width):
        raise UserError(f"image is {image.shape[1]}×{image.shape[0]} but the model says "
                        f"{view.width}×{view.height}", path)
    if downscale > 1:
        h, w = view.height // downscale, view.width // downscale
        image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)
    return image


def _scaled(v: colmap_io.View, s: int) -> colmap_io.View:
    K = v.K.copy()
    w, h = v.width // s, v.height // s
    K[0, :] *= w / v.width
    K[1, :] *= h / v.height
    return colmap_io.View(name=v.name, image_id=v.image_id, K=K, cam_from_world=v.cam_from_world, width=w, height=h)
