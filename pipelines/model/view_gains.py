"""Each training photo's RGB gain (exposure and white balance), read off the SfM tracks before training.

A camera that changes exposure between photos multiplies each photo's colours by its own gain g_v (per
channel). Read through a surface point seen in several photos, that gain looks like the point changing
colour from view to view, which the medium's start from the tracks (`medium_init.fit_from_tracks`) cannot
tell from haze: on a jittered fog scene it found no haze at all and the medium stayed empty (issue 23).
So with ``--appearance affine`` the gains are estimated first, divided out of the track colours the medium
starts from, and the per-view colour maps start at them.

The model of an observation n of track k in view v, at distance d_n, is the track fit's, times the gain:

    I_n = g_v (A + (J_k − A) e^{−σ d_n}).

It is fitted by alternation: the medium (σ, A) and each J_k by `fit_from_tracks` on the colours divided by
the current gains; each view's gain, per channel, the median over its observations of I_n / Î_n (Î_n the
fit's gain-free colour, robust to occlusions and to points SfM misplaced); the gains scaled to a mean of
1, as the centred maps of `appearance.ViewAppearance` are (a gain common to every photo belongs to the
scene). Views that see too few tracks keep the mean gain.
"""

from __future__ import annotations

import numpy as np

from .gaussians import scene_extent
from .medium_init import fit_from_tracks, track_least_squares, track_observations

MIN_VIEW_OBSERVATIONS = 20  # a view seen in fewer observations than this keeps the mean gain
_DARK = 0.03  # observations darker than this (fitted or observed) say little about a ratio


def fit_view_gains(distance: np.ndarray, colour: np.ndarray, track: np.ndarray, view: np.ndarray,
                   sigmas: np.ndarray, rounds: int = 3, inner: int = 10) -> dict[int, np.ndarray]:
    """view index -> RGB gain [3] (mean 1 over the views given) of the observations (`TrackObservations`'
    fields); ``sigmas`` the extinction candidates of `fit_from_tracks`. ``rounds`` fits of the medium, each
    followed by ``inner`` updates of the gains and the tracks' colours under it."""
    views = np.unique(view)
    if not len(views):
        return {}
    counts = np.bincount(track, minlength=int(track.max()) + 1)
    keep = counts[track] >= 2
    distance, colour, track, view = distance[keep], colour[keep].astype(np.float64), track[keep], view[keep]
    slot = np.searchsorted(views, view)
    gains = np.ones((len(views), 3))
    seen = np.bincount(slot, minlength=len(views)) >= MIN_VIEW_OBSERVATIONS
    if not len(distance) or not seen.any():
        return {int(v): gains[k] for k, v in enumerate(views)}
    _, track = np.unique(track, return_inverse=True)
    for _ in range(rounds):
        fit = fit_from_tracks(distance, colour / gains[slot], track, sigmas)
        t = np.exp(-distance[:, None] * fit.sigma)  # [N, 3]
        for _ in range(inner):
            b = track_least_squares(track, t, colour / gains[slot] - fit.airlight, floor=1e-30)  # J_k − A
            fitted = fit.airlight + b[track] * t  # Î_n, gain-free
            ok = (fitted > _DARK) & (colour > _DARK)
            ratio = np.log(np.where(ok, colour, 1.0)) - np.log(np.where(ok, fitted, 1.0))
            new = gains.copy()
            for k in np.flatnonzero(seen):
                rows = slot == k
                for c in range(3):
                    values = ratio[rows & ok[:, c], c]
                    if len(values) >= MIN_VIEW_OBSERVATIONS:
                        new[k, c] = np.exp(np.median(values))
            new[~seen] = new[seen].mean(axis=0)
            gains = new / new.mean(axis=0)
    return {int(v): gains[k] for k, v in enumerate(views)}


def estimate_view_gains(dataset, views: list[int]) -> dict[int, np.ndarray]:
    """view index -> RGB gain of each of ``views`` (training views of a dataset with its photos and
    SfM tracks), mean 1; every gain 1 where the tracks say nothing."""
    obs = track_observations(dataset, views)
    if not len(obs.distance):
        return {int(v): np.ones(3) for v in views}
    extent = scene_extent(dataset)
    sigmas = np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 40) / extent])
    found = fit_view_gains(obs.distance, obs.colour, obs.track, obs.view, sigmas)
    return {int(v): found.get(int(v), np.ones(3)) for v in views}
