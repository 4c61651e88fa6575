"""Starting values of the medium from the photos: single-image haze-lines plus the SfM points' depths.

For ``init_views`` training views spread evenly over the split (shrunk to at most 320 pixels wide):

- airlight A_v by haze-lines Hough voting (Berman et al., ICCP 2017), for water the veiling light of the
  open-water region (TPAMI 2020); the start value is the per-channel median over the views;
- transmission t_v(p) by haze-lines (CVPR 2016; the per-channel underwater variant, TPAMI 2020, for
  water) with A fixed to that median, read at the pixels where the SfM tracks see their 3-D points;
  with d the distance from the camera to the point, each observation gives σ = −ln t / d, and the start
  extinction is the per-channel median (for water both σ_D and σ_B start there);
- the directional light starts overhead (opposite to the cameras' mean image-down axis) at a tenth of
  the ambient radiance, the microflakes isotropic, the albedo 0.5, the far colour at the airlight.

With ``init="default"`` A starts at the per-channel median of the brightest 1 % of pixels and σ at 0.1
per scene extent; without SfM tracks σ starts there too (A still from haze-lines).
"""

from __future__ import annotations

import numpy as np

from ..common.console import info
from .gaussians import scene_extent
from .medium import MediumInit

MAX_INIT_WIDTH = 320
_T_RANGE = (0.02, 0.995)  # transmissions outside this say little about σ


def _views_for_init(train_idx: list[int], count: int) -> list[int]:
    if len(train_idx) <= count:
        return list(train_idx)
    picks = np.linspace(0, len(train_idx) - 1, count).round().astype(int)
    return [train_idx[i] for i in sorted(set(picks.tolist()))]


def _shrunk(image: np.ndarray) -> tuple[np.ndarray, float]:
    import cv2

    h, w = image.shape[:2]
    if w <= MAX_INIT_WIDTH:
        return image, 1.0
    s = MAX_INIT_WIDTH / w
    return cv2.resize(image, (MAX_INIT_WIDTH, max(1, round(h * s))), interpolation=cv2.INTER_AREA), s


def _up_direction(dataset) -> np.ndarray:
    down = np.mean([np.asarray(v.cam_from_world)[1, :3] for v in dataset.views], axis=0)
    n = np.linalg.norm(down)
    return -down / n if n > 1e-9 else np.array([0.0, 0.0, 1.0])


def _default_airlight(images: list[np.ndarray]) -> np.ndarray:
    values = []
    for im in images:
        flat = im.reshape(-1, 3)
        bright = flat[np.argsort(flat.sum(1))[-max(1, len(flat) // 100):]]
        values.append(np.median(bright, axis=0))
    return np.median(np.array(values), axis=0)


def initial_medium(dataset, cfg) -> MediumInit:
    """The starting airlight and extinction for ``cfg`` (the hybrid options) on ``dataset``."""
    extent = scene_extent(dataset)
    train_idx = dataset.split("train")
    # a dataset loaded without its photos (rendering a trained run) starts from the defaults
    picks = _views_for_init(train_idx, cfg.init_views) if dataset.images else []
    shrunk = {i: _shrunk(np.asarray(dataset.images[i], np.float32)) for i in picks}
    up = tuple(float(x) for x in _up_direction(dataset))
    default_sigma = 0.1 / extent
    if cfg.init == "default" or not picks:
        airlight = _default_airlight([im for im, _ in shrunk.values()]) if picks else np.full(3, 0.5)
        return MediumInit(airlight=tuple(float(a) for a in np.clip(airlight, 0.01, 1.0)),
                          sigma=(default_sigma,) * 3, sun_dir=up,
                          background=tuple(float(a) for a in np.clip(airlight, 0.01, 0.99)))
    from ..hazelines import estimate_airlight, estimate_transmission

    # water: the veiling light of the open-water region (TPAMI 2020); fog: Hough voting (ICCP 2017)
    airlight = np.median(np.array([estimate_airlight(im, medium=cfg.kind) for im, _ in shrunk.values()]), axis=0)
    airlight = np.clip(airlight, 0.01, 1.0)
    samples: list[np.ndarray] = []
    by_view: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {i: [] for i in picks}
    for track in dataset.tracks:
        for view_index, pixel in zip(track.view_indices, track.pixels):
            if int(view_index) in by_view:
                by_view[int(view_index)].append((track.xyz, pixel))
    for i in picks:
        if not by_view[i]:
            continue
        image, scale = shrunk[i]
        trans = estimate_transmission(image, airlight, medium=cfg.kind)  # [h, w, 3]
        xyz = np.array([p for p, _ in by_view[i]])
        pix = np.array([q for _, q in by_view[i]]) * scale
        h, w = trans.shape[:2]
        cols = np.clip(np.floor(pix[:, 0]).astype(int), 0, w - 1)
        rows = np.clip(np.floor(pix[:, 1]).astype(int), 0, h - 1)
        t = trans[rows, cols]  # [M, 3]
        dist = np.linalg.norm(xyz - dataset.views[i].center, axis=1)
        ok = (dist > 1e-6) & np.all((t > _T_RANGE[0]) & (t < _T_RANGE[1]), axis=1)
        if ok.any():
            samples.append(-np.log(t[ok]) / dist[ok, None])
    if samples:
        sigma = np.median(np.concatenate(samples), axis=0)
    else:
        sigma = np.full(3, default_sigma)
    sigma = np.clip(sigma, 1e-3 / extent, 10.0 / extent)
    info(f"train: medium initialised from haze-lines on {len(picks)} views: airlight "
         f"{np.array2string(airlight, precision=3)}, extinction {np.array2string(sigma, precision=4)} per unit")
    return MediumInit(airlight=tuple(float(a) for a in airlight), sigma=tuple(float(s) for s in sigma),
                      sigma_back=tuple(float(s) for s in sigma) if cfg.kind == "water" else None,
                      sun_dir=up, background=tuple(float(a) for a in np.clip(airlight, 0.01, 0.99)))
