"""The CUDA path against the CPU path, in one run: agreement and speed of gsplat vs the native kernel.

    .venv/bin/python benchmarks/bench_cuda.py [--configs 20k@160x120,100k@512x384]
        [--train-scene sample_data/fog | --train-work WORK] [--train-steps 300]

Prints one JSON line per configuration: forward and forward+backward milliseconds on each backend,
their ratio (cpu over cuda), and the largest differences of the rendered colour, alpha and depth and
the cosine similarity of each gradient between the two. Then one line of training on 1 GPU against N
GPUs (N = the visible devices, at least 2; NCCL, one rank per GPU, `train --devices N`): steps/s, views/s
and the scaling efficiency, from bench_distributed.py's speed measurement; with a single GPU the N-GPU
run is reported as skipped. Needs a CUDA device and gsplat
(`pip install -c constraints.txt -e '.[cuda]'`); without them it says so and exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_raster import make_scene  # noqa: E402  (the same random scenes as the CPU benchmark)

from pipelines.raster import Camera, GaussianParams, available_backends, rasterize  # noqa: E402


def timed_ms(fn, reps: int, sync) -> float:
    for _ in range(2):
        fn()
    sync()
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        sync()
        samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def run_backend(gp, colors, camera, backend: str, device: str, reps: int) -> dict:
    leaves = [t.detach().to(device).clone().requires_grad_(True)
              for t in (gp.means, gp.quats, gp.scales, gp.opacities, colors)]
    params = GaussianParams(*leaves[:4])
    cam = Camera(viewmat=camera.viewmat.to(device), K=camera.K.to(device), width=camera.width, height=camera.height)
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)

    def forward():
        with torch.no_grad():
            return rasterize(params, cam, leaves[4], backend=backend)

    def forward_backward():
        for leaf in leaves:
            leaf.grad = None
        out = rasterize(params, cam, leaves[4], backend=backend)
        (out.colors.sum() + out.depth.sum() + out.alpha.sum()).backward()
        return out

    out = forward_backward()
    return {
        "fwd_ms": timed_ms(forward, reps, sync),
        "fwdbwd_ms": timed_ms(forward_backward, reps, sync),
        "colors": out.colors.detach().cpu(), "alpha": out.alpha.detach().cpu(), "depth": out.depth.detach().cpu(),
        "grads": [leaf.grad.detach().cpu().flatten() for leaf in leaves],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="20k@160x120,100k@512x384")
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--train-scene", default=str(Path(__file__).resolve().parents[1] / "sample_data" / "fog"),
                        help="scene for the 1-vs-N-GPU training comparison (imported: needs pycolmap and open3d)")
    parser.add_argument("--train-work", default=None, help="a calibrated, seeded work folder to train on instead")
    parser.add_argument("--train-steps", type=int, default=300)
    parser.add_argument("--no-train", action="store_true", help="only the rasterizer comparison")
    args = parser.parse_args()
    if "cuda" not in available_backends():
        print("bench_cuda: needs a CUDA device and gsplat (pip install -c constraints.txt -e '.[cuda]')",
              file=sys.stderr)
        sys.exit(2)
    torch.set_num_threads(2)
    for config in args.configs.split(","):
        count, size = config.split("@")
        n = int(float(count.rstrip("k")) * 1000)
        width, height = (int(v) for v in size.split("x"))
        gp, colors, camera = make_scene(n, width, height)
        cpu = run_backend(gp, colors, camera, "cpu", "cpu", args.reps)
        gpu = run_backend(gp, colors, camera, "cuda", "cuda", args.reps)
        cosine = [float(torch.nn.functional.cosine_similarity(a, b, dim=0))
                  for a, b in zip(cpu["grads"], gpu["grads"])]
        print(json.dumps({
            "config": config, "device": torch.cuda.get_device_name(),
            "cpu_fwd_ms": round(cpu["fwd_ms"], 3), "cpu_fwdbwd_ms": round(cpu["fwdbwd_ms"], 3),
            "cuda_fwd_ms": round(gpu["fwd_ms"], 3), "cuda_fwdbwd_ms": round(gpu["fwdbwd_ms"], 3),
            "ratio": round(cpu["fwdbwd_ms"] / gpu["fwdbwd_ms"], 2),
            "max_abs_diff_colors": float((cpu["colors"] - gpu["colors"]).abs().max()),
            "max_abs_diff_alpha": float((cpu["alpha"] - gpu["alpha"]).abs().max()),
            "max_abs_diff_depth": float((cpu["depth"] - gpu["depth"]).abs().max()),
            "grad_cosine": dict(zip(["means", "quats", "scales", "opacities", "colors"], [round(c, 5) for c in cosine])),
        }), flush=True)
    if not args.no_train:
        from argparse import Namespace

        from bench_distributed import speed

        ranks = max(2, torch.cuda.device_count())
        line = speed(Namespace(scene=args.train_scene, work=args.train_work, steps=args.train_steps, ranks=ranks,
                               backend="cuda"), "cuda")
        print(json.dumps({**line, "bench": "cuda_1_vs_n_gpus", "gpu": torch.cuda.get_device_name()}), flush=True)


if __name__ == "__main__":
    main()
