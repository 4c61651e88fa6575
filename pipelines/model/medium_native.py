"""Native CPU kernels of the medium (csrc/: medium.h, the shared maths and field lookup; field.cpp, integrate.cpp,
radiance.cpp, lattice.cpp, prior.cpp, one file per stage; bindings.cpp), with the plain-torch code of `medium` as
their twin.

Three differentiable operations, each the same maths as its twin and tested against it forward and backward
(tests/test_medium_native.py):

- ``integrate(field, origins, dirs, t_nodes)`` = ``MediumField.integrate``: per ray, K lookups of the raw grid
  (contraction, trilinear gather, decode, SGGX in-scatter) and the cumulative transmittances and in-scatter,
  in one fused pass; the backward recomputes each ray and walks it in reverse. Gradients reach the raw grid,
  the log σ scales, the height rate and the global lights (through ambient, sun radiance and the unit sun
  direction, which torch computes from their raw parameters), and where the field has them fog's veil ratio
  κ, the phase mixture's (w, g) and the light's path length ℓ of τ_l (torch again maps them to their raws).
- ``radiance(field, points, omega_out)`` = ``MediumField.radiance``: the in-scattered radiance at P points toward
  V directions each (the microflake term), one lookup per point and V phase evaluations.
- ``trilinear(values, coords)`` = ``medium.trilinear`` with constant coordinates (the per-Gaussian read of the
  frustum lattice).
- ``total_variation(grid)`` = ``losses.medium.total_variation``.

The kernels run on CPU float32 tensors; everywhere else (CUDA, float64, coordinates that need a gradient) the
twin runs. They are built on first use with the rasterizer's build (`raster.native.build_extension`). The
field is bound once: integrate and radiance pass its nine tensors to the kernels as one list
(`_field_tensors`), which csrc/field.cpp checks and reads into the kernels' Field.

Tolerance against the twin (float32 both): the sums run in another order, so results agree to float
rounding, not bit for bit; the tests hold forward values to rtol 1e-5 and gradients to rtol 1e-4 of the
twin evaluated in float64.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from ..raster.native import build_extension

_CSRC = Path(__file__).with_name("csrc")
# medium.h, which they all include, is no source: ninja recompiles whatever includes it when it changes (the
# depfiles torch's build writes), as for the rasterizer's rasterize.h
_SOURCES = [_CSRC / name for name in (
    "field.cpp", "integrate.cpp", "radiance.cpp", "lattice.cpp", "prior.cpp", "bindings.cpp")]
KERNELS = ("auto", "native", "torch")


def load():
    return build_extension("scatter_medium_cpu", _SOURCES)


def usable(*tensors: Tensor) -> bool:
    """Whether the native kernels can take these tensors (CPU float32)."""
    return all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors)


def _f32(t: Tensor) -> Tensor:
    return t.detach().to(torch.float32).contiguous()


_OFF = torch.zeros(0)  # an option's tensor when the field has it off (the kernels read numel 0 as off)


def _field_tensors(field) -> tuple[list[Tensor], tuple[float, bool]]:
    """The field bound once: its tensors in the kernels' order (kFieldTensors in csrc/medium.h: raw grid, log σ
    scales, height rate, ambient, sun radiance, unit sun direction, box centre, box half size, up, then the
    options' veil ratio κ [3], phase mixture (w, g) [2] and light path ℓ [1], each empty where the option is
    off), and the constants (sigma_unit, water)."""
    p = field.params
    phase = _OFF if field.phase_weight is None else torch.cat([field.phase_weight, field.phase_g])
    light = field.light_path()
    tensors = [p["grid"], p["log_sigma_scale"], p["height_rate"], field.ambient, field.sun_radiance,
               field.sun_direction, field.box_center, field.box_half, field.up,
               _OFF if field.veil_ratio is None else field.veil_ratio, phase, _OFF if light is None else light]
    return tensors, (float(field.sigma_unit), field.kind == "water")


def _option_grads(grads, tensors) -> list:
    """The kernels' gradients of the three option tensors, None for those that are off (empty)."""
    return [g if t.numel() else None for g, t in zip(grads, tensors)]


class _Integrate(torch.autograd.Function):
    # the inputs: constants, origins, dirs, t_nodes, then the field's twelve tensors; gradients reach the first
    # six and the three options' (grid, scale, height rate, ambient, sun, sun dir; κ, (w, g), ℓ)
    @staticmethod
    def forward(ctx, constants, origins, dirs, t_nodes, *tensors):
        ctx.field, ctx.constants = [_f32(t) for t in tensors], constants
        ctx.rays = [_f32(t) for t in (origins, dirs, t_nodes)]
        trans_d, trans_b, scatter = load().integrate_forward(ctx.field, *constants, *ctx.rays, torch.get_num_threads())
        return trans_d, trans_b, scatter

    @staticmethod
    def backward(ctx, g_trans_d, g_trans_b, g_scatter):
        shape = ctx.rays[2].shape + (3,)

        def dense(g):
            return torch.zeros(shape) if g is None else g.to(torch.float32).contiguous()

        grads = load().integrate_backward(ctx.field, *ctx.constants, *ctx.rays, dense(g_trans_d), dense(g_trans_b),
                                          dense(g_scatter), torch.get_num_threads())
        return (None, None, None, None, *grads[:6], None, None, None, *_option_grads(grads[6:], ctx.field[9:]))


def integrate(field, origins: Tensor, dirs: Tensor, t_nodes: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(τ_D, τ_B, S) of ``field.integrate`` through the fused kernel (the camera rays are constants)."""
    tensors, constants = _field_tensors(field)
    trans_d, trans_b, scatter = _Integrate.apply(constants, origins.detach(), dirs.detach(), t_nodes.detach(),
                                                 *tensors)
    return trans_d, trans_b, scatter


class _Radiance(torch.autograd.Function):
    # the inputs: constants, points, omega_out, then the field's twelve tensors; gradients as integrate's (the log
    # σ scales and the height rate enter the radiance only through τ_l, κ never)
    @staticmethod
    def forward(ctx, constants, points, omega_out, *tensors):
        ctx.field, ctx.constants = [_f32(t) for t in tensors], constants
        ctx.rays = [_f32(points), _f32(omega_out)]
        return load().radiance_forward(ctx.field, *constants, *ctx.rays, torch.get_num_threads())

    @staticmethod
    def backward(ctx, grad):
        grads = load().radiance_backward(ctx.field, *ctx.constants, *ctx.rays, grad.to(torch.float32).contiguous(),
                                         torch.get_num_threads())
        if not ctx.field[11].numel():  # without τ_l the radiance does not depend on the σ scales or the height rate
            grads[1] = grads[2] = None
        return (None, None, None, *grads[:6], None, None, None, *_option_grads(grads[6:], ctx.field[9:]))


def radiance(field, points: Tensor, omega_out: Tensor) -> Tensor:
    """``field.radiance``: L_s at points [P, 3] toward unit directions [P, V, 3] -> [P, V, 3] (constant points)."""
    tensors, constants = _field_tensors(field)
    return _Radiance.apply(constants, points.detach(), omega_out.detach(), *tensors)


class _Trilinear(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values, coords):
        coords = _f32(coords)
        ctx.save_for_backward(coords)
        ctx.values_shape = values.shape
        ctx.values = values.detach()
        return load().trilinear_forward(_f32(values), coords, torch.get_num_threads())

    @staticmethod
    def backward(ctx, grad):
        (coords,) = ctx.saved_tensors
        return load().trilinear_backward(_f32(ctx.values), coords, grad.to(torch.float32).contiguous(),
                                         torch.get_num_threads()), None


def trilinear(values: Tensor, coords: Tensor) -> Tensor:
    """``medium.trilinear`` with constant ``coords``: [D0, D1, D2, C] at [P, 3] -> [P, C]."""
    if min(values.shape[:3]) < 2:
        raise ValueError(f"trilinear needs at least 2 nodes per axis, got {list(values.shape[:3])}")
    return _Trilinear.apply(values, coords.detach())


class _TotalVariation(torch.autograd.Function):
    @staticmethod
    def forward(ctx, grid):
        value, grad = load().total_variation(_f32(grid), torch.get_num_threads())
        ctx.save_for_backward(grad)
        return value

    @staticmethod
    def backward(ctx, g):
        (grad,) = ctx.saved_tensors
        return g * grad


def total_variation(grid: Tensor) -> Tensor:
    """``losses.medium.total_variation`` in one pass (value and gradient together)."""
    if grid.dim() != 4 or min(grid.shape[:3]) < 2:
        raise ValueError(f"grid must be [X, Y, Z, C] with at least 2 nodes per axis, got {list(grid.shape)}")
    return _TotalVariation.apply(grid)


if __name__ == "__main__":  # `make setup` builds the kernels here, before the first run needs them
    from ..raster.native import build_directory, compile_flags

    load()
    print("native medium kernels built in", build_directory(compile_flags("scatter_medium_cpu")[0]))
