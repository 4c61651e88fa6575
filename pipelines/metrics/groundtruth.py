"""Scores against the ground truth of a synthetic scene (``scatter-recon synth`` layout, SPEC §6).

    SCENE/gt/clean/<name>.png   medium-free radiance J (black where the ray hits nothing)
    SCENE/gt/depth/<name>.npy   camera z-depth, inf where the ray hits nothing
    SCENE/gt/medium.json        ``airlight`` (the veiling light for water)
    SCENE/gt/transmission/<name>.npy, SCENE/gt/inscatter/<name>.npy   t and S of I = J t + S (the oracle)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..common.errors import UserError


def read_gt_clean(gt_dir: Path, name: str) -> np.ndarray | None:  # [H, W, 3] float32 in [0, 1]
    from ..io.images import read_image

    path = Path(gt_dir) / "clean" / (Path(name).stem + ".png")
    return read_image(path).astype(np.float32) / 255.0 if path.is_file() else None


def read_gt_depth(gt_dir: Path, name: str) -> np.ndarray | None:  # [H, W] float32, inf = nothing hit
    path = Path(gt_dir) / "depth" / (Path(name).stem + ".npy")
    if not path.is_file():
        return None
    depth = np.load(path, allow_pickle=False)
    return depth[..., 0] if depth.ndim == 3 else depth


def read_gt_array(gt_dir: Path, kind: str, name: str) -> np.ndarray | None:  # [H, W, 3] float32
    """``gt/<kind>/<name>.npy`` (kind: transmission or inscatter), or None when the scene has none."""
    path = Path(gt_dir) / kind / (Path(name).stem + ".npy")
    if not path.is_file():
        return None
    value = np.load(path, allow_pickle=False).astype(np.float32)
    return np.repeat(value[..., None], 3, axis=-1) if value.ndim == 2 else value


def oracle_clean(photo: np.ndarray, transmission: np.ndarray, inscatter: np.ndarray,
                 t_min: float = 1e-3) -> np.ndarray:  # each [H, W, 3] -> [H, W, 3] in [0, 1]
    """The photo inverted with the true medium: J = (I − S) / t, clipped to [0, 1]. On the 8-bit photo this
    is what a perfect method could recover; quantisation and noise, amplified by 1 / t, are what is left."""
    return np.clip((np.asarray(photo, np.float64) - inscatter) / np.maximum(transmission, t_min), 0.0, 1.0)


def _read_gt_medium(gt_dir: Path) -> dict:
    """gt/medium.json, or {} when the scene has none; a file that is not JSON is a UserError."""
    path = Path(gt_dir) / "medium.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise UserError(f"not valid JSON ({exc.msg})", path) from None


def read_gt_airlight(gt_dir: Path) -> np.ndarray | None:  # [3]
    value = _read_gt_medium(gt_dir).get("airlight")
    return None if value is None else np.asarray(value, np.float64)


def effective_airlight(views: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray | None:  # -> [3]
    """The isotropic veil that the photos of a fog scene show: the A of I = J t + A (1 − t) fitted by least
    squares per channel, A_c = Σ S_c (1 − t_c) / Σ (1 − t_c)², over ``views``, pairs of in-scatter S
    (gt/inscatter, or the photo minus J t) and transmission t, each [H, W, 3]. With a sun, S holds the sun's
    in-scatter as well, and the part of it that does not change with the view direction looks exactly like a
    brighter airlight: this, not gt/medium.json's A (the ambient part alone), is what a model whose phase
    function is not the renderer's can find. None when no pixel has any medium."""
    num, den = np.zeros(3), np.zeros(3)
    for inscatter, transmission in views:
        veil = 1.0 - np.asarray(transmission, np.float64)
        num += (np.asarray(inscatter, np.float64) * veil).reshape(-1, 3).sum(0)
        den += (veil * veil).reshape(-1, 3).sum(0)
    return num / den if np.all(den > 1e-9) else None


def read_gt_kind(gt_dir: Path) -> str | None:
    """gt/medium.json's ``preset`` (fog, underwater, clear), or None without one."""
    return _read_gt_medium(gt_dir).get("preset")


def depth_absrel(pred: np.ndarray, truth: np.ndarray, hit: np.ndarray) -> tuple[float | None, float]:
    """AbsRel = mean |D − D*| / D* over pixels where the true depth is finite and the render hit
    something (``hit``); returns (AbsRel or None when no pixel qualifies, the fraction of the
    finite-truth pixels that qualified)."""
    pred, truth = np.asarray(pred, np.float64), np.asarray(truth, np.float64)
    finite = np.isfinite(truth) & (truth > 0)
    valid = finite & np.asarray(hit, bool)
    fraction = float(valid.sum() / max(finite.sum(), 1))
    if not valid.any():
        return None, fraction
    return float(np.mean(np.abs(pred[valid] - truth[valid]) / truth[valid])), fraction
