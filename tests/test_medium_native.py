"""The medium's native CPU kernels (model/medium_native.py; csrc/: medium.h and one .cpp per stage) against
their plain-torch twins in `model.medium` and `losses.medium`, forward and backward (issue 24).

The stated tolerance: native float32 against the twin evaluated in float64, forward values to rtol 1e-5 (plus
1e-6 absolute) and every gradient to 1e-4 of the largest gradient of its channel group (σ, albedo, SGGX
scales, SGGX rotation, each global) — the kernels sum in another order than torch, so they agree to float32
rounding, not bit for bit. The kernels are deterministic for a fixed thread count (tested)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipelines.losses.medium import total_variation
from pipelines.model import medium_native
from pipelines.model.medium import MediumField, MediumInit, trilinear

INIT = MediumInit(airlight=(0.6, 0.7, 0.8), sigma=(0.3, 0.2, 0.1), sigma_back=(0.2, 0.25, 0.3))
FWD_RTOL, FWD_ATOL, GRAD_RTOL = 1e-5, 1e-6, 1e-4


def _field(kind: str, resolution: int = 6, seed: int = 0, dtype=torch.float32, kernel: str = "native",
           height_rate: float = 0.3, init: MediumInit = INIT, **options) -> MediumField:
    """A field with random grid values and global scales away from their start (``options``: MediumField's)."""
    g = torch.Generator().manual_seed(seed)
    field = MediumField(kind, (0.1, -0.2, 0.3), (1.0, 1.5, 0.8), resolution, 0.5, init, dtype=dtype,
                        up=(0.2, 0.1, 1.0), kernel=kernel, **options)
    with torch.no_grad():
        grid = field.params["grid"]
        grid.add_((torch.randn(grid.shape, generator=g) * 0.5).to(dtype))
        field.params["height_rate"].fill_(height_rate)
        field.params["sun_dir"].copy_(torch.tensor([0.3, -0.5, 0.8], dtype=dtype))
        field.params["log_sigma_scale"].add_((torch.randn(field.params["log_sigma_scale"].shape, generator=g)
                                              * 0.2).to(dtype))
    return field


def _twin64(field: MediumField) -> MediumField:
    """The same field (parameters, box, options) in float64 on the torch twin."""
    twin = MediumField(field.kind, (0, 0, 0), (1, 1, 1), field.resolution, field.sigma_unit, INIT,
                       dtype=torch.float64, kernel="torch", veil_ratio=field.veil, phase=field.phase, light=field.light)
    state = field.state_dict()
    state["params"] = {k: v.double() for k, v in state["params"].items()}
    twin.load_state_dict(state)
    twin.box_center, twin.box_half, twin.up = (t.double() for t in (field.box_center, field.box_half, field.up))
    return twin


def _groups(kind: str) -> dict[str, slice]:
    n = 6 if kind == "water" else 3
    return {"sigma": slice(0, n), "albedo": slice(n, n + 3), "sggx_scales": slice(n + 3, n + 6),
            "sggx_rotation": slice(n + 6, n + 10)}


def _grads(field: MediumField) -> dict[str, torch.Tensor]:
    out = {}
    for name, p in field.params.items():
        if p.grad is None:
            continue
        if name == "grid":
            for group, sl in _groups(field.kind).items():
                out[f"grid.{group}"] = p.grad[..., sl].double()
        else:
            out[name] = p.grad.double()
    return out


def _assert_grads_close(native: dict, twin: dict) -> None:
    assert native.keys() == twin.keys()
    for name, ref in twin.items():
        scale = float(ref.abs().max())
        assert scale > 0, f"{name}: the twin's gradient is zero, the case tests nothing"
        err = float((native[name] - ref).abs().max())
        assert err <= GRAD_RTOL * scale, f"{name}: native differs by {err:.3g} (scale {scale:.3g})"


def _rays(num: int, nodes: int, seed: int, far: float = 6.0):
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(num, 3, generator=g) * 0.5
    dirs = torch.nn.functional.normalize(torch.randn(num, 3, generator=g), dim=-1)
    t = torch.sort(torch.rand(num, nodes, generator=g) * far, dim=1).values
    t[:, 0] = 0
    return origins, dirs, t


def _integrate_loss(integrals, weights):
    return sum((getattr(integrals, name) * w).sum() for name, w in zip(("trans_direct", "trans_back", "scatter"),
                                                                        weights))


def _compare_integrate(field: MediumField, origins, dirs, t_nodes, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    weights = [torch.randn(t_nodes.shape + (3,), generator=g) for _ in range(3)]
    native = field.integrate(origins, dirs, t_nodes)
    _integrate_loss(native, weights).backward()
    twin = _twin64(field)
    ref = twin.integrate(origins.double(), dirs.double(), t_nodes.double())
    _integrate_loss(ref, [w.double() for w in weights]).backward()
    for name in ("trans_direct", "trans_back", "scatter"):
        a, b = getattr(native, name).detach().double(), getattr(ref, name).detach()
        torch.testing.assert_close(a, b, rtol=FWD_RTOL, atol=FWD_ATOL, msg=name)
    twin_grads = _grads(twin)
    _assert_grads_close(_grads(field), twin_grads)
    return native, ref, twin_grads


@pytest.mark.parametrize("kind", ["fog", "water"])
def test_integrate_matches_the_twin_forward_and_backward(kind):
    field = _field(kind)
    assert field.native()
    origins, dirs, t = _rays(40, 13, seed=2, far=8.0)  # far enough that most rays leave the box (contraction)
    native, _, _ = _compare_integrate(field, origins, dirs, t)
    assert torch.all(native.trans_back[:, 0] == 1) and torch.all(native.scatter[:, 0] == 0)
    outside = (((origins + t[:, -1:] * dirs) - field.box_center).abs() / field.box_half).amax(-1) > 1
    assert int(outside.sum()) > 10  # the case covers the contracted far field


def test_integrate_edge_cases_match_the_twin():
    # one ray looking straight at the light (ω_i = −ω_o: no half vector), one interval, zero extinction
    field = _field("fog", height_rate=40.0)  # |k h| beyond the clamp for most samples: the clamp's gradient
    sun = field.sun_direction.detach()
    origins = torch.zeros(3, 3)
    dirs = torch.stack([sun, -sun, torch.nn.functional.normalize(torch.tensor([1.0, 2.0, -0.5]), dim=0)])
    t = torch.tensor([[0.0, 0.7], [0.0, 0.4], [0.0, 3.0]])
    _compare_integrate(field, origins, dirs, t)
    clear = _field("water", height_rate=0.0)
    with torch.no_grad():
        clear.params["grid"][..., 0:6] = -200.0  # σ = 0 to float32: nothing attenuates, nothing scatters
    origins, dirs, t = _rays(5, 9, seed=3)
    out = clear.integrate(origins, dirs, t)
    assert torch.all(out.trans_direct == 1) and torch.all(out.trans_back == 1) and torch.all(out.scatter == 0)
    (out.scatter.sum() + out.trans_direct.sum()).backward()
    assert torch.isfinite(clear.params["grid"].grad).all()


@pytest.mark.parametrize("kind", ["fog", "water"])
def test_radiance_matches_the_twin(kind):
    field = _field(kind, seed=4)
    g = torch.Generator().manual_seed(5)
    points = torch.randn(30, 3, generator=g) * 1.5  # some outside the box
    omega = torch.nn.functional.normalize(torch.randn(30, 4, 3, generator=g), dim=-1)
    omega[0, 0] = -field.sun_direction.detach()  # the degenerate half vector
    weights = torch.randn(30, 4, 3, generator=g)
    (field.radiance(points, omega) * weights).sum().backward()
    twin = _twin64(field)
    ref = twin.radiance(points.double(), omega.double())
    (ref * weights.double()).sum().backward()
    field_out = field.radiance(points, omega).detach().double()
    torch.testing.assert_close(field_out, ref.detach(), rtol=FWD_RTOL, atol=FWD_ATOL)
    native, reference = _grads(field), _grads(twin)
    assert "grid.sigma" not in reference or float(reference["grid.sigma"].abs().max()) == 0
    for grads in (native, reference):  # σ does not enter the radiance: zero in both, dropped from the scale check
        grads.pop("grid.sigma", None)
    _assert_grads_close(native, reference)


@pytest.mark.parametrize("channels", [1, 6, 32])
def test_trilinear_matches_the_twin(channels):
    g = torch.Generator().manual_seed(channels)
    values = torch.randn(4, 5, 3, channels, generator=g, requires_grad=True)
    coords = torch.rand(64, 3, generator=g) * 2.6 - 1.3  # some beyond the grid: clamped like the twin
    coords[0] = torch.tensor([-1.0, 1.0, 1.0])  # exactly on the corners
    weights = torch.randn(64, channels, generator=g)
    native = medium_native.trilinear(values, coords)
    (native * weights).sum().backward()
    grad = values.grad.clone()
    values.grad = None
    ref = trilinear(values.double(), coords.double())
    (ref * weights.double()).sum().backward()
    torch.testing.assert_close(native.double(), ref.detach(), rtol=FWD_RTOL, atol=FWD_ATOL)
    torch.testing.assert_close(grad, values.grad, rtol=1e-5, atol=1e-6)


def test_trilinear_one_point_leaves_the_cells_it_does_not_touch_at_zero():
    values = torch.randn(5, 5, 5, 6, requires_grad=True)
    coords = torch.tensor([[0.1, -0.3, 0.7]])
    medium_native.trilinear(values, coords).sum().backward()
    touched = values.grad.abs().sum(-1) > 0
    assert int(touched.sum()) == 8  # the eight corners of its cell, and no other node
    torch.testing.assert_close(values.grad.sum(), torch.tensor(6.0))  # the weights sum to one per channel


@pytest.mark.parametrize("shape", [(2, 2, 2, 1), (3, 4, 5, 13), (8, 7, 6, 16)])
def test_total_variation_matches_the_twin(shape):
    grid = torch.randn(shape, generator=torch.Generator().manual_seed(sum(shape)), requires_grad=True)
    value = medium_native.total_variation(grid)
    (value * 3.0).backward()
    grad = grid.grad.clone()
    grid.grad = None
    ref = total_variation(grid.double())
    (ref * 3.0).backward()
    torch.testing.assert_close(value.double(), ref.detach(), rtol=1e-6, atol=0)
    torch.testing.assert_close(grad.double(), grid.grad.double(), rtol=1e-5, atol=1e-7)
    flat = torch.full(shape, 0.25, requires_grad=True)
    medium_native.total_variation(flat).backward()
    assert float(medium_native.total_variation(flat).detach()) == 0 and torch.all(flat.grad == 0)


def test_kernels_are_deterministic_and_the_torch_switch_uses_the_twin():
    field = _field("fog")
    origins, dirs, t = _rays(300, 17, seed=6)  # large enough to run on every thread
    grads = []
    for _ in range(2):
        field.params["grid"].grad = None
        field.integrate(origins, dirs, t).scatter.sum().backward()
        grads.append(field.params["grid"].grad.clone())
    assert torch.equal(grads[0], grads[1])
    field.kernel = "torch"
    assert not field.native()
    assert not _field("fog", dtype=torch.float64).native()  # float64 (and CUDA) always run the twin


def test_hybrid_option_selects_the_kernel_and_refuses_unknown_values():
    from pipelines.model.hybrid import HybridOptions

    assert HybridOptions().kernel == "auto"
    with pytest.raises(ValueError, match="--medium-kernel"):
        HybridOptions(kernel="cuda").check()
    assert np.all([k in medium_native.KERNELS for k in ("auto", "native", "torch")])
