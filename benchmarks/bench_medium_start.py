"""What the medium's start reads off a scene, against the truth, and whether one airlight can hold its veil.

    .venv/bin/python benchmarks/bench_medium_start.py work/generalize/mi-fog-dense-sweep-*/  # a bench_generalize scene
    .venv/bin/python benchmarks/bench_medium_start.py DIR ... --footprint 1,2,3,5
    .venv/bin/python benchmarks/bench_medium_start.py DIR --workspace work-clean   # the same views, clean photos

DIR is a scene directory of `bench_generalize.py`'s cache (its ``scene/`` with gt/ and ``work/calibrate``;
``work-clean/`` is the ceiling's workspace, the same views and points with the clean images).
One JSON line per scene (and footprint):

- the one-extinction track fit of the medium's start (`pipelines.model.medium_init.fit_from_tracks`, as
  `train` runs it): σ and A per channel, the share of the tracks' colour change it explains (a clear
  synth scene: 2–3 %), and its σ over the true extinction (gt/medium.json's ``density``, ``beta_d`` or
  ``sigma``) as ``sigma_ratio``;
- the veil profile: the median of S / (1 − t) (gt/inscatter over one minus gt/transmission, averaged over
  the channels) over the surface pixels with 0.05 < t < 0.9, per quartile of true distance, and the
  farthest quartile's over the nearest's as ``veil_ratio``: 1 where one airlight holds the veil (SPEC §1),
  above 1 where multiple scattering makes it grow with distance.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def true_extinction(medium: dict) -> list[float] | None:
    for key in ("beta_d", "sigma", "density"):
        value = medium.get(key)
        if value is not None:
            return [float(v) for v in (value if isinstance(value, list) else [value] * 3)]
    return None


def veil_profile(gt: Path) -> list[float] | None:
    rows = []
    for path in sorted((gt / "inscatter").glob("*.npy")):
        scatter = np.load(path)
        trans = np.load(gt / "transmission" / path.name)
        depth = np.load(gt / "depth" / path.name)
        if trans.ndim == 2:
            trans = np.repeat(trans[..., None], 3, -1)
        mean_t = trans.mean(-1)
        ok = np.isfinite(depth) & (mean_t > 0.05) & (mean_t < 0.9)
        rows.append(np.c_[depth[ok], (scatter[ok] / (1 - trans[ok])).mean(-1)])
    if not rows:
        return None
    table = np.concatenate(rows)
    edges = np.percentile(table[:, 0], [0, 25, 50, 75, 100])
    return [float(np.median(table[(table[:, 0] >= lo) & (table[:, 0] <= hi), 1]))
            for lo, hi in zip(edges[:-1], edges[1:])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenes", nargs="+", type=Path)
    parser.add_argument("--workspace", default="work", help="the workspace under DIR whose tracks are fitted "
                                                             "[work; work-clean: the clean images]")
    parser.add_argument("--footprint", default="1", help="comma-separated half-widths (pixels) of the track "
                                                          "colour window [1, the default of train]")
    args = parser.parse_args()
    from pipelines.model import medium_init
    from pipelines.model.gaussians import scene_extent
    from pipelines.scene.dataset import load_dataset

    for root in args.scenes:
        dataset = load_dataset(root / args.workspace / "calibrate")
        gt = root / "scene" / "gt"
        medium = json.loads((gt / "medium.json").read_text()) if (gt / "medium.json").exists() else {}
        truth, veil = true_extinction(medium), veil_profile(gt)
        extent = scene_extent(dataset)
        sigmas = np.concatenate([[0.0], np.geomspace(1e-3, 10.0, 80) / extent])
        for footprint in (float(f) for f in args.footprint.split(",")):
            dist, colour, track, _ = medium_init.track_observations(dataset, dataset.split("train"), footprint)
            fit = medium_init.fit_from_tracks(dist, colour, track, sigmas)
            explained = 1 - fit.residual ** 2 / np.maximum(fit.residual_clear ** 2, 1e-30)
            line = {"bench": "medium_start", "scene": root.name, "workspace": args.workspace, "footprint_px": footprint,
                    "sigma": np.round(fit.sigma, 4).tolist(), "airlight": np.round(fit.airlight, 3).tolist(),
                    "explained": np.round(explained, 3).tolist(), "sigma_true": truth,
                    "sigma_ratio": (np.round(fit.sigma / np.maximum(truth, 1e-12), 3).tolist() if truth else None),
                    "veil_by_distance_quartile": None if veil is None else [round(v, 3) for v in veil],
                    "veil_ratio": None if veil is None else round(veil[-1] / veil[0], 3)}
            print(json.dumps(line), flush=True)


if __name__ == "__main__":
    main()
