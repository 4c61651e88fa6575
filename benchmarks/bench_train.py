"""Training speed (and, with --quality, the clear-scene quality bar) of `scatter-recon train`.

    .venv/bin/python benchmarks/bench_train.py [--scene sample_data/fog] [--steps 300] [--threads 2]
    .venv/bin/python benchmarks/bench_train.py --model hybrid [--steps 300]
    .venv/bin/python benchmarks/bench_train.py --quality [--quality-steps 1500]

--model hybrid: 3dgs and hybrid are trained one after the other on the same imported scene, each in a
fresh process (so that each reports its own peak RSS), and the line gives both rates and
``step_time_ratio`` = hybrid's seconds per step ÷ 3dgs's (issue 24's goal: ≤ 1.3 on the CPU) and hybrid's peak
RSS (the goal: < 1.5 GB). --model full does the same against hybrid: the consistency terms may add at
most 10 % to the step time (issue 24's goal, ratio ≤ 1.1). --repeats N interleaves N runs of each and
keeps each model's fastest.

Speed: the scene is imported (calibrate --colmap, seed) into a temporary workspace, trained for --steps
with the default schedule for that many steps, and iterations/s are measured over the logged steps
(set-up and the final test evaluation excluded). The reference, measured in the same process: the raw
rasterizer forward+backward on the seed Gaussians for the same views, as iterations/s; ``ratio`` =
train it/s ÷ raster it/s (the share of a step that rasterization is, given the growth of N).
Quality: `scatter-recon synth --preset clear`, then train --quality-steps; prints test PSNR and wall time
(the bar: ≥ 28 dB within 180 s on 2 cores).

Prints one JSON line per measurement.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "scattercli.main", "-q"]


def import_scene(scene: Path, work: Path) -> Path:
    model = scene / "sparse" / "0" if (scene / "sparse" / "0").is_dir() else scene / "sparse"
    subprocess.run([*CLI, "calibrate", str(scene / "images"), "-o", str(work), "--colmap", str(model)], check=True)
    subprocess.run([*CLI, "seed", str(work)], check=True)
    return work


def raster_reference(work: Path, backend: str, reps: int = 20) -> float:
    """Forward+backward of the rasterizer alone on the seed Gaussians, iterations/s over the train views."""
    from pipelines.io.ply import read_gaussian_ply
    from pipelines.model.splat import build_3dgs
    from pipelines.scene.dataset import load_dataset
    from pipelines.scene.views import camera_from_view
    from pipelines.train import TrainConfig, resolve

    cfg = resolve(TrainConfig(work=work))
    dataset = load_dataset(work / "calibrate")
    model = build_3dgs(read_gaussian_ply(work / "seed" / "gaussians_init.ply"), dataset, cfg)
    cams = [camera_from_view(dataset.views[i]) for i in dataset.split("train")]
    for cam in cams[:3]:  # warm-up (and the native build, if any)
        model.render(cam, sh_degree=0, backend=backend).rgb.sum().backward()
    t0 = time.perf_counter()
    for k in range(reps):
        model.render(cams[k % len(cams)], sh_degree=0, backend=backend).rgb.sum().backward()
    return reps / (time.perf_counter() - t0)


def train(work: Path, steps: int, backend: str, threads: int, eval_every: int = 0,
          model: str = "3dgs") -> tuple[dict, list[dict], float]:
    from pipelines.train import TrainConfig, run

    t0 = time.perf_counter()
    run_dir = run(TrainConfig(work=work, model=model, max_steps=steps, backend=backend, num_threads=threads, force=True,
                              eval_every=eval_every, checkpoint_every=max(steps, 1), log_every=10))
    wall = time.perf_counter() - t0
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return json.loads((run_dir / "manifest.json").read_text()), rows, wall


def speed(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        work = import_scene(args.scene.resolve(), Path(tmp) / "work")
        reference = raster_reference(work, args.backend)
        manifest, rows, wall = train(work, args.steps, args.backend, args.threads)
        # rows before the last one carry no test evaluation; the first row absorbs the warm-up
        first, last = rows[0], rows[-2]
        its = (last["step"] - first["step"]) / (last["elapsed_s"] - first["elapsed_s"])
        return {"bench": "train_speed", "scene": str(args.scene), "backend": args.backend, "threads": args.threads,
                "steps": args.steps, "iters_per_s": round(its, 2), "raster_fwdbwd_iters_per_s": round(reference, 2),
                "ratio_train_to_raster": round(its / reference, 3),
                "num_gaussians_start": rows[0]["num_gaussians"], "num_gaussians_end": rows[-1]["num_gaussians"],
                "test_psnr": round(manifest["result"]["test_psnr"], 3), "wall_s": round(wall, 1)}


def one_model(args) -> dict:
    """Train ``args.single`` on the already imported ``args.work``; rate over the logged steps, peak RSS."""
    import resource

    manifest, rows, wall = train(args.work, args.steps, args.backend, args.threads, model=args.single)
    first, last = rows[0], rows[-2]
    its = (last["step"] - first["step"]) / (last["elapsed_s"] - first["elapsed_s"])
    return {"model": args.single, "iters_per_s": round(its, 2), "wall_s": round(wall, 1),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
            "num_gaussians_end": rows[-1]["num_gaussians"], "test_psnr": round(manifest["result"]["test_psnr"], 3)}


# --model X is timed against REFERENCE[X], with the goal on X's seconds per step ÷ the reference's
REFERENCE = {"hybrid": ("3dgs", 1.3), "full": ("hybrid", 1.1)}  # issue 24's goals


def compare_models(args) -> dict:
    reference, goal = REFERENCE.get(args.model, ("3dgs", 1.5))
    with tempfile.TemporaryDirectory() as tmp:
        work = import_scene(args.scene.resolve(), Path(tmp) / "work")
        runs: dict[str, list[dict]] = {reference: [], args.model: []}
        for _ in range(args.repeats):  # interleaved, so that drifts of a shared machine hit both alike
            for model in (reference, args.model):
                out = subprocess.run([sys.executable, __file__, "--single", model, "--work", str(work), "--steps",
                                      str(args.steps), "--threads", str(args.threads), "--backend", args.backend],
                                     check=True, capture_output=True, text=True)
                runs[model].append(json.loads(out.stdout.strip().splitlines()[-1]))
    # the fastest of each model's repeats: noise on a shared machine only ever slows a run down
    results = {m: max(r, key=lambda row: row["iters_per_s"]) for m, r in runs.items()}
    ref, new = results[reference], results[args.model]
    ratio = ref["iters_per_s"] / new["iters_per_s"]
    return {"bench": "train_speed_models", "scene": str(args.scene), "backend": args.backend, "threads": args.threads,
            "steps": args.steps, "repeats": args.repeats, "reference": reference, "models": results,
            "all_iters_per_s": {m: [row["iters_per_s"] for row in r] for m, r in runs.items()},
            "step_time_ratio": round(ratio, 3), "goal_step_time_ratio": goal,
            f"{args.model}_peak_rss_mb": new["peak_rss_mb"], "goal_peak_rss_mb": 1536,
            "passes": bool(ratio <= goal and new["peak_rss_mb"] < 1536)}


def quality(args) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        scene = Path(tmp) / "clear"
        subprocess.run([*CLI, "synth", str(scene), "--preset", "clear"], check=True)
        work = import_scene(scene, Path(tmp) / "work")
        t0 = time.perf_counter()
        manifest, rows, wall = train(work, args.quality_steps, args.backend, args.threads,
                                     eval_every=max(1, args.quality_steps // 4))
        evals = [(r["step"], round(r["test_psnr"], 2), r["elapsed_s"]) for r in rows if "test_psnr" in r]
        psnr = manifest["result"]["test_psnr"]
        return {"bench": "train_quality", "scene": "synth --preset clear (200x150, 24 views)", "backend": args.backend,
                "threads": args.threads, "steps": args.quality_steps, "test_psnr": round(psnr, 3),
                "train_wall_s": round(wall, 1), "evals_step_psnr_elapsed": evals,
                "num_gaussians_end": rows[-1]["num_gaussians"], "passes": bool(psnr >= 28.0 and wall <= 180.0),
                "elapsed_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", type=Path, default=REPO / "sample_data" / "fog")
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--backend", default="cpu")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--model", default="3dgs",
                        help="hybrid: time hybrid against 3dgs; full: full against hybrid (in the same run)")
    parser.add_argument("--repeats", type=int, default=1, help="interleaved runs of each model (the fastest counts)")
    parser.add_argument("--single", default=None, help=argparse.SUPPRESS)  # internal: one model, one process
    parser.add_argument("--work", type=Path, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--quality", action="store_true", help="run the clear-scene quality bar instead")
    parser.add_argument("--quality-steps", type=int, default=1500)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.single:
        result = one_model(args)
    elif args.quality:
        result = quality(args)
    elif args.model != "3dgs":
        result = compare_models(args)
    else:
        result = speed(args)
    print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
