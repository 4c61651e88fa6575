"""Data-parallel training: steps/s with 1 and N processes, the scaling efficiency, and the peak memory of
lazy photo loading on a 300-view scene.

    .venv/bin/python benchmarks/bench_distributed.py [--scene sample_data/fog] [--steps 200] [--ranks 2]
    .venv/bin/python benchmarks/bench_distributed.py --only-memory [--views 300] [--size 1280x720]
    .venv/bin/python benchmarks/bench_distributed.py --only-speed

Speed: the scene is imported (calibrate --colmap, seed); `train --model 3dgs --no-densify` (so the number
of Gaussians, and the cost of a step, stays put) runs --steps steps as
  * 1 process with every core (``single``): the reference;
  * 1 process with one thread per rank's share of the cores, one view per step (``single_1t``);
  * N ranks of one view (``--devices N``; gloo on the CPU, NCCL with one GPU each on CUDA).
Rates are timed from metrics.jsonl's elapsed_s between the logged rows after the first 20 % of the steps.
``views_per_s`` = steps/s × views per step. ``ratio`` = the N ranks' views/s ÷ the single process's
(the same machine, all its cores either way); ``scaling_efficiency`` = the N ranks' views/s ÷ (N × the
one-thread process's views/s), the textbook definition with each rank's resources held fixed.
On a GPU machine with fewer than N GPUs the N-rank run is skipped (NCCL puts one rank on each GPU).

Memory: a 300-view scene at --size (1280×720), rendered from 2000 random Gaussians on a ring of cameras
(`pipelines.synth.splats`, seconds instead of the 20 minutes `synth --preset fog` takes at that size: the
photos' content does not matter here), then in fresh processes
  * ``eager_reference``: every photo decoded to float32 at once, as train did before it read lazily;
  * ``train_default``: --memory-steps (300: every training view at least once, then the 38 test views of
    the final evaluation) of train --no-densify with the default --image-cache-mb (4096, all photos fit);
  * ``train_cache_256``: the same with --image-cache-mb 256;
  * ``ranks_2_cache_256``: the same as 2 ranks (--devices 2), the largest process's peak.
Each reports the peak resident memory (ru_maxrss) of its largest process; ``ratio`` = train_cache_256 ÷
eager_reference.

Prints one JSON line per measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_train import CLI, REPO, import_scene  # noqa: E402  (the same scene import as the training benchmark)


def peak_rss_mb(argv: list[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """(peak RSS of the largest process ``argv`` started, in MiB; wall seconds), in a fresh wrapper process so
    that RUSAGE_CHILDREN sees that command alone."""
    code = ("import json, resource, subprocess, sys, time; t = time.perf_counter(); "
            "subprocess.run(json.loads(sys.argv[1]), check=True); "
            "print(json.dumps([resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024, "
            "time.perf_counter() - t]))")
    out = subprocess.run([sys.executable, "-c", code, json.dumps(argv)], check=True, capture_output=True, text=True,
                         env=env)
    rss, wall = json.loads(out.stdout.strip().splitlines()[-1])
    return float(rss), float(wall)


def steps_per_second(run_dir: Path, steps: int) -> float:
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    timed = [r for r in rows if r["step"] >= max(1, steps // 5) and "test_psnr" not in r]
    first, last = timed[0], timed[-1]
    return (last["step"] - first["step"]) / (last["elapsed_s"] - first["elapsed_s"])


def speed(args, device_type: str) -> dict:
    """The speed line (see the module's docstring). ``args.work``, when set, is a calibrated and seeded work
    folder to copy instead of importing ``args.scene`` (the GPU machine has no open3d for `seed`)."""
    import shutil

    with tempfile.TemporaryDirectory(prefix="bench-dist-") as tmp:
        work = Path(tmp) / "work"
        if getattr(args, "work", None):
            for part in ("calibrate", "seed"):
                shutil.copytree(Path(args.work) / part, work / part)
        else:
            import_scene(Path(args.scene), work)
        cores = os.cpu_count() or 1
        common = [*CLI, "train", str(work), "--model", "3dgs", "--no-densify", "--max-steps", str(args.steps),
                  "--log-every", "5", "--eval-every", "0", "--checkpoint-every", str(args.steps), "--backend",
                  args.backend]
        runs = {"single": ([], {}), "single_1t": (["--num-threads", str(max(1, cores // args.ranks))], {}),
                f"ranks_{args.ranks}": (["--devices", str(args.ranks)], {})}
        if device_type == "cuda":  # one GPU per rank; threads do not matter there
            import torch

            runs.pop("single_1t")
            if torch.cuda.device_count() < args.ranks:
                runs.pop(f"ranks_{args.ranks}")
        out: dict = {"bench": "distributed_speed", "scene": str(args.scene), "steps": args.steps,
                     "device": device_type, "cores": cores, "ranks": args.ranks,
                     "backend": "nccl" if device_type == "cuda" else "gloo"}
        for name, (extra, env) in runs.items():
            done = subprocess.run([*common, "--run-name", name, *extra], env={**os.environ, **env},
                                  capture_output=True, text=True)
            if done.returncode != 0:
                raise SystemExit(f"{name} failed: {done.stderr.strip().splitlines()[-1:]}")
            rate = steps_per_second(work / "train" / name, args.steps)
            views = 1 if not name.startswith("ranks") else args.ranks
            out[name] = {"steps_per_s": round(rate, 3), "views_per_s": round(rate * views, 3)}
        key = f"ranks_{args.ranks}"
        if key in out:
            out["ratio"] = round(out[key]["views_per_s"] / out["single"]["views_per_s"], 3)
            one = out.get("single_1t", out["single"])  # on CUDA one GPU is one rank's share
            out["scaling_efficiency"] = round(out[key]["views_per_s"] / (args.ranks * one["views_per_s"]), 3)
        else:
            out["skipped"] = f"{args.ranks} ranks need {args.ranks} GPUs"
        return out


EAGER = """
import sys, numpy as np
from pipelines.scene.dataset import load_dataset
data = load_dataset(sys.argv[1], image_cache_mb=0)
images = [np.ascontiguousarray(data.images[i]) for i in range(len(data.images))]  # float32, all at once
print(sum(im.nbytes for im in images))
"""


def memory(args) -> dict:
    from pipelines.synth.splats import splat_workspace

    w, h = (int(v) for v in args.size.split("x"))
    with tempfile.TemporaryDirectory(prefix="bench-mem-") as tmp:
        t0 = time.perf_counter()
        work = splat_workspace(Path(tmp) / "work", n_views=args.views, width=w, height=h, n_gaussians=2000)
        out: dict = {"bench": "distributed_memory", "views": args.views, "size": f"{w}x{h}",
                     "scene_s": round(time.perf_counter() - t0, 1), "steps": args.memory_steps,
                     "float32_photos_mb": round(args.views * w * h * 12 / 2**20, 1),
                     "uint8_photos_mb": round(args.views * w * h * 3 / 2**20, 1)}
        rss, _ = peak_rss_mb([sys.executable, "-c", EAGER, str(work / "calibrate")],
                             env={**os.environ, "PYTHONPATH": str(REPO)})
        out["eager_reference"] = {"peak_rss_mb": round(rss, 1)}
        train = [*CLI, "train", str(work), "--model", "3dgs", "--no-densify", "--max-steps", str(args.memory_steps),
                 "--eval-every", "0", "--checkpoint-every", str(args.memory_steps), "--backend", args.backend]
        for name, extra in (("train_default", []), ("train_cache_256", ["--image-cache-mb", "256"]),
                            ("ranks_2_cache_256", ["--image-cache-mb", "256", "--devices", "2"])):
            rss, wall = peak_rss_mb([*train, "--run-name", name, *extra])
            out[name] = {"peak_rss_mb": round(rss, 1), "wall_s": round(wall, 1)}
        out["ratio"] = round(out["train_cache_256"]["peak_rss_mb"] / out["eager_reference"]["peak_rss_mb"], 3)
        return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default=str(REPO / "sample_data" / "fog"))
    parser.add_argument("--work", default=None, help="a calibrated and seeded work folder to use instead of --scene")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--ranks", type=int, default=2)
    parser.add_argument("--backend", default="auto")
    parser.add_argument("--views", type=int, default=300)
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--memory-steps", type=int, default=300)
    parser.add_argument("--only-speed", action="store_true")
    parser.add_argument("--only-memory", action="store_true")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from pipelines.train import training_device

    device_type = training_device(args.backend).type
    if not args.only_memory:
        print(json.dumps(speed(args, device_type)), flush=True)
    if not args.only_speed:
        print(json.dumps(memory(args)), flush=True)


if __name__ == "__main__":
    main()
