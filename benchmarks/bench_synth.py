"""Rendering time per view of `scatter-recon synth` at 320×240, per preset (goal: < 1 s per view on 2 cores).

Times the renderer only (ray casting, shading, shadows, medium), not PNG/NPY writing. The clear preset is
the reference measured in the same run, so the ratios compare media on the same machine and load.

    python benchmarks/bench_synth.py [--views 6] [--size 320x240]

Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

GOAL_S_PER_VIEW = 1.0


def seconds_per_view(preset: str, views: int, size: tuple[int, int], repeats: int) -> float:
    from pipelines.synth.render import render_view
    from pipelines.synth.scene import default_scene
    from pipelines.synthesize import SynthConfig, build_cameras, build_lighting, build_medium, validate

    cfg = SynthConfig(out=Path("unused"), preset=preset, views=views, size=size)
    medium = build_medium(preset, validate(cfg))
    cameras, lighting, scene = build_cameras(cfg), build_lighting(cfg), default_scene()
    render_view(scene, lighting, cameras[0], medium)  # warm-up: texture loading and caches
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for cam in cameras:
            render_view(scene, lighting, cam, medium, chunk=cfg.chunk)
        best = min(best, (time.perf_counter() - t0) / len(cameras))
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=6)
    parser.add_argument("--size", default="320x240")
    parser.add_argument("--repeats", type=int, default=2, help="best of this many passes over the views")
    args = parser.parse_args()
    width, height = (int(x) for x in args.size.split("x"))
    presets = ("clear", "fog", "underwater")
    timings = {p: seconds_per_view(p, args.views, (width, height), args.repeats) for p in presets}
    print(json.dumps({
        "benchmark": "synth_render",
        "size": f"{width}x{height}",
        "views": args.views,
        "cpu_count": os.cpu_count(),
        "seconds_per_view": {p: round(t, 4) for p, t in timings.items()},
        "ratio_vs_clear": {p: round(t / timings["clear"], 3) for p, t in timings.items()},
        "goal_s_per_view": GOAL_S_PER_VIEW,
        "meets_goal": all(t < GOAL_S_PER_VIEW for t in timings.values()),
    }))


if __name__ == "__main__":
    main()
