"""The medium's options of SPEC §1-2 revised (issue 41): fog's veil ratio κ (σ_B = κ σ_D), the phase mixture
(1 − w) f_SGGX + w f_HG(g), and the sun's transmittance toward it in the height trend's closed form.

Each option is tested three ways: its native kernel against the plain-torch twin, forward and backward (the
tolerance of tests/test_medium_native.py: float32 native against the float64 twin); the option at its neutral
value (κ = 1, w = 0) against the option off, bit for bit, in the field and in hybrid's renders; and its maths
against a reference computed here (the HG lobe's integral over a Fibonacci sphere, the closed form of the
light's optical depth against a quadrature of the field's own exponential profile).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pipelines.model.medium import MediumField, MediumInit, hg_phase, light_path_length

from .test_medium_native import (FWD_ATOL, FWD_RTOL, INIT, _assert_grads_close, _grads, _integrate_loss, _rays)
from .test_medium_native import _compare_integrate, _twin64
from .test_medium_native import _field as _native_field

KAPPA = (0.7, 1.3, 2.0)
W, G = 0.4, 0.6
OPTIONS = {  # name -> MediumField keyword arguments
    "veil": dict(veil_ratio=True),
    "mixture": dict(phase="mixture"),
    "light": dict(light="height"),
    "all": dict(veil_ratio=True, phase="mixture", light="height"),
}


def _field(kind: str = "fog", seed: int = 0, dtype=torch.float32, kernel: str = "native", height_rate: float = 0.3,
           resolution: int = 6, **options) -> MediumField:
    """test_medium_native's random field, with the options and their values away from neutral."""
    init = MediumInit(airlight=INIT.airlight, sigma=INIT.sigma, sigma_back=INIT.sigma_back if kind == "water" else None,
                      veil_ratio=KAPPA, phase_weight=W, phase_g=G)
    return _native_field(kind, resolution, seed, dtype, kernel, height_rate, init, **options)


# ---------------------------------------------------------------- native against the twin


@pytest.mark.parametrize("kind,option", [("fog", "veil"), ("fog", "mixture"), ("fog", "light"), ("fog", "all"),
                                         ("water", "mixture"), ("water", "light")])
def test_integrate_with_the_options_matches_the_twin(kind, option):
    options = {k: v for k, v in OPTIONS[option].items() if kind == "fog" or k != "veil_ratio"}
    field = _field(kind, **options)
    assert field.native()
    origins, dirs, t = _rays(40, 13, seed=2, far=8.0)
    native, ref, grads = _compare_integrate(field, origins, dirs, t)  # forward, and every gradient non-zero
    # the options' own parameters get a gradient
    for name, param in (("log_veil_ratio", "veil_ratio"), ("phase_weight_logit", "phase"), ("phase_g_raw", "phase")):
        assert (name in grads) == (param in options), name
    if "light" in options:  # τ_l makes the in-scatter depend on σ_D and on the height rate through ℓ too
        assert "height_rate" in grads
    if option == "veil":  # κ ≠ 1: the veil and the direct signal attenuate apart
        assert float((native.trans_back - native.trans_direct).detach().abs().max()) > 1e-2


@pytest.mark.parametrize("kind,option", [("fog", "mixture"), ("fog", "light"), ("fog", "all"), ("water", "all")])
def test_radiance_with_the_options_matches_the_twin(kind, option):
    options = {k: v for k, v in OPTIONS[option].items() if kind == "fog" or k != "veil_ratio"}
    field = _field(kind, seed=4, **options)
    g = torch.Generator().manual_seed(5)
    points = torch.randn(30, 3, generator=g) * 1.5
    omega = torch.nn.functional.normalize(torch.randn(30, 4, 3, generator=g), dim=-1)
    omega[0, 0] = -field.sun_direction.detach()  # the degenerate half vector (and HG's forward peak)
    weights = torch.randn(30, 4, 3, generator=g)
    (field.radiance(points, omega) * weights).sum().backward()
    twin = _twin64(field)
    ref = twin.radiance(points.double(), omega.double())
    (ref * weights.double()).sum().backward()
    torch.testing.assert_close(field.radiance(points, omega).detach().double(), ref.detach(), rtol=FWD_RTOL,
                               atol=FWD_ATOL)
    native, reference = _grads(field), _grads(twin)
    if "light" not in options:  # σ enters the radiance only through τ_l
        for grads in (native, reference):
            grads.pop("grid.sigma", None)
    reference.pop("log_veil_ratio", None)  # κ never enters the radiance: no gradient in either
    native.pop("log_veil_ratio", None)
    _assert_grads_close(native, reference)


def test_the_options_gradients_match_finite_differences():
    """The twin's gradients of log κ, w's and g's raws and (through τ_l) the height rate, against central
    differences in float64 — the native kernels are held to the twin above."""
    field = _field("fog", dtype=torch.float64, kernel="torch", **OPTIONS["all"])
    origins, dirs, t = (x.double() for x in _rays(12, 9, seed=7, far=6.0))
    g = torch.Generator().manual_seed(8)
    weights = [torch.randn(t.shape + (3,), generator=g, dtype=torch.float64) for _ in range(3)]

    def loss() -> torch.Tensor:
        return _integrate_loss(field.integrate(origins, dirs, t), weights)

    loss().backward()
    for name in ("log_veil_ratio", "phase_weight_logit", "phase_g_raw", "height_rate"):
        param = field.params[name]
        for i in range(param.numel()):
            with torch.no_grad():
                keep = float(param.view(-1)[i])
                param.view(-1)[i] = keep + 1e-6
                up = float(loss())
                param.view(-1)[i] = keep - 1e-6
                down = float(loss())
                param.view(-1)[i] = keep
            numeric = (up - down) / 2e-6
            assert abs(numeric) > 1e-6, name
            assert float(param.grad.view(-1)[i]) == pytest.approx(numeric, rel=1e-5, abs=1e-9), (name, i)


# ---------------------------------------------------------------- neutral values are today's numbers, bit for bit


def _neutral(field: MediumField) -> MediumField:
    """The field's options at their neutral values: κ = 1, w = 0 (τ_l has none: ℓ > 0 always)."""
    with torch.no_grad():
        if field.veil:
            field.params["log_veil_ratio"].zero_()
        if field.phase == "mixture":
            field.params["phase_weight_logit"].fill_(-math.inf)  # sigmoid(−∞) = 0 exactly
    return field


@pytest.mark.parametrize("kernel", ["native", "torch"])
@pytest.mark.parametrize("kind", ["fog", "water"])
def test_kappa_one_and_w_zero_are_the_field_without_the_options(kernel, kind):
    base = _field(kind, kernel=kernel)
    options = dict(phase="mixture", veil_ratio=True) if kind == "fog" else dict(phase="mixture")
    neutral = _neutral(_field(kind, kernel=kernel, **options))
    assert float(neutral.phase_weight.detach()) == 0.0
    origins, dirs, t = _rays(60, 11, seed=3, far=8.0)
    a, b = base.integrate(origins, dirs, t), neutral.integrate(origins, dirs, t)
    for name in ("trans_direct", "trans_back", "scatter"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    points = torch.randn(20, 3, generator=torch.Generator().manual_seed(4))
    omega = torch.nn.functional.normalize(torch.randn(20, 3, 3, generator=torch.Generator().manual_seed(5)), dim=-1)
    assert torch.equal(base.radiance(points, omega), neutral.radiance(points, omega))
    # the raw grid's gradient too (the kernels compute the very same expressions with the options neutral)
    loss_weights = torch.randn(t.shape + (3,), generator=torch.Generator().manual_seed(6))
    for field in (base, neutral):
        (field.integrate(origins, dirs, t).scatter * loss_weights).sum().backward()
    assert torch.equal(base.params["grid"].grad, neutral.params["grid"].grad)


def _hybrid(options: dict, evaluation: str = "frustum", kernel: str = "torch", neutral: bool = True):
    from pipelines.model.gaussians import GaussianLearningRates
    from pipelines.model.hybrid import HybridModel, HybridOptions

    from .test_medium import _gaussians

    params, colors = _gaussians()
    init = MediumInit(airlight=(0.7, 0.75, 0.8), sigma=(0.15,) * 3, sun_fraction=0.5, veil_ratio=KAPPA,
                      phase_weight=W, phase_g=G)
    field = MediumField("fog", np.zeros(3), np.full(3, 2.0), 8, sigma_unit=0.25, init=init,
                        veil_ratio=options.get("veil_ratio") == "learn", phase=options.get("phase", "sggx"),
                        kernel=kernel)
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():  # an anisotropic, uneven medium: the phase and the extinction both matter
        field.params["grid"].add_(torch.randn(field.params["grid"].shape, generator=g) * 0.4)
    raw = {"means": params.means, "sh_dc": (colors - 0.5) / 0.28209479177387814,
           "sh_rest": torch.zeros(len(colors), 15, 3), "opacity_logits": torch.logit(params.opacities),
           "log_scales": params.scales.log(), "quats": params.quats}
    return HybridModel(raw, 4.0, GaussianLearningRates(), _neutral(field) if neutral else field,
                       HybridOptions(evaluation=evaluation, samples=16, **options), init)


@pytest.mark.parametrize("kernel", ["native", "torch"])
@pytest.mark.parametrize("evaluation", ["frustum", "gaussian"])
def test_hybrid_renders_with_kappa_one_and_w_zero_are_todays_bit_for_bit(evaluation, kernel):
    from .test_medium import BACKEND, _camera

    cam = _camera()
    with torch.no_grad():
        today = _hybrid({}, evaluation, kernel).render(cam, sh_degree=0, backend=BACKEND, components=True)
        for options in ({"veil_ratio": "learn"}, {"phase": "mixture"}, {"veil_ratio": "learn", "phase": "mixture"}):
            got = _hybrid(options, evaluation, kernel).render(cam, sh_degree=0, backend=BACKEND, components=True)
            for name in ("rgb", "clean", "surface", "medium", "transmission", "depth", "alpha"):
                assert torch.equal(getattr(today, name), getattr(got, name)), (options, name)
            # away from the neutral values (κ = (0.7, 1.3, 2), w = 0.4) the same model renders otherwise
            moved = _hybrid(options, evaluation, kernel, neutral=False)
            assert float((moved.render(cam, sh_degree=0, backend=BACKEND).rgb - today.rgb).abs().max()) > 1e-3


# ---------------------------------------------------------------- the maths


def _fibonacci_sphere(n: int) -> torch.Tensor:  # [n, 3] unit, equal-area cells
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + math.sqrt(5)) * i
    r = torch.sqrt(1 - z * z)
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1)


@pytest.mark.parametrize("g", [-0.9, -0.3, 0.0, 0.5, 0.7, 0.9])
def test_the_hg_lobe_integrates_to_one_and_peaks_forward(g):
    dirs = _fibonacci_sphere(400_000)
    travel = torch.nn.functional.normalize(torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64), dim=0)
    lobe = hg_phase(torch.tensor(g, dtype=torch.float64), dirs @ travel)  # cos θ against the light's travel
    assert abs(float(lobe.mean()) * 4 * math.pi - 1.0) < 1e-3
    forward = float(hg_phase(torch.tensor(g, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64)))
    assert forward == pytest.approx((1 + g) / (4 * math.pi * (1 - g) ** 2))
    if g > 0:
        assert forward == pytest.approx(float(lobe.max()), rel=1e-3) and forward > 1 / (4 * math.pi)


@pytest.mark.parametrize("kernel", ["native", "torch"])
def test_the_mixture_is_bright_looking_toward_the_light(kernel):
    """cos θ = −ω_i · ω_o: a camera looking toward the sun (ω_o = −ω_i, the light travels on toward it) sees
    the forward peak, one looking away from it (ω_o = ω_i) the back-scatter; with isotropic microflakes
    L_s = ρ (L_amb + E ((1 − w)/4π + w f_HG(cos θ)))."""
    init = MediumInit(airlight=(0.5, 0.5, 0.5), sigma=(0.2,) * 3, phase_weight=0.6, phase_g=0.8)
    field = MediumField("fog", np.zeros(3), np.ones(3), 4, 1.0, init, kernel=kernel, phase="mixture")
    sun = field.sun_direction.detach()
    omega = torch.stack([-sun, sun])[None]  # [1, 2, 3]: toward the light, away from it
    got = field.radiance(torch.zeros(1, 3), omega)[0].detach()
    w, g = 0.6, 0.8
    for k, cos in enumerate((1.0, -1.0)):
        phase = (1 - w) / (4 * math.pi) + w * (1 - g * g) / (4 * math.pi * (1 + g * g - 2 * g * cos) ** 1.5)
        expected = 0.5 * (field.ambient.detach() + field.sun_radiance.detach() * phase)
        torch.testing.assert_close(got[k], expected.float(), rtol=1e-5, atol=1e-7)
    sun_term = got - 0.5 * field.ambient.detach()  # ρ E f_p: forward is (1 + g)³/(1 − g)³-ish brighter
    assert bool((sun_term[0] > 20 * sun_term[1]).all())


@pytest.mark.parametrize("rate", [-0.3, -1e-6, 0.0, 1e-7, 3e-5, 0.2, 1.5])
def test_the_light_path_length_is_the_integral_of_the_exponential(rate):
    length = 7.0
    s = torch.linspace(0, length, 200_001, dtype=torch.float64)
    numeric = float(torch.trapezoid(torch.exp(-rate * s), s))
    got = float(light_path_length(torch.tensor([rate], dtype=torch.float64), length))
    assert got == pytest.approx(numeric, rel=1e-9)
    if rate > 0.5:  # the exponential atmosphere's σ/(k μ) as the path grows
        assert float(light_path_length(torch.tensor([rate], dtype=torch.float64), 200.0)) == pytest.approx(1 / rate)


def test_the_light_transmittance_is_the_field_integrated_toward_the_light():
    """τ_l(x) = exp(−σ_D(x) ℓ) against a quadrature of the field's own extinction along x + s ω_l over the
    box's diagonal, in a medium homogeneous but for the height trend (the clamp of |k h| not reached)."""
    init = MediumInit(airlight=(0.5, 0.6, 0.7), sigma=(0.2, 0.3, 0.4), sun_fraction=1.0)
    field = MediumField("fog", np.zeros(3), np.full(3, 2.0), 8, 0.5, init, dtype=torch.float64, up=(0, 0, 1),
                        light="height")
    with torch.no_grad():
        field.params["height_rate"].fill_(1.2)
        field.params["sun_dir"].copy_(torch.tensor([0.4, 0.2, 0.9], dtype=torch.float64))
    x = torch.tensor([[0.3, -0.4, -0.5]], dtype=torch.float64)
    length = 2 * float(field.box_half.norm())
    s = torch.linspace(0, length, 20_001, dtype=torch.float64)
    path = x + s[:, None] * field.sun_direction.detach()
    depth = torch.trapezoid(field.query(path).sigma_direct, s, dim=0)  # [3]
    sigma_x = field.query(x).sigma_direct[0]
    torch.testing.assert_close(sigma_x * field.light_path().detach(), depth.detach(), rtol=1e-8, atol=0)
    # and the in-scatter carries it: the sun's term is E τ_l f_p (isotropic microflakes: f_p = 1/4π)
    omega = torch.tensor([[[0.0, 1.0, 0.0]]], dtype=torch.float64)
    got = field.radiance(x, omega)[0, 0].detach()
    albedo = field.query(x).albedo[0].detach()
    expected = albedo * (field.ambient + field.sun_radiance * torch.exp(-depth) / (4 * math.pi)).detach()
    torch.testing.assert_close(got, expected, rtol=1e-8, atol=0)


# ---------------------------------------------------------------- the model's options


def test_the_hybrid_options_reach_the_field_the_optimiser_and_the_record():
    from dataclasses import replace

    from pipelines.model.hybrid import HybridOptions

    model = _hybrid({"veil_ratio": "learn", "phase": "mixture"})
    with torch.no_grad():
        model.medium.params["phase_weight_logit"].fill_(0.0)
    groups = {g["name"]: g["params"] for g in model.param_groups()}
    p = model.medium.params
    assert any(q is p["log_veil_ratio"] for q in groups["medium_scale"])
    assert any(q is p["phase_weight_logit"] for q in groups["medium_lights"])
    assert any(q is p["phase_g_raw"] for q in groups["medium_lights"])
    info = json.loads(json.dumps(model.artifacts()["medium.json"]))
    assert info["veil_ratio"] == pytest.approx([1.0, 1.0, 1.0])
    assert info["phase"]["kind"] == "mixture" and info["phase"]["weight"] == pytest.approx(0.5)
    assert info["phase"]["g"] == pytest.approx(G)
    assert model.log_values()["phase_weight"] == pytest.approx(0.5)
    today = _hybrid({})
    assert not any("veil" in n or "phase" in n for n in today.medium.params)
    assert json.loads(json.dumps(today.artifacts()["medium.json"]))["veil_ratio"] is None
    # a state saved with other options is refused, one saved before them loads as "off"
    with pytest.raises(ValueError, match="veil ratio"):
        today.medium.load_state_dict(model.medium.state_dict())
    old = today.medium.state_dict()
    for key in ("veil_ratio", "phase", "light"):
        old.pop(key)
    today.medium.load_state_dict(old)
    for bad in (dict(kind="water", veil_ratio="learn"), dict(phase="hg"), dict(phase_weight=1.0),
                dict(phase_g=0.95), dict(light_transmittance="on")):
        with pytest.raises(ValueError):
            replace(HybridOptions(), **bad).check()

