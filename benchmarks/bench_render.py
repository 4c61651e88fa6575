"""Rendering rate of `scatter-recon render` (issue #9): frames per second at the sample scene's size and at
1280×720, on the CPU (and with gsplat on CUDA when a GPU and gsplat are present).

    .venv/bin/python benchmarks/bench_render.py [--scene sample_data/fog] [--model hybrid] [--steps 1000]
                                                [--repeats 3] [--threads 2] [--work DIR]

The scene is imported (calibrate --colmap, seed) into a temporary workspace and trained for --steps
(or --work names a workspace with a finished run of --model). Timed: the render stage's per-view work
(`pipelines.render._render_view`: every component, copied to numpy) over the test views, --repeats
passes, after one warm-up pass; 1280×720 uses the same cameras with intrinsics scaled to that size
(same field of view). The reference, measured in the same run on the same Gaussians and cameras: the
Gaussians alone, rendered as plain 3DGS (no medium, one RGB pass); ``ratio`` = fps ÷ reference fps.
Goal: ≥ 10 FPS at the sample size on the CPU. One JSON line per device and size.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
CLI = [sys.executable, "-m", "scattercli.main", "-q"]
GOAL_FPS = 10.0

from bench_train import import_scene  # noqa: E402


def resized(view, width: int, height: int):
    K = np.array(view.K, np.float64)
    K[0] *= width / view.width
    K[1] *= height / view.height
    return replace(view, K=K, width=width, height=height)


def rate(fn, views, repeats: int) -> float:
    for view in views:  # warm-up (and kernel builds)
        fn(view)
    t0 = time.perf_counter()
    for _ in range(repeats):
        for view in views:
            fn(view)
    return repeats * len(views) / (time.perf_counter() - t0)


def measure(model, dataset, step: int, cfg, device: torch.device, backend: str, repeats: int) -> list[dict]:
    from pipelines.model.splat import GaussianSplatModel
    from pipelines.scene.views import camera_from_view
    from pipelines.render import _render_view
    from pipelines.train import sh_degree_at

    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    base = [dataset.views[i] for i in dataset.split("test")]
    rows = []
    for width, height in ((base[0].width, base[0].height), (1280, 720)):
        views = [resized(v, width, height) for v in base]

        def full(view):
            _render_view(model, view, degree, backend, device)

        @torch.no_grad()
        def plain(view):
            out = GaussianSplatModel.render(model, camera_from_view(view, device), sh_degree=degree, backend=backend)
            out.rgb.cpu()

        fps, ref = rate(full, views, repeats), rate(plain, views, repeats)
        rows.append({"bench": "render", "device": device.type, "backend": backend, "model": cfg.model,
                     "size": [width, height], "gaussians": model.num_gaussians, "views": len(views),
                     "fps": round(fps, 2), "reference_fps_plain_3dgs": round(ref, 2), "ratio": round(fps / ref, 3),
                     "goal_fps": GOAL_FPS if device.type == "cpu" and width == base[0].width else None,
                     "meets_goal": (fps >= GOAL_FPS) if device.type == "cpu" and width == base[0].width else None,
                     "threads": torch.get_num_threads()})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=REPO / "sample_data" / "fog")
    parser.add_argument("--model", default="hybrid")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--work", type=Path, default=None, help="a workspace with a finished run of --model")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from pipelines.raster.api import available_backends
    from pipelines.train import load_run

    with tempfile.TemporaryDirectory() as tmp:
        work = args.work
        if work is None:
            work = import_scene(args.scene, Path(tmp) / "work")
            medium = ["--medium", "water" if "underwater" in args.scene.name else "fog"] if args.model != "3dgs" else []
            subprocess.run([*CLI, "train", str(work), "--model", args.model, "--max-steps", str(args.steps),
                            "--eval-every", "0", "--checkpoint-every", str(args.steps), "--backend", "cpu",
                            "--num-threads", str(args.threads), *medium], check=True)
        run_dir = work / "train" / args.model
        devices = [("cpu", "cpu")] + ([("cuda", "cuda")] if "cuda" in available_backends() else [])
        for device_name, backend in devices:
            model, dataset, cfg, step = load_run(run_dir, device_name, load_images=False)
            for row in measure(model, dataset, step, cfg, torch.device(device_name), backend, args.repeats):
                print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
