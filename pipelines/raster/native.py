"""Native CPU backend: csrc/ (rasterize.h, the shared constants and SIMD / maths helpers; projection.cpp,
forward.cpp, backward.cpp, one file per stage as gsplat splits its kernels; bindings.cpp), built on first
use with torch.utils.cpp_extension.

The build needs no user step: the first call compiles (ninja from this interpreter's environment) into
$TORCH_EXTENSIONS_DIR/<name> or ~/.cache/scatter-recon/torch_extensions/<name>; later processes load
the cached library. The extension name carries the -march level so that one cache never serves a
binary built for a wider instruction set than the CPU that loads it.

Flags: -O3 -fopenmp, -march=x86-64-v3 where the CPU has AVX2/FMA (else x86-64-v2), and
-ffp-contract=off (see the .cpp header). No -ffast-math: it would drop the NaN/inf semantics that the
culling tests rely on.

Vectorisation evidence (GCC 12.2, x86-64-v3, this revision). The tile rows are written with GCC vector
extensions, 8 float lanes (one ymm register under AVX2, two xmm under x86-64-v2): an earlier `omp simd`
version was reported by -fopt-info-vec-optimized as "loop vectorized using 32 byte vectors", yet perf
annotate showed it running through the scalar alignment-peel copy (vmulss/vaddss hot), 3x slower.
Now `objdump -d` of the 16x16 instantiations (GCC 12, the per-row chord bounds and two-chunk steps of
this revision) shows 261 ymm instructions in forward_tiles<16> (131 packed vmulps/vaddps/vsubps/vdivps/
vcmpps/vblendvps/vsqrtps/vroundps) and 426 in backward_tiles<16> (215, 12 of them the vhaddps of the
per-entry lane reduction), and perf annotate (cpu-clock, 20k Gaussians at 160x120) puts over 60%
of the samples of each on ymm instructions, the hottest in the exp polynomial; most of the
rest is scalar code (per-entry set-up, row chords, chunk lists, loop control). The loops left to
the auto-vectoriser (generic tile sizes, tile set-up, the quaternion/matrix code) are still reported
by -fopt-info-vec-optimized, e.g. "loop vectorized using 32 byte vectors" for the generic forward and
backward pixel rows; `python -m pipelines.raster.native --vec-report` prints the current report.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import platform
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import torch
from torch import Tensor

from .camera import Camera

_CSRC = Path(__file__).with_name("csrc")
_SOURCES = [_CSRC / name for name in ("projection.cpp", "forward.cpp", "backward.cpp", "bindings.cpp")]
_BASE_FLAGS = ["-O3", "-fopenmp", "-ffp-contract=off", "-std=c++17"]
_lock = threading.Lock()


def _cpu_flags() -> set[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def _march() -> str | None:
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    flags = _cpu_flags()
    if {"avx2", "fma", "bmi2", "movbe"} <= flags:
        return "x86-64-v3"
    if {"sse4_2", "popcnt", "ssse3"} <= flags:
        return "x86-64-v2"
    return None


def build_directory(name: str) -> Path:
    root = os.environ.get("TORCH_EXTENSIONS_DIR")
    base = Path(root) if root else Path.home() / ".cache" / "scatter-recon" / "torch_extensions"
    path = base / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def compile_flags(base: str = "scatter_raster_cpu") -> tuple[str, list[str]]:
    """(extension name, C++ flags) for this machine; ``base`` names the extension."""
    march = _march()
    name = base + (f"_{march.replace('-', '_')}" if march else "_generic")
    return name, _BASE_FLAGS + ([f"-march={march}"] if march else [])


_extensions: dict[str, ModuleType] = {}

# torch's own build lock (a file named "lock" in the build directory, polled until it disappears) is never
# removed when its holder is killed mid-compile, so every later build, `make setup` included, then waits
# forever. An flock is released by the kernel when its holder dies; while this process holds it, no build of
# ours is running, and a baton left in the directory is a dead build's.
_BATON = "lock"


@contextlib.contextmanager
def build_lock(directory: Path) -> Iterator[None]:
    """Hold the build of ``directory`` for this process; remove a baton that a killed build left behind."""
    with open(directory.with_name(directory.name + ".flock"), "a+") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            with contextlib.suppress(FileNotFoundError):
                (directory / _BATON).unlink()
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def build_extension(base: str, sources: list[Path]) -> ModuleType:
    """Compile (first call) or load the cached extension ``base`` from C++ ``sources``, with this module's flags.
    The medium's kernels (model/csrc) are built here too, so that every native kernel has the same build."""
    if base in _extensions:
        return _extensions[base]
    with _lock:
        if base not in _extensions:
            from torch.utils.cpp_extension import load

            # ninja lives next to this interpreter in a virtualenv, which need not be on PATH
            bin_dir = os.path.dirname(sys.executable)
            if bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
                os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
            name, flags = compile_flags(base)
            directory = build_directory(name)
            with build_lock(directory):
                _extensions[base] = load(
                    name=name,
                    sources=[str(path) for path in sources],
                    extra_cflags=flags,
                    extra_ldflags=["-fopenmp"],
                    build_directory=str(directory),
                    verbose=bool(os.environ.get("SCATTER_RECON_VERBOSE_BUILD")),
                )
    return _extensions[base]


def load_extension() -> ModuleType:
    """Compile (first call) or load the cached native rasterizer."""
    return build_extension("scatter_raster_cpu", _SOURCES)


@dataclass(frozen=True)
class _Setup:
    viewmat: Tensor  # [4, 4]
    intrinsics: tuple[float, float, float, float]
    width: int
    height: int
    near: float
    far: float
    tile_size: int
    num_threads: int

    def camera_args(self) -> tuple:
        return (self.viewmat, *self.intrinsics, self.width, self.height, self.near, self.far)


class _NativeRasterize(torch.autograd.Function):
    """Differentiable in means, quats, scales, opacities, colors and the means2d holder."""

    @staticmethod
    def forward(ctx, means, quats, scales, opacities, colors, means2d, conics, depths, radii, rects,
                row_extent, setup: _Setup):
        ext = load_extension()
        (color, depth, alpha, final_T, last_entry, tile_offsets, flat_gid, flat_src, depth_order,
         gauss_offsets, _, chunk_start, chunk_list) = ext.rasterize_forward(
            means2d.detach(), conics, depths, radii, rects, row_extent, opacities.detach(),
            colors.detach(), setup.width, setup.height, setup.tile_size, setup.num_threads)
        ctx.setup = setup
        ctx.save_for_backward(means, quats, scales, opacities, colors, means2d, conics, depths, radii,
                              row_extent, final_T, last_entry, tile_offsets, flat_gid, flat_src,
                              depth_order, gauss_offsets, chunk_start, chunk_list)
        return color, depth, alpha

    @staticmethod
    def backward(ctx, grad_color, grad_depth, grad_alpha):
        (means, quats, scales, opacities, colors, means2d, conics, depths, radii, row_extent, final_T,
         last_entry, tile_offsets, flat_gid, flat_src, depth_order, gauss_offsets, chunk_start,
         chunk_list) = ctx.saved_tensors
        setup: _Setup = ctx.setup
        ext = load_extension()
        h, w, c = setup.height, setup.width, colors.shape[1]

        def dense(g: Tensor | None, shape: tuple[int, ...]) -> Tensor:
            return torch.zeros(shape) if g is None else g.float().contiguous()

        d_means2d, d_conics, d_opacities, d_depths, d_colors = ext.rasterize_backward(
            means2d.detach(), conics, depths, row_extent, opacities.detach(), colors.detach(), final_T,
            last_entry, tile_offsets, flat_gid, flat_src, depth_order, gauss_offsets,
            dense(grad_color, (h, w, c)), dense(grad_depth, (h, w)), dense(grad_alpha, (h, w)),
            chunk_start, chunk_list, setup.tile_size, setup.num_threads)
        d_means, d_quats, d_scales = ext.project_backward(
            means.detach(), quats.detach(), scales.detach(), *setup.camera_args(), radii, d_means2d,
            d_conics, d_depths, setup.num_threads)
        return (d_means, d_quats, d_scales, d_opacities, d_colors, d_means2d,
                None, None, None, None, None, None)


def _setup(camera: Camera, tile_size: int) -> _Setup:
    return _Setup(
        viewmat=camera.viewmat.detach().cpu().double(), intrinsics=camera.intrinsics,
        width=int(camera.width), height=int(camera.height), near=float(camera.near),
        far=float(camera.far), tile_size=int(tile_size), num_threads=torch.get_num_threads(),
    )


def _as_f32(t: Tensor) -> Tensor:
    return t.to(torch.float32).contiguous()


def rasterize_native(gaussians, camera: Camera, colors: Tensor, tile_size: int, track_grad: bool):
    """Raw (colour [H,W,C], depth [H,W], alpha [H,W]), means2d [N,2], radii [N] from the C++ kernel."""
    ext = load_extension()
    setup = _setup(camera, tile_size)
    means, quats, scales = _as_f32(gaussians.means), _as_f32(gaussians.quats), _as_f32(gaussians.scales)
    opacities, colors32 = _as_f32(gaussians.opacities), _as_f32(colors)
    with torch.no_grad():
        means2d, conics, depths, radii, rects, row_extent = ext.project(
            means.detach(), quats.detach(), scales.detach(), opacities.detach(), *setup.camera_args(),
            setup.tile_size, setup.num_threads)
    if track_grad:
        means2d = means2d.clone().requires_grad_(True)
    color, depth, alpha = _NativeRasterize.apply(
        means, quats, scales, opacities, colors32, means2d, conics, depths, radii, rects, row_extent, setup)
    dtype = colors.dtype
    return color.to(dtype), depth.to(dtype), alpha.to(dtype), means2d, radii


def count_pairs(gaussians, camera: Camera, tile_size: int = 16) -> tuple[int, int]:
    """(candidate pixel-Gaussian pairs of the tile lists, pairs actually composited) for one render."""
    ext = load_extension()
    setup = _setup(camera, tile_size)
    with torch.no_grad():
        args = [_as_f32(t) for t in (gaussians.means, gaussians.quats, gaussians.scales, gaussians.opacities)]
        means2d, conics, depths, radii, rects, row_extent = ext.project(
            *args, *setup.camera_args(), setup.tile_size, setup.num_threads)
        colors = torch.zeros(gaussians.num, 1)
        outs = ext.rasterize_forward(means2d, conics, depths, radii, rects, row_extent, args[3], colors,
                                     setup.width, setup.height, setup.tile_size, setup.num_threads)
    tile_offsets, contrib = outs[5], outs[10]
    ts = setup.tile_size
    tiles_x = -(-setup.width // ts)
    per_tile = torch.diff(tile_offsets)
    tile_idx = torch.arange(per_tile.numel())
    tile_w = torch.clamp(setup.width - (tile_idx % tiles_x) * ts, max=ts)
    tile_h = torch.clamp(setup.height - (tile_idx // tiles_x) * ts, max=ts)
    return int((per_tile * tile_w * tile_h).sum()), int(contrib.item())


def vectorisation_report() -> str:
    """Recompile the sources with -fopt-info-vec-optimized and return GCC's report (for the docs)."""
    from torch.utils.cpp_extension import include_paths

    _, flags = compile_flags()
    inc = [f"-I{p}" for p in include_paths()]
    py_inc = subprocess.run([sys.executable, "-c", "import sysconfig;print(sysconfig.get_paths()['include'])"],
                            capture_output=True, text=True, check=True).stdout.strip()
    lines = []
    for source in _SOURCES[:-1]:  # the bindings hold no loops
        cmd = ["c++", *flags, "-fPIC", "-fopt-info-vec-optimized", "-DTORCH_EXTENSION_NAME=vecreport",
               *inc, f"-I{py_inc}", "-c", str(source), "-o", os.devnull]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            return proc.stderr
        lines += [ln for ln in proc.stderr.splitlines() if ("csrc/" in ln and "vectorized" in ln)]
    return "\n".join(lines)


if __name__ == "__main__":
    if "--vec-report" in sys.argv:
        print(vectorisation_report())
    else:
        load_extension()
        print("native rasterizer built in", build_directory(compile_flags()[0]))
