"""Rasterizer timings: native CPU kernel vs the torch twin, forward and forward+backward.

    .venv/bin/python benchmarks/bench_raster.py [--configs 20k@160x120,100k@512x384] [--reps 15]

Prints one JSON line per configuration (medians after warm-up, torch.set_num_threads(2)):
config, native_fwd_ms, native_fwdbwd_ms, twin_fwd_ms, twin_fwdbwd_ms, ratio (twin / native, fwd+bwd),
pairs (pixel-Gaussian pairs of the tile lists, i.e. the candidates the rules consider),
pairs_composited (pairs that passed the 1/255 test and were blended), mean_footprint_px,
native_peak_rss_mb / twin_peak_rss_mb, peak_rss_mb (= native_peak_rss_mb), rss_baseline_mb, plus
native_fwdbwd_ms_1thread / twin_fwdbwd_ms_1thread and the 1-minute load average.

Memory: each backend is timed in its own child process (this script with the hidden --child option), so
that its peak resident set (ru_maxrss) is its own: interpreter, torch, the scene and everything that
backend's forward and forward+backward allocate, and nothing of the other backend (the twin's autograd
graph alone takes GBs at 100k). rss_baseline_mb is the native child's peak before its first render
(interpreter, torch, extension, scene), i.e. the part of the peak that is not the rasterizer's.

Scene: Gaussians uniform over the view frustum (depth 2..6), random rotations, mild anisotropy, opacity
U(0.05, 1), each sized so that its footprint (pixels where alpha >= 1/255) is log-uniform in 5..50 px.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import statistics
import subprocess
import sys
import time

import torch

from pipelines.raster import Camera, GaussianParams, rasterize
from pipelines.raster import native, torch_ref


def make_scene(n: int, width: int, height: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    f = 0.9 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    camera = Camera(viewmat=torch.eye(4), K=K, width=width, height=height)
    z = 2.0 + 4.0 * torch.rand(n, generator=g)
    half = torch.tensor([width / 2 / f, height / 2 / f])
    xy = (2 * torch.rand(n, 2, generator=g) - 1) * half * z[:, None]
    opacities = 0.05 + 0.95 * torch.rand(n, generator=g)
    footprint = 5.0 * 10.0 ** torch.rand(n, generator=g)  # px, log-uniform in [5, 50]
    # footprint = 2 pi sigma^2 ln(255 o) for an isotropic 2-D Gaussian of variance sigma^2 (dilation included)
    var2d = footprint / (2 * math.pi * torch.log(255 * opacities))
    sigma_px = torch.sqrt((var2d - torch_ref.EPS2D).clamp_min(0.05))
    aniso = torch.exp(0.3 * torch.randn(n, 3, generator=g))
    scales = sigma_px[:, None] * aniso * z[:, None] / f
    quats = torch.randn(n, 4, generator=g)
    colors = torch.rand(n, 3, generator=g)
    means = torch.cat([xy, z[:, None]], dim=1)
    return GaussianParams(means, quats, scales, opacities), colors, camera


def time_ms(fn, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def parse_config(config: str) -> tuple[int, int, int]:
    count, size = config.split("@")
    n = int(float(count.rstrip("k")) * 1000) if count.endswith("k") else int(count)
    width, height = (int(v) for v in size.split("x"))
    return n, width, height


def peak_rss_mb() -> float:
    # ru_maxrss is in KiB on Linux: the peak of this (child) process
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def bench_backend(config: str, backend: str, reps: int, twin_reps: int) -> dict:
    """Timings of one backend ("native" or "twin") and this process's peak RSS; run in a child process."""
    n, width, height = parse_config(config)
    gp, colors, camera = make_scene(n, width, height)
    leaves = [t.clone().requires_grad_(True) for t in (gp.means, gp.quats, gp.scales, gp.opacities, colors)]
    gp_grad = GaussianParams(*leaves[:4])

    def forward(which: str):
        def run():
            with torch.no_grad():
                rasterize(gp, camera, colors, backend=which)
        return run

    def forward_backward(which: str):
        def run():
            for leaf in leaves:
                leaf.grad = None
            out = rasterize(gp_grad, camera, leaves[4], backend=which)
            (out.colors.sum() + out.depth.sum() + out.alpha.sum()).backward()
        return run

    result = {}
    if backend == "native":
        native.load_extension()
        result["rss_baseline_mb"] = peak_rss_mb()
        name, n_reps, warmup, digits = "cpu", reps, 2, 3
    else:
        name, n_reps, warmup, digits = "torch", twin_reps, 1, 1
    result["fwd_ms"] = round(time_ms(forward(name), n_reps, warmup=warmup), digits)
    result["fwdbwd_ms"] = round(time_ms(forward_backward(name), n_reps, warmup=warmup), digits)
    # the same on one thread: on a shared machine two OpenMP threads stall at every barrier whenever
    # the other core is busy, which hurts the twin's many tiny ops most; these keys show that effect
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    result["fwdbwd_ms_1thread"] = round(time_ms(forward_backward(name), n_reps, warmup=warmup), digits)
    torch.set_num_threads(threads)
    result["peak_rss_mb"] = peak_rss_mb()
    return result


def run_child(config: str, backend: str, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", backend, "--config", config,
           "--reps", str(args.reps), "--twin-reps", str(args.twin_reps), "--threads", str(args.threads)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"benchmark child {backend} {config} failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def bench(config: str, args: argparse.Namespace) -> dict:
    nat = run_child(config, "native", args)
    twin = run_child(config, "twin", args)
    result = {"config": config}
    result["native_fwd_ms"] = nat["fwd_ms"]
    result["native_fwdbwd_ms"] = nat["fwdbwd_ms"]
    result["twin_fwd_ms"] = twin["fwd_ms"]
    result["twin_fwdbwd_ms"] = twin["fwdbwd_ms"]
    result["ratio"] = round(result["twin_fwdbwd_ms"] / result["native_fwdbwd_ms"], 1)
    result["native_fwdbwd_ms_1thread"] = nat["fwdbwd_ms_1thread"]
    result["twin_fwdbwd_ms_1thread"] = twin["fwdbwd_ms_1thread"]
    # scene statistics, here in the parent (they are no backend's memory)
    n, width, height = parse_config(config)
    gp, colors, camera = make_scene(n, width, height)
    pairs, composited = native.count_pairs(gp, camera)
    result["pairs"] = pairs
    result["pairs_composited"] = composited
    with torch.no_grad():
        proj = torch_ref.project(gp.means, gp.quats, gp.scales, camera.viewmat, camera.intrinsics,
                                 width, height, camera.near, camera.far)
        det_conic = proj.conics[:, 0] * proj.conics[:, 2] - proj.conics[:, 1] ** 2
        area = 2 * math.pi * torch.log(255 * gp.opacities) / torch.sqrt(det_conic)
        result["mean_footprint_px"] = round(float(area[proj.radii > 0].mean()), 1)
    result["peak_rss_mb"] = nat["peak_rss_mb"]  # the native path's: its own child process
    result["native_peak_rss_mb"] = nat["peak_rss_mb"]
    result["twin_peak_rss_mb"] = twin["peak_rss_mb"]
    result["rss_baseline_mb"] = nat["rss_baseline_mb"]
    result["threads"] = torch.get_num_threads()
    result["load_avg_1m"] = round(os.getloadavg()[0], 2)  # other processes on the machine while measuring
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="20k@160x120,100k@512x384")
    parser.add_argument("--reps", type=int, default=15)
    parser.add_argument("--twin-reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--child", choices=("native", "twin"), help=argparse.SUPPRESS)
    parser.add_argument("--config", help=argparse.SUPPRESS)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.child:
        print(json.dumps(bench_backend(args.config, args.child, args.reps, args.twin_reps)), flush=True)
        return
    for config in args.configs.split(","):
        print(json.dumps(bench(config, args)), flush=True)


if __name__ == "__main__":
    main()
