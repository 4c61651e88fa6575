"""Rasterizer timings: native CPU kernel vs the torch twin, forward and forward+backward.

    .venv/bin/python benchmarks/bench_raster.py [--configs 20k@160x120,100k@512x384] [--reps 15]

Prints one JSON line per configuration (medians after warm-up, torch.set_num_threads(2)):
config, native_fwd_ms, native_fwdbwd_ms, twin_fwd_ms, twin_fwdbwd_ms, ratio (twin / native, fwd+bwd),
pairs (pixel-Gaussian pairs of the tile lists, i.e. the candidates the rules consider),
pairs_composited (pairs that passed the 1/255 test and were blended), mean_footprint_px, peak_rss_mb,
plus native_fwdbwd_ms_1thread / twin_fwdbwd_ms_1thread and the 1-minute load average.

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


def bench(config: str, reps: int, twin_reps: int) -> dict:
    count, size = config.split("@")
    n = int(float(count.rstrip("k")) * 1000) if count.endswith("k") else int(count)
    width, height = (int(v) for v in size.split("x"))
    gp, colors, camera = make_scene(n, width, height)
    leaves = [t.clone().requires_grad_(True) for t in (gp.means, gp.quats, gp.scales, gp.opacities, colors)]
    gp_grad = GaussianParams(*leaves[:4])

    def forward(backend: str):
        def run():
            with torch.no_grad():
                rasterize(gp, camera, colors, backend=backend)
        return run

    def forward_backward(backend: str):
        def run():
            for leaf in leaves:
                leaf.grad = None
            out = rasterize(gp_grad, camera, leaves[4], backend=backend)
            (out.colors.sum() + out.depth.sum() + out.alpha.sum()).backward()
        return run

    native.load_extension()
    result = {"config": config}
    result["native_fwd_ms"] = round(time_ms(forward("cpu"), reps), 3)
    result["native_fwdbwd_ms"] = round(time_ms(forward_backward("cpu"), reps), 3)
    result["twin_fwd_ms"] = round(time_ms(forward("torch"), twin_reps, warmup=1), 1)
    result["twin_fwdbwd_ms"] = round(time_ms(forward_backward("torch"), twin_reps, warmup=1), 1)
    result["ratio"] = round(result["twin_fwdbwd_ms"] / result["native_fwdbwd_ms"], 1)
    # the same on one thread: on a shared machine two OpenMP threads stall at every barrier whenever
    # the other core is busy, which hurts the twin's many tiny ops most; these keys show that effect
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    result["native_fwdbwd_ms_1thread"] = round(time_ms(forward_backward("cpu"), reps), 3)
    result["twin_fwdbwd_ms_1thread"] = round(time_ms(forward_backward("torch"), twin_reps, warmup=1), 1)
    torch.set_num_threads(threads)
    pairs, composited = native.count_pairs(gp, camera)
    result["pairs"] = pairs
    result["pairs_composited"] = composited
    with torch.no_grad():
        proj = torch_ref.project(gp.means, gp.quats, gp.scales, camera.viewmat, camera.intrinsics,
                                 width, height, camera.near, camera.far)
        det_conic = proj.conics[:, 0] * proj.conics[:, 2] - proj.conics[:, 1] ** 2
        area = 2 * math.pi * torch.log(255 * gp.opacities) / torch.sqrt(det_conic)
        result["mean_footprint_px"] = round(float(area[proj.radii > 0].mean()), 1)
    # ru_maxrss is in KiB on Linux; the peak of the whole process, twin included
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    result["threads"] = torch.get_num_threads()
    result["load_avg_1m"] = round(os.getloadavg()[0], 2)  # other processes on the machine while measuring
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--configs", default="20k@160x120,100k@512x384")
    parser.add_argument("--reps", type=int, default=15)
    parser.add_argument("--twin-reps", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for config in args.configs.split(","):
        print(json.dumps(bench(config, args.reps, args.twin_reps)), flush=True)


if __name__ == "__main__":
    main()
