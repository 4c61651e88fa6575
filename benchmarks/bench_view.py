"""Frame rate and first image of `scatter-recon view` (issue 25), per model, on the CPU.

    .venv/bin/python benchmarks/bench_view.py [--scene sample_data/fog] [--models 3dgs,hybrid,full,nerf]
                                              [--steps 1000] [--poses 24] [--threads 2] [--work DIR]

The scene is imported (calibrate --colmap, seed) into a temporary workspace (or --work, kept) and each
model without a run there trained for --steps (NeRF for --nerf-steps: its render costs the same after few
steps). Timed through the viewer's own path
(`pipelines.view.Scene`: `render_frame`, then `display` and the JPEG encode the browser receives), at
the photos' size and with the still's long side at 1280 (``--max-sizes``: the view of a real photo):

- ``first_image_s``: the first still after the run is loaded (the first camera, the photo's size), as a
  tab that has just connected gets it;
- ``moving_fps``: --poses cameras on an arc around the first training camera at the preview size
  (``--preview-scale`` 0.5 of each side), as while the camera moves; ``still_fps`` the same at full size;
- ``browser_first_image_s`` (with chromium): the viewer serving from this process, the page opened in
  headless chromium, until the tab's first image leaves the server (page load, the viewer's JavaScript
  and software WebGL start-up included; ``browser_connect_s`` until the tab connects); None without
  chromium. Polling screenshots instead would slow the page it measures on 2 cores.

Reference, measured in the same run on the same model: the `render` stage's rate at the photos' size
(`render_frame` alone, no display or encode); ``ratio`` = moving_fps ÷ that rate. Goals: first image
≤ 3 s (in the browser where it can be measured) and ≥ 5 FPS while moving, on 2 cores. One JSON line per
model.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))
CLI = [sys.executable, "-m", "scattercli.main", "-q"]
GOAL_FIRST_S = 3.0
GOAL_MOVING_FPS = 5.0

from bench_train import import_scene  # noqa: E402


def arc(c2w: np.ndarray, radius: float, n: int) -> list[np.ndarray]:
    """``n`` poses turning about the point ``radius`` ahead of ``c2w`` by up to ±15°, as a user orbits."""
    target = c2w[:3, 3] + c2w[:3, 2] * radius
    poses = []
    for angle in np.radians(np.linspace(-15, 15, n)):
        c, s = np.cos(angle), np.sin(angle)
        turn = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # about the camera's own y axis
        rot = c2w[:3, :3] @ turn
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rot, target - rot[:, 2] * radius
        poses.append(pose)
    return poses


def encode(image: np.ndarray, quality: int) -> int:
    import cv2

    ok, buf = cv2.imencode(".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return len(buf)


def measure(work: Path, run: str, poses: int, preview: float, max_size: int = 0) -> dict:
    from pipelines.model.frames import display
    from pipelines.scene.views import camera_from_view, view_pose
    from pipelines.view import JPEG_QUALITY, Scene, ViewConfig

    t0 = time.perf_counter()  # loading includes the viewer's first, cost-measuring render
    scene = Scene(ViewConfig(work=work, run_name=run, backend="cpu", preview_scale=preview, max_size=max_size))
    load_s = time.perf_counter() - t0
    view = scene.train_views[0]
    c2w, fov = view_pose(view)
    aspect = view.width / view.height

    def shown(pose: np.ndarray, still: bool) -> None:
        # as a tab's thread does: the moving size from the model's measured cost
        camera = scene.camera(pose, fov, aspect, 1.0 if still else scene.moving_scale(aspect))
        frame = scene.frame(camera, measure=still)
        encode(display(frame, "rgb", 1.0), JPEG_QUALITY[int(still)])

    still = scene.camera(c2w, fov, aspect)
    t0 = time.perf_counter()
    shown(c2w, False)  # a tab's first image: its camera has just been set, so it is a moving one
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    shown(c2w, True)
    first_still_s = time.perf_counter() - t0
    moving = scene.camera(c2w, fov, aspect, scene.moving_scale(aspect))
    path = arc(c2w, float(scene.dataset.scene_radius), poses)
    rates = {}
    for label, is_still in (("moving", False), ("still", True)):
        # a slow still (over 1 s) is timed on a quarter of the poses
        timed = path[: max(2, poses // 4)] if is_still and first_still_s > 1 else path
        t0 = time.perf_counter()
        for pose in timed:
            shown(pose, is_still)
        rates[label] = len(timed) / (time.perf_counter() - t0)
    camera = camera_from_view(view)
    scene.frame(camera)
    reps = max(2, len(path) // 2) if first_still_s < 1 else 2
    t0 = time.perf_counter()
    for _ in range(reps):
        scene.frame(camera)
    reference = reps / (time.perf_counter() - t0)
    return {"model": scene.model.name, "run": run, "gaussians": scene.model.num_gaussians if scene.model.gaussians
            is not None else 0, "still_size": [still.width, still.height],
            "moving_size": [moving.width, moving.height], "load_s": round(load_s, 3),
            "first_image_s": round(first_s, 3), "first_still_s": round(first_still_s, 3),
            "moving_fps": round(rates["moving"], 2), "still_fps": round(rates["still"], 2),
            "reference_render_fps": round(reference, 2), "ratio": round(rates["moving"] / reference, 3)}


def browser_first_image(work: Path, run: str, port: int) -> dict | None:
    """Seconds from opening the page to the tab's connection and to its first image leaving the server (the
    viewer in this process, the page in headless chromium); None without chromium."""
    from tests.browser import Browser, find_chromium

    from pipelines.view import Scene, ViewConfig, Viewer

    if find_chromium() is None:
        return None
    scene = Scene(ViewConfig(work=work, run_name=run, backend="cpu", port=port))
    with tempfile.TemporaryDirectory() as tmp:
        viewer = Viewer(scene, "127.0.0.1", port, Path(tmp))
        try:
            with Browser(800, 600) as browser:
                t0 = time.monotonic()
                browser.call("Page.navigate", url=f"http://127.0.0.1:{port}/")
                while time.monotonic() - t0 < 60:
                    done = [c for c in list(viewer.clients.values()) if c.first_image_s is not None]
                    if done:
                        return {"connect_s": done[0].connected - t0, "first_image_s": done[0].first_image_at - t0}
                    time.sleep(0.01)
                return {"connect_s": float("inf"), "first_image_s": float("inf")}
        finally:
            viewer.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=REPO / "sample_data" / "fog")
    parser.add_argument("--models", default="3dgs,hybrid,full,nerf")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--nerf-steps", type=int, default=200)
    parser.add_argument("--poses", type=int, default=24)
    parser.add_argument("--preview-scale", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--port", type=int, default=8790)
    parser.add_argument("--max-sizes", default="0,1280",
                        help="still long sides to measure (0: the photos'; 1280: a real photo's size)")
    parser.add_argument("--work", type=Path, default=None,
                        help="a workspace to use (and keep): the scene is imported and a model trained there where "
                             "it has no run yet")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    models = [m for m in args.models.split(",") if m]
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp) / "work"
        if not (work / "seed").is_dir():
            import_scene(args.scene, work)
        medium = ["--medium", "water" if "underwater" in args.scene.name else "fog"]
        for model in models:
            if (work / "train" / model / "manifest.json").exists():
                continue
            # a NeRF's render costs the same after few steps (its networks have a fixed size)
            steps = args.nerf_steps if model == "nerf" else args.steps
            subprocess.run([*CLI, "train", str(work), "--model", model, "--max-steps", str(steps),
                            "--eval-every", "0", "--checkpoint-every", str(steps), "--backend", "cpu",
                            "--num-threads", str(args.threads), *(medium if model in ("hybrid", "full") else [])],
                           check=True)
        for model, max_size in [(m, int(x)) for m in models for x in args.max_sizes.split(",")]:
            row = {"bench": "view", "device": "cpu", "threads": torch.get_num_threads(), "max_size": max_size,
                   **measure(work, model, args.poses, args.preview_scale, max_size)}
            page = browser_first_image(work, model, args.port) if max_size == 0 else None
            row["browser_connect_s"] = None if page is None else round(page["connect_s"], 3)
            row["browser_first_image_s"] = None if page is None else round(page["first_image_s"], 3)
            first = row["browser_first_image_s"] if page is not None else row["first_image_s"]
            row.update(goal_first_image_s=GOAL_FIRST_S, goal_moving_fps=GOAL_MOVING_FPS,
                       meets_goal=bool(first <= GOAL_FIRST_S and row["moving_fps"] >= GOAL_MOVING_FPS))
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
