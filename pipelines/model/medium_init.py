"""Starting values of the medium from the photos: the SfM tracks' colours over distance, or single-image
haze-lines plus the SfM points' depths.

``init="tracks"`` (the default; fog, see docs/results.md): the airlight and extinction come from the SfM
tracks, fitted over all the training views at once (`fit_from_tracks`). A surface point seen from several distances changes colour
only through the medium, I = A + (J − A) e^{−σ d}, so one homogeneous (σ, A) per channel and one clean
colour J per track are fitted to every observation by least squares. This needs no single-image prior,
so it holds in light haze and clear air, where haze-lines' airlight vote has little to go on (issue 21's
sweep: 0.36 against a true 0.72-0.80 in the lightest fog). Where the fitted medium removes too little of
the tracks' colour change to be there at all, σ starts near zero; where it is too thin to say what its
airlight is, A comes from haze-lines. Water takes the same fit, one extinction for SeaThru's β_D and β_B
and the veil as A (``water_tracks`` fits the two apart instead); scenes with fewer than MIN_FIT_TRACKS
multi-view tracks start as with ``init="hazelines"``. Fog with the veil ratio (``veil_ratio="learn"``, SPEC
§1 revised) takes the two-extinction fit too: the veil's growth with distance, 1 − e^{−σ_B d}, is fitted apart
from the direct signal's decay e^{−σ_D d}, and κ starts at σ_B / σ_D (1 where the fit prefers one extinction
or finds no medium).

``init="hazelines"`` (and the fallback of "tracks"): for ``init_views`` training views spread evenly over
the split (shrunk to at most 320 pixels wide):

- airlight A_v by haze-lines Hough voting (Berman et al., ICCP 2017), for water the veiling light of the
  open-water region (TPAMI 2020); the start value is the per-channel median over the views;
- transmission t_v(p) by haze-lines (CVPR 2016; the per-channel underwater variant, TPAMI 2020, for
  water) with A fixed to that median, read at the pixels where the SfM tracks see their 3-D points;
  with d the distance from the camera to the point, each observation gives σ = −ln t / d, and the start
  extinction is the per-channel median (for water both σ_D and σ_B start there).

Either way the directional light starts overhead (opposite to the cameras' mean image-down axis) at a
tenth of the ambient radiance, the microflakes isotropic, the albedo 0.5, the far colour at the airlight.

With ``init="default"`` A starts at the per-channel median of the brightest 1 % of pixels and σ at 0.1
per scene extent; without SfM tracks σ starts there too (A still from haze-lines).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..common.console import info
from .gaussians import scene_extent
from .medium import MediumInit

MAX_INIT_WIDTH = 320
_T_RANGE = (0.02, 0.995)  # transmissions outside this say little about σ
MIN_FIT_TRACKS = 20  # fewer multi-view tracks than this: the track fit is not trusted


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


def up_direction(dataset) -> np.ndarray:
    """The world's up, unit: the direction every camera's x axis is perpendicular to (cameras are held
    level: no roll), signed toward the cameras' mean image-up. The mean image-up alone tilts with the
    cameras' pitch (23° on a sweep scene whose cameras look down at it); where the x axes span one
    direction only (no camera turned), the plane they leave is fixed by the mean image-up within it."""
    rotations = np.array([np.asarray(v.cam_from_world)[:3, :3] for v in dataset.views], np.float64)
    right, down = rotations[:, 0], rotations[:, 1]
    mean_up = -down.mean(axis=0)
    values, vectors = np.linalg.eigh(right.T @ right)  # ascending
    up = vectors[:, 0]
    if values[1] < 0.05 * values[2]:  # the x axes are (nearly) parallel: the null space is a plane
        axis = right.mean(axis=0) / max(np.linalg.norm(right.mean(axis=0)), 1e-12)
        up = mean_up - (mean_up @ axis) * axis
    n = np.linalg.norm(up)
    if n < 1e-9:
        return np.array([0.0, 0.0, 1.0])
    up = up / n
    return up if up @ mean_up >= 0 else -up


def _default_airlight(images: list[np.ndarray]) -> np.ndarray:
    values = []
    for im in images:
        flat = im.reshape(-1, 3)
        bright = flat[np.argsort(flat.sum(1))[-max(1, len(flat) // 100):]]
        values.append(np.median(bright, axis=0))
    return np.median(np.array(values), axis=0)


@dataclass(frozen=True)
class TrackFit:
    sigma: np.ndarray  # [3] extinction per world unit
    airlight: np.ndarray  # [3]
    residual: np.ndarray  # [3] RMS residual at the fit
    residual_clear: np.ndarray  # [3] RMS residual with no medium (each track one colour)
    observations: int
    tracks: int


# σ·d below this over the median observation: the medium is too thin to say what its airlight is
_THIN = 0.02
# the medium must remove at least this fraction of the squared colour change of the tracks (clear air on
# the sweep: 1-2 %; the lightest fog, extinction 0.03: 27 %)
_CLEAR_GAIN = 0.1


def _fit_once(distance: np.ndarray, colour: np.ndarray, track: np.ndarray, sigmas: np.ndarray):
    """One least-squares pass: (σ [3], A [3], residual sum [3], clear residual sum [3], per-observation
    residuals [N, 3]) over the observations given (every track seen at least twice)."""
    _, track = np.unique(track, return_inverse=True)
    n_tracks = int(track.max()) + 1
    n_k = np.bincount(track, minlength=n_tracks).astype(np.float64)

    def per_track(values: np.ndarray) -> np.ndarray:
        return np.bincount(track, weights=values, minlength=n_tracks)

    sigma_out, air_out, res_out, clear_out = (np.zeros(3) for _ in range(4))
    residuals = np.zeros_like(colour, dtype=np.float64)
    for c in range(3):
        i = colour[:, c].astype(np.float64)
        s_i, s_ii = per_track(i), per_track(i * i)
        clear = float(np.sum(s_ii - s_i ** 2 / n_k))

        def residual(sigma: float) -> tuple[float, float] | None:
            t = np.exp(-sigma * distance)
            s_t, s_tt, s_ti = per_track(t), per_track(t * t), per_track(t * i)
            den = float(np.sum(n_k - s_t ** 2 / s_tt))
            if den <= 1e-12:
                return None
            a = float(np.sum(s_i - s_t * s_ti / s_tt)) / den
            # R(A) = Σ_k [Σ y² − (Σ t y)² / Σ t²], y = I − A
            r = float(np.sum(s_ii - 2 * a * s_i + a * a * n_k - (s_ti - a * s_t) ** 2 / s_tt))
            return (r, a) if 0.0 <= a <= 1.5 else None

        best = (clear, 0.0, float(np.median(i)))
        for j, sigma in enumerate(sigmas):
            got = residual(float(sigma)) if sigma > 0 else None
            if got is not None and got[0] < best[0]:
                best, where = (got[0], float(sigma), got[1]), j
        if best[1] > 0:  # refine between the neighbours of the best candidate
            lo, hi = sigmas[max(where - 1, 0)], sigmas[min(where + 1, len(sigmas) - 1)]
            for sigma in np.geomspace(max(lo, best[1] / 2), hi, 17):
                got = residual(float(sigma))
                if got is not None and got[0] < best[0]:
                    best = (got[0], float(sigma), got[1])
        res_out[c], sigma_out[c], air_out[c] = best
        clear_out[c] = clear
        t = np.exp(-sigma_out[c] * distance)
        y = i - air_out[c]
        b = per_track(t * y) / np.maximum(per_track(t * t), 1e-30)  # J_k − A
        residuals[:, c] = y - b[track] * t
    return sigma_out, air_out, res_out, clear_out, residuals


def fit_from_tracks(distance: np.ndarray, colour: np.ndarray, track: np.ndarray, sigmas: np.ndarray,
                    rounds: int = 2, cut: float = 3.0) -> TrackFit:
    """Least-squares homogeneous medium from multi-view observations of surface points.

    ``distance`` [N] camera-to-point distances, ``colour`` [N, 3] observed radiance, ``track`` [N] the
    point each observation is of. Per channel and candidate σ (``sigmas``, increasing, starting at 0),
    I_n = A + (J_k − A) t_n with t_n = e^{−σ d_n}: for fixed σ the residual is quadratic in A once each
    J_k is eliminated (J_k − A = Σ t y / Σ t², y = I − A), so A has a closed form and the σ of least
    residual wins. Observations whose residual exceeds ``cut`` robust standard deviations (an occluded
    or mis-localised point, a shadow edge) are dropped and the fit repeated, ``rounds`` times; tracks
    left with one observation say nothing and are dropped with them.
    """
    keep = np.ones(len(distance), bool)
    fit = None
    for round_ in range(rounds + 1):
        counts = np.bincount(track[keep], minlength=int(track.max()) + 1 if len(track) else 0)
        keep &= counts[track] >= 2 if len(track) else keep
        if not keep.any():
            break
        fit = _fit_once(distance[keep], colour[keep], track[keep], sigmas)
        if round_ == rounds:
            break
        worst = np.abs(fit[4]).max(1)
        scale = 1.4826 * np.median(worst) + 1e-6
        kept = np.flatnonzero(keep)
        keep[kept[worst > cut * scale]] = False
    if fit is None:
        return TrackFit(np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), 0, 0)
    n = int(keep.sum())
    sigma, airlight, res, clear, _ = fit
    return TrackFit(sigma, airlight, np.sqrt(np.maximum(res, 0) / n), np.sqrt(np.maximum(clear, 0) / n), n,
                    len(np.unique(track[keep])))


@dataclass(frozen=True)
class WaterFit:
    sigma_direct: np.ndarray  # [3] β_D per world unit
    sigma_back: np.ndarray  # [3] β_B per world unit
    veil: np.ndarray  # [3] B∞
    residual: np.ndarray  # [3] RMS residual at the fit
    residual_clear: np.ndarray  # [3] RMS residual with no medium


RATIOS = np.geomspace(0.25, 4.0, 13)  # σ_B / σ_D candidates of the water fit (1 among them)


def fit_water_from_tracks(distance: np.ndarray, colour: np.ndarray, track: np.ndarray, sigmas: np.ndarray,
                          ratios: np.ndarray = RATIOS) -> WaterFit:
    """SeaThru's two extinctions from multi-view observations of surface points: per channel and candidate
    pair (σ_D, σ_B = r σ_D), I_n = J_k e^{−σ_D d_n} + B (1 − e^{−σ_B d_n}) is linear in (J_k, B); each J_k
    is eliminated (J_k = Σ t (y − B u) / Σ t², t = e^{−σ_D d}, u = 1 − e^{−σ_B d}) and B has a closed form,

        B = Σ_k [Σ y u − Σ t y Σ t u / Σ t²] / Σ_k [Σ u² − (Σ t u)² / Σ t²],

    so the pair of least residual (B in [0, 1.5]) wins. Where the medium removes too little of the colour
    change to say what its two rates are, r = 1 (one extinction) is preferred within 2 % of residual."""
    _, track = np.unique(track, return_inverse=True)
    n_tracks = int(track.max()) + 1

    def per_track(values: np.ndarray) -> np.ndarray:
        return np.bincount(track, weights=values, minlength=n_tracks)

    n_k = np.bincount(track, minlength=n_tracks).astype(np.float64)
    out = {k: np.zeros(3) for k in ("sd", "sb", "veil", "res", "clear")}
    one = int(np.argmin(np.abs(np.log(ratios))))
    for c in range(3):
        y = colour[:, c].astype(np.float64)
        s_y, s_yy = per_track(y), per_track(y * y)
        clear = float(np.sum(s_yy - s_y ** 2 / n_k))
        best = {"res": clear, "sd": 0.0, "sb": 0.0, "veil": float(np.median(y))}
        best_one = dict(best)
        for sigma in sigmas[sigmas > 0]:
            t = np.exp(-sigma * distance)
            s_t, s_tt, s_ty = per_track(t), per_track(t * t), per_track(t * y)
            for j, r in enumerate(ratios):
                u = 1.0 - np.exp(-r * sigma * distance)
                s_u, s_uu, s_tu, s_yu = per_track(u), per_track(u * u), per_track(t * u), per_track(y * u)
                den = float(np.sum(s_uu - s_tu ** 2 / s_tt))
                if den <= 1e-12:
                    continue
                veil = float(np.sum(s_yu - s_ty * s_tu / s_tt)) / den
                if not 0.0 <= veil <= 1.5:
                    continue
                res = float(np.sum(s_yy - 2 * veil * s_yu + veil * veil * s_uu - (s_ty - veil * s_tu) ** 2 / s_tt))
                got = {"res": res, "sd": float(sigma), "sb": float(r * sigma), "veil": veil}
                if res < best["res"]:
                    best = got
                if j == one and res < best_one["res"]:
                    best_one = got
        if best_one["res"] <= 1.02 * best["res"]:
            best = best_one
        for key in ("sd", "sb", "veil", "res"):
            out[key][c] = best[key]
        out["clear"][c] = clear
    n = max(len(distance), 1)
    return WaterFit(out["sd"], out["sb"], out["veil"], np.sqrt(np.maximum(out["res"], 0) / n),
                    np.sqrt(np.maximum(out["clear"], 0) / n))


_FOOTPRINT_PX = 1.0  # half-width, in pixels, of the window the farthest observation of a point averages


def _box_means(integral: np.ndarray, x: np.ndarray, y: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Mean image colour over the squares [x ± r] × [y ± r] (continuous pixel coordinates, clipped to the
    image), from the summed-area table ``integral`` [h+1, w+1, 3]; bilinear lookups of the table are exact
    for the piecewise-constant image, so fractional windows are averaged exactly."""
    h, w = integral.shape[0] - 1, integral.shape[1] - 1
    x0, x1 = np.clip(x - r, 0, w), np.clip(x + r, 0, w)
    y0, y1 = np.clip(y - r, 0, h), np.clip(y + r, 0, h)

    def table(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        i, j = np.minimum(np.floor(v).astype(int), h - 1), np.minimum(np.floor(u).astype(int), w - 1)
        fv, fu = (v - i)[:, None], (u - j)[:, None]
        return (integral[i, j] * (1 - fu) * (1 - fv) + integral[i, j + 1] * fu * (1 - fv)
                + integral[i + 1, j] * (1 - fu) * fv + integral[i + 1, j + 1] * fu * fv)

    total = table(x1, y1) - table(x0, y1) - table(x1, y0) + table(x0, y0)
    area = np.maximum((x1 - x0) * (y1 - y0), 1e-9)[:, None]
    return total / area


class TrackObservations(NamedTuple):
    """Every SfM observation of some views: camera-to-point distance [N], colour [N, 3], track index [N],
    view index [N]."""

    distance: np.ndarray
    colour: np.ndarray
    track: np.ndarray
    view: np.ndarray


def track_observations(dataset, views: list[int], footprint_px: float = _FOOTPRINT_PX,
                       gains: dict[int, np.ndarray] | None = None) -> TrackObservations:
    """Every SfM observation in ``views``, its colour read from the photo (divided by the view's RGB gain
    where ``gains`` gives one: `view_gains.estimate_view_gains`).

    A surface's colour in a photo is its texture averaged over the pixel's footprint, which grows with
    the distance: read at single pixels, far views of a point look like its surroundings' mean colour,
    which a fit takes for haze. So every observation of one point averages the same patch of surface:
    a square window whose half-width is ``footprint_px`` pixels in the point's farthest view and
    proportionally more (d_max / d) in nearer ones.
    """
    wanted = set(views)
    rows = []  # (track, view, x, y, distance, world size of a pixel)
    for k, tr in enumerate(dataset.tracks):
        for v, q in zip(tr.view_indices, tr.pixels):
            if int(v) in wanted:
                view = dataset.views[int(v)]
                d = float(np.linalg.norm(tr.xyz - view.center))
                rows.append((k, int(v), float(q[0]), float(q[1]), d, d / float(view.K[0, 0])))
    if not rows:
        return TrackObservations(np.zeros(0), np.zeros((0, 3)), np.zeros(0, int), np.zeros(0, int))
    table = np.array(rows)
    track, view = table[:, 0].astype(int), table[:, 1].astype(int)
    footprint = np.zeros(int(track.max()) + 1)
    np.maximum.at(footprint, track, table[:, 5])
    radius = footprint_px * footprint[track] / table[:, 5]  # pixels, ≥ footprint_px
    colour = np.zeros((len(table), 3))
    for v in np.unique(view):
        sel = view == v
        image = np.asarray(dataset.images[v], np.float64)
        integral = np.zeros((image.shape[0] + 1, image.shape[1] + 1, 3))
        integral[1:, 1:] = image.cumsum(0).cumsum(1)
        colour[sel] = _box_means(integral, table[sel, 2], table[sel, 3], radius[sel])
        if gains is not None and int(v) in gains:
            colour[sel] /= np.asarray(gains[int(v)], np.float64)
    return TrackObservations(table[:, 4], colour, track, view)


def _hazelines_sigma(dataset, picks: list[int], shrunk: dict, airlight: np.ndarray, kind: str,
                     default_sigma: float) -> np.ndarray:
    """The per-channel median of −ln t / d over the SfM observations in ``picks``, t from haze-lines with
    ``airlight`` fixed (``default_sigma`` where no observation says anything)."""
    from ..hazelines import estimate_transmission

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
        trans = estimate_transmission(image, airlight, medium=kind)  # [h, w, 3]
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
        return np.median(np.concatenate(samples), axis=0)
    return np.full(3, default_sigma)


def initial_medium(dataset, cfg, gains: dict[int, np.ndarray] | None = None) -> MediumInit:
    """The starting airlight and extinction for ``cfg`` (the hybrid options) on ``dataset``; ``gains`` (view
    index -> RGB gain) are divided out of the photos' track colours before the track fit."""
    extent = scene_extent(dataset)
    train_idx = dataset.split("train")
    # a dataset loaded without its photos (rendering a trained run) starts from the defaults
    picks = _views_for_init(train_idx, cfg.init_views) if dataset.images else []
    shrunk = {i: _shrunk(np.asarray(dataset.images[i], np.float32)) for i in picks}
    up = tuple(float(x) for x in up_direction(dataset))
    default_sigma = 0.1 / extent
    if cfg.init == "default" or not picks:
        airlight = _default_airlight([im for im, _ in shrunk.values()]) if picks else np.full(3, 0.5)
        return MediumInit(airlight=tuple(float(a) for a in np.clip(airlight, 0.01, 1.0)),
                          sigma=(default_sigma,) * 3, sun_dir=up,
                          background=tuple(float(a) for a in np.clip(airlight, 0.01, 0.99)))
    from ..hazelines import estimate_airlight

    # water: the veiling light of the open-water region (TPAMI 2020); fog: Hough voting (ICCP 2017)
    airlight = np.median(np.array([estimate_airlight(im, medium=cfg.kind) for im, _ in shrunk.values()]), axis=0)
    airlight = np.clip(airlight, 0.01, 1.0)
    sigma, source = None, "haze-lines"
    # the two-extinction fit: water with --medium-water-tracks, fog with the veil ratio κ = σ_B / σ_D
    fog_ratio = cfg.kind == "fog" and getattr(cfg, "veil_ratio", "off") == "learn"
    water_tracks = (cfg.kind == "water" and getattr(cfg, "water_tracks", False)) or fog_ratio
    # water without the two-extinction fit: the same one-extinction fit as fog (β_B = β_D, the veil as its
    # airlight), which on the sweep's water gives β_D within 16 % where haze-lines gives half of it
    if cfg.init == "tracks" and cfg.kind in ("fog", "water") and not water_tracks:
        dist, colour, track, _ = track_observations(dataset, train_idx, gains=gains)
        if len(dist):
            # candidate σ: 0 and 80 log-spaced values from 10⁻³ to 10 per scene extent
            fit = fit_from_tracks(dist, colour, track, np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 80) / extent]))
            if fit.tracks >= MIN_FIT_TRACKS:
                # a medium that explains under _CLEAR_GAIN of the colour change with distance is not there
                # (texture aliasing or view-dependent shading left over): the medium starts nearly clear
                there = fit.residual ** 2 < (1 - _CLEAR_GAIN) * fit.residual_clear ** 2
                sigma = np.where(there & (fit.sigma > 0), fit.sigma, 1e-3 / extent)
                thick = there & (fit.sigma * np.median(dist) >= _THIN)
                airlight = np.where(thick, np.clip(fit.airlight, 0.01, 1.0), airlight)
                source = f"the tracks ({fit.tracks} points, {fit.observations} observations)"
    sigma_back = None
    if cfg.init == "tracks" and water_tracks:
        dist, colour, track, _ = track_observations(dataset, train_idx, gains=gains)
        if len(np.unique(track)) >= MIN_FIT_TRACKS:
            fit = fit_water_from_tracks(dist, colour, track, np.geomspace(1e-3, 10.0, 40) / extent)
            there = fit.residual ** 2 < (1 - _CLEAR_GAIN) * fit.residual_clear ** 2
            sigma = np.where(there & (fit.sigma_direct > 0), fit.sigma_direct, 1e-3 / extent)
            sigma_back = np.clip(np.where(there & (fit.sigma_back > 0), fit.sigma_back, 1e-3 / extent),
                                 1e-3 / extent, 10.0 / extent)
            thick = there & (fit.sigma_back * np.median(dist) >= _THIN)
            airlight = np.where(thick, np.clip(fit.veil, 0.01, 1.0), airlight)
            source = f"the tracks, two extinctions ({len(np.unique(track))} points, {len(dist)} observations)"
    if sigma is None:  # haze-lines' transmission only where the track fit did not give σ
        sigma = _hazelines_sigma(dataset, picks, shrunk, airlight, cfg.kind, default_sigma)
    sigma = np.clip(sigma, 1e-3 / extent, 10.0 / extent)
    if cfg.kind == "water" and sigma_back is None:
        sigma_back = sigma
    veil_ratio = (1.0, 1.0, 1.0)
    if fog_ratio and sigma_back is not None:  # fog keeps one field: σ_B enters as the ratio κ
        veil_ratio = tuple(float(r) for r in np.asarray(sigma_back) / sigma)
        info(f"train: the veil's extinction starts at κ = {np.array2string(np.asarray(veil_ratio), precision=3)} "
             "times the direct one")
    info(f"train: medium initialised from {source} on {len(picks)} views: airlight "
         f"{np.array2string(airlight, precision=3)}, extinction {np.array2string(sigma, precision=4)} per unit"
         + (f" (back-scatter {np.array2string(np.asarray(sigma_back), precision=4)})" if cfg.kind == "water" else ""))
    return MediumInit(airlight=tuple(float(a) for a in airlight), sigma=tuple(float(s) for s in sigma),
                      sigma_back=tuple(float(s) for s in sigma_back) if cfg.kind == "water" else None,
                      sun_dir=up, background=tuple(float(a) for a in np.clip(airlight, 0.01, 0.99)),
                      veil_ratio=veil_ratio)


def track_least_squares(track: np.ndarray, t: np.ndarray, y: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """Per track k (``track`` [N], indices 0..K−1) and channel, the b_k minimising Σ_n (y_n − b_k t_n)²:
    Σ t y / max(Σ t², ``floor``) over the track's observations (``t``, ``y`` [N, 3]) -> [K, 3]."""
    count = int(track.max()) + 1 if len(track) else 0
    num = np.stack([np.bincount(track, weights=t[:, c] * y[:, c], minlength=count) for c in range(3)], 1)
    den = np.stack([np.bincount(track, weights=t[:, c] ** 2, minlength=count) for c in range(3)], 1)
    return num / np.maximum(den, floor)


def dehazed_track_colours(dataset, start: MediumInit, gains: dict[int, np.ndarray] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """(xyz [K, 3], clean colour [K, 3]) of the SfM points seen in ≥ 2 training views, each point's colour
    taken out of the starting medium: per channel, the least-squares J of its observations
    I_n = J τ_D,n + A (1 − τ_B,n), τ = e^{−σ d_n} (d_n the camera-to-point distance),

        J = Σ_n τ_D,n (I_n − A (1 − τ_B,n)) / Σ_n τ_D,n²,

    clipped to [0, 1] (each photo's colours divided by its view's RGB gain where ``gains`` gives one). An
    SfM point's own colour is what the photos show of it, the medium included: a seed that starts from it
    starts with the haze in the Gaussians, and the first steps then thin the medium to match instead of
    clearing the colours (measured: docs/results.md, issue 33)."""
    dist, colour, track, _ = track_observations(dataset, dataset.split("train"), gains=gains)
    if not len(dist):
        return np.zeros((0, 3)), np.zeros((0, 3))
    counts = np.bincount(track, minlength=len(dataset.tracks))
    keep = counts[track] >= 2
    dist, colour, track = dist[keep], colour[keep], track[keep]
    sigma_d = np.asarray(start.sigma, np.float64)
    # fog's veil extinction is κ σ_D (κ = 1 without the veil ratio: σ itself)
    sigma_b = (np.asarray(start.sigma_back, np.float64) if start.sigma_back is not None
               else sigma_d * np.asarray(start.veil_ratio, np.float64))
    airlight = np.asarray(start.airlight, np.float64)
    t_d = np.exp(-dist[:, None] * sigma_d)  # [N, 3]
    veil = airlight * (1 - np.exp(-dist[:, None] * sigma_b))
    ids, inverse = np.unique(track, return_inverse=True)
    clean = np.clip(track_least_squares(inverse, t_d, colour - veil), 0.0, 1.0)
    xyz = np.array([dataset.tracks[int(k)].xyz for k in ids], np.float64).reshape(-1, 3)
    return xyz, clean
