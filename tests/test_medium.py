"""The medium branch: field, quadrature, per-view evaluation and the hybrid image formation (issue #7).

Every reference value here is computed independently of the code under test: closed forms for a
homogeneous medium, a fine quadrature for the convergence check, finite differences for gradients.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipelines.model.medium import MediumField, MediumInit, contract, sggx_matrix, sggx_phase, trilinear
from pipelines.model.medium_view import ExactMedium, FrustumMedium
from pipelines.raster import Camera, GaussianParams, available_backends, rasterize

BACKEND = "cpu" if "cpu" in available_backends() else "torch"
SIGMA = 0.15
AIRLIGHT = (0.7, 0.75, 0.8)


def _camera(width: int = 48, height: int = 36, dtype=torch.float32) -> Camera:
    """At (0, 0, -4) looking down +z (world = camera axes shifted)."""
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[2, 3] = 4.0
    f = 0.9 * width
    K = torch.tensor([[f, 0, width / 2], [0, f, height / 2], [0, 0, 1.0]], dtype=dtype)
    return Camera(viewmat=viewmat, K=K, width=width, height=height)


def _field(kind: str = "fog", resolution: int = 8, dtype=torch.float64, sun: bool = False, seed: int | None = None,
           sigma: float = SIGMA) -> MediumField:
    """A homogeneous medium (albedo 0.5, no sun unless asked) over the box [-2, 2]³, far colour = A."""
    init = MediumInit(airlight=AIRLIGHT, sigma=(sigma,) * 3, sun_fraction=0.5 if sun else 1e-30,
                      background=AIRLIGHT)
    field = MediumField(kind, np.zeros(3), np.full(3, 2.0), resolution, sigma_unit=1.0, init=init, dtype=dtype)
    if seed is not None:  # smooth random variation of every channel
        g = torch.Generator().manual_seed(seed)
        x = torch.linspace(-1, 1, resolution, dtype=dtype)
        with torch.no_grad():
            bump = torch.sin(2 * x)[:, None, None] * torch.cos(1.5 * x)[None, :, None] + 0.5 * x[None, None, :]
            field.params["grid"] += 0.3 * bump[..., None] * torch.rand(field.channels, generator=g, dtype=dtype)
    return field


def _gaussians(n: int = 30, seed: int = 0, dtype=torch.float32) -> tuple[GaussianParams, torch.Tensor]:
    rng = np.random.default_rng(seed)
    means = rng.uniform([-1.2, -0.9, -1.0], [1.2, 0.9, 1.5], (n, 3))
    params = GaussianParams(
        means=torch.tensor(means, dtype=dtype), quats=torch.tensor(rng.standard_normal((n, 4)), dtype=dtype),
        scales=torch.tensor(rng.uniform(0.08, 0.25, (n, 3)), dtype=dtype),
        opacities=torch.tensor(rng.uniform(0.5, 0.95, n), dtype=dtype))
    return params, torch.tensor(rng.uniform(0.05, 0.95, (n, 3)), dtype=dtype)


# ---------------------------------------------------------------- closed forms


def test_homogeneous_medium_is_the_closed_form_per_gaussian():
    """τ_i = e^{−σ s_i} and (1 − τ_i) A_i = (1 − e^{−σ s_i}) ρ L_amb, exactly, for every quadrature size."""
    field = _field()
    cam = _camera(dtype=torch.float64)
    params, _ = _gaussians(dtype=torch.float64)
    dist = (params.means - torch.tensor([0.0, 0.0, -4.0], dtype=torch.float64)).norm(dim=-1, keepdim=True)
    tau = torch.exp(-SIGMA * dist)
    for samples in (1, 4, 32):
        med = ExactMedium(field, cam, far=200.0, samples=samples).lookup(params.means)
        torch.testing.assert_close(med.trans_direct, tau.expand(-1, 3), rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(med.scatter, (1 - tau) * torch.tensor(AIRLIGHT, dtype=torch.float64),
                                   rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(field.airlight(), torch.tensor(AIRLIGHT, dtype=torch.float64))


@pytest.mark.parametrize("evaluation", ["gaussian", "frustum"])
def test_hybrid_render_reduces_to_the_closed_form_image(evaluation):
    """I = Σ T_i α_i (τ_i c_i + (1 − τ_i) A) + T_N A, with τ_i = e^{−σ s_i} computed here by hand."""
    from pipelines.model.gaussians import GaussianLearningRates
    from pipelines.model.hybrid import HybridModel, HybridOptions

    params, colors = _gaussians()
    cam = _camera()
    field = _field(dtype=torch.float32)
    raw = {"means": params.means, "sh_dc": (colors - 0.5) / 0.28209479177387814,
           "sh_rest": torch.zeros(len(colors), 15, 3), "opacity_logits": torch.logit(params.opacities),
           "log_scales": params.scales.log(), "quats": params.quats}
    model = HybridModel(raw, 4.0, GaussianLearningRates(), field,
                        HybridOptions(evaluation=evaluation, samples=64, far_factor=100.0), MediumInit(AIRLIGHT, (SIGMA,) * 3))
    with torch.no_grad():
        render = model.render(cam, sh_degree=0, backend=BACKEND, components=True)
        dist = (params.means - torch.tensor([0.0, 0.0, -4.0])).norm(dim=-1, keepdim=True)
        tau = torch.exp(-SIGMA * dist)
        airlight = torch.tensor(AIRLIGHT)
        expected = rasterize(params, cam, tau * colors + (1 - tau) * airlight, backend=BACKEND)
        expected_rgb = expected.colors + (1 - expected.alpha) * airlight
        clean = rasterize(params, cam, colors, backend=BACKEND).colors + (1 - expected.alpha) * airlight
    # the far bound is 400 units: e^{−0.15·400} leaves nothing of the far colour's own term to differ
    atol = 1e-5 if evaluation == "gaussian" else 2e-3  # the frustum lattice interpolates τ between nodes
    torch.testing.assert_close(render.rgb, expected_rgb, atol=atol, rtol=0)
    torch.testing.assert_close(render.surface + render.medium, render.rgb)
    torch.testing.assert_close(render.clean, clean, atol=1e-5, rtol=0)
    assert render.transmission.shape == render.rgb.shape
    assert float((render.rgb - clean).abs().max()) > 0.05  # the medium really changed the picture


def test_quadrature_converges_as_samples_grow():
    field = _field(seed=3, sun=True)
    cam = _camera(dtype=torch.float64)
    params, _ = _gaussians(n=50, dtype=torch.float64)
    torch.set_grad_enabled(False)
    reference = ExactMedium(field, cam, far=50.0, samples=2048).lookup(params.means)
    errors = []
    for samples in (2, 4, 8, 16, 32, 64):
        med = ExactMedium(field, cam, far=50.0, samples=samples).lookup(params.means)
        errors.append(float(torch.maximum((med.scatter - reference.scatter).abs().max(),
                                          (med.trans_direct - reference.trans_direct).abs().max())))
    torch.set_grad_enabled(True)
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    assert errors[-1] < 1e-3 and errors[0] > 10 * errors[-1], errors


def test_frustum_lattice_matches_exact_quadrature():
    field = _field(seed=5, sun=True)
    cam = _camera(width=80, height=60, dtype=torch.float64)
    params, _ = _gaussians(n=200, seed=2, dtype=torch.float64)
    exact = ExactMedium(field, cam, far=50.0, samples=512).lookup(params.means)
    frustum = FrustumMedium(field, cam, far=50.0, samples=64, cell_px=8).lookup(params.means)
    torch.testing.assert_close(frustum.trans_direct, exact.trans_direct, atol=2e-3, rtol=0)
    torch.testing.assert_close(frustum.scatter, exact.scatter, atol=2e-3, rtol=0)
    far_exact = ExactMedium(field, cam, far=50.0, samples=512, background_cell_px=4).background()
    far_frustum = FrustumMedium(field, cam, far=50.0, samples=64, cell_px=8).background()
    for a, b in zip(far_frustum, far_exact):
        torch.testing.assert_close(a, b, atol=5e-3, rtol=0)


def test_fog_equals_water_when_both_extinctions_agree():
    fog = _field("fog", seed=7, sun=True)
    water = _field("water", seed=7, sun=True)
    with torch.no_grad():  # water's channels: σ_D, σ_B, then fog's remaining channels
        water.params["grid"].copy_(torch.cat([fog.params["grid"][..., :3], fog.params["grid"]], dim=-1))
        for k in ("log_ambient", "log_sun", "sun_dir", "background_logit"):
            water.params[k].copy_(fog.params[k])
    cam = _camera(dtype=torch.float64)
    params, _ = _gaussians(dtype=torch.float64)
    for cls, kw in ((ExactMedium, {}), (FrustumMedium, {"cell_px": 8})):
        a = cls(fog, cam, far=30.0, samples=16, **kw)
        b = cls(water, cam, far=30.0, samples=16, **kw)
        ga, gb = a.lookup(params.means), b.lookup(params.means)
        torch.testing.assert_close(ga.trans_direct, gb.trans_direct, rtol=1e-12, atol=1e-12)
        torch.testing.assert_close(ga.scatter, gb.scatter, rtol=1e-12, atol=1e-12)
        for x, y in zip(a.background(), b.background()):
            torch.testing.assert_close(x, y, rtol=1e-12, atol=1e-12)
    # and a water medium with σ_B ≠ σ_D is different: the check above can fail
    with torch.no_grad():
        water.params["grid"][..., 3:6] += 0.5
    ga = ExactMedium(fog, cam, far=30.0, samples=16).lookup(params.means)
    gb = ExactMedium(water, cam, far=30.0, samples=16).lookup(params.means)
    torch.testing.assert_close(ga.trans_direct, gb.trans_direct, rtol=1e-12, atol=1e-12)
    assert float((ga.scatter - gb.scatter).abs().max()) > 1e-3


def test_water_keeps_direct_and_backscatter_extinction_apart():
    """Homogeneous water: τ^D = e^{−σ_D s}, S = (1 − e^{−σ_B s}) ρ L_amb (SeaThru's closed form)."""
    init = MediumInit(airlight=(0.05, 0.22, 0.3), sigma=(0.25, 0.09, 0.07), sigma_back=(0.3, 0.15, 0.12),
                      sun_fraction=1e-30)
    field = MediumField("water", np.zeros(3), np.full(3, 2.0), 4, 1.0, init, dtype=torch.float64)
    cam = _camera(dtype=torch.float64)
    params, _ = _gaussians(dtype=torch.float64)
    dist = (params.means - torch.tensor([0.0, 0.0, -4.0], dtype=torch.float64)).norm(dim=-1, keepdim=True)
    med = ExactMedium(field, cam, far=100.0, samples=8).lookup(params.means)
    sd, sb = torch.tensor([0.25, 0.09, 0.07], dtype=torch.float64), torch.tensor([0.3, 0.15, 0.12], dtype=torch.float64)
    torch.testing.assert_close(med.trans_direct, torch.exp(-sd * dist))
    torch.testing.assert_close(med.scatter, (1 - torch.exp(-sb * dist)) * torch.tensor([0.05, 0.22, 0.3], dtype=torch.float64))


# ---------------------------------------------------------------- gradients


@pytest.mark.parametrize("evaluation", ["gaussian", "frustum"])
@pytest.mark.parametrize("kind", ["fog", "water"])
def test_medium_gradients_match_finite_differences(kind, evaluation):
    """σ, ρ, S (grid channels), the global extinction scale and height rate, and the lights (ambient, sun,
    far colour)."""
    field = _field(kind, resolution=4, seed=11, sun=True)
    with torch.no_grad():
        field.params["height_rate"].fill_(0.3)  # a trend in height (its gradient is checked away from 0)
    cam = _camera(width=16, height=12, dtype=torch.float64)
    params, _ = _gaussians(n=8, dtype=torch.float64)
    names = ["grid", "log_sigma_scale", "height_rate", "log_ambient", "log_sun", "sun_dir", "background_logit"]
    weights = torch.rand(8, 6, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def loss(*tensors):
        field.params = dict(zip(names, tensors))  # a plain dict keeps the graph (a ParameterDict re-wraps)
        view = (ExactMedium(field, cam, far=20.0, samples=6) if evaluation == "gaussian"
                else FrustumMedium(field, cam, far=20.0, samples=6, cell_px=6))
        med = view.lookup(params.means)
        far_radiance, far_trans = view.background()
        return ((torch.cat([med.trans_direct, med.scatter], -1) * weights).sum()
                + far_radiance.square().mean() + far_trans.mean())

    inputs = tuple(field.params[n].detach().clone().requires_grad_(True) for n in names)
    # fast mode: the Jacobian against random directions (vector-Jacobian products) instead of entry by entry
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_trilinear_matches_grid_sample_and_interpolates_linearly():
    import torch.nn.functional as F

    g = torch.Generator().manual_seed(0)
    values = torch.rand(5, 6, 7, 3, generator=g, dtype=torch.float64)
    coords = torch.rand(100, 3, generator=g, dtype=torch.float64) * 2.2 - 1.1  # some outside: clamped
    ours = trilinear(values, coords)
    # grid_sample's input is [1, C, D, H, W] read at (x → W, y → H, z → D)
    theirs = F.grid_sample(values.permute(3, 0, 1, 2)[None], coords.flip(-1).view(1, 1, 1, -1, 3),
                           mode="bilinear", padding_mode="border", align_corners=True).view(3, -1).T
    torch.testing.assert_close(ours, theirs)
    torch.testing.assert_close(trilinear(values, torch.tensor([[-1.0, -1.0, 1.0]], dtype=torch.float64)),
                               values[0, 0, -1][None])


# ---------------------------------------------------------------- SGGX, contraction, airlight


def test_sggx_isotropic_is_uniform_and_anisotropic_integrates_to_one():
    g = torch.Generator().manual_seed(1)
    dirs = torch.randn(20000, 3, generator=g, dtype=torch.float64)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    omega_in = torch.tensor([0.3, -0.5, 0.8], dtype=torch.float64)
    omega_in = omega_in / omega_in.norm()
    iso = sggx_phase(torch.zeros(len(dirs), 3, dtype=torch.float64),
                     torch.tensor([[1.0, 0, 0, 0]], dtype=torch.float64).expand(len(dirs), 4), omega_in, dirs)
    torch.testing.assert_close(iso, torch.full_like(iso, 1 / (4 * math.pi)))
    for k in range(3):
        log_scales = (torch.randn(3, generator=g, dtype=torch.float64) * 1.2).expand(len(dirs), 3)
        quat = torch.randn(4, generator=g, dtype=torch.float64).expand(len(dirs), 4)
        phase = sggx_phase(log_scales, quat, omega_in, dirs)
        integral = float(phase.mean() * 4 * math.pi)  # Monte-Carlo over uniform directions
        assert abs(integral - 1.0) < 0.05, integral
        assert float(phase.std()) > 1e-3  # anisotropic: not the uniform phase


def test_sggx_matrix_is_spd_and_phase_matches_the_matrix_formula():
    g = torch.Generator().manual_seed(2)
    log_scales = torch.randn(50, 3, generator=g, dtype=torch.float64)
    quats = torch.randn(50, 4, generator=g, dtype=torch.float64)
    S = sggx_matrix(log_scales, quats)
    assert bool((torch.linalg.eigvalsh(S) > 0).all())
    torch.testing.assert_close(S, S.transpose(-1, -2))
    wi = torch.randn(50, 3, generator=g, dtype=torch.float64)
    wi = wi / wi.norm(dim=-1, keepdim=True)
    wo = torch.randn(50, 3, generator=g, dtype=torch.float64)
    wo = wo / wo.norm(dim=-1, keepdim=True)
    h = (wi + wo) / (wi + wo).norm(dim=-1, keepdim=True)
    sigma = torch.sqrt(torch.einsum("pi,pij,pj->p", wi, S, wi))
    D = 1 / (math.pi * torch.sqrt(torch.linalg.det(S)) * torch.einsum("pi,pij,pj->p", h, torch.linalg.inv(S), h) ** 2)
    torch.testing.assert_close(sggx_phase(log_scales, quats, wi, wo), D / (4 * sigma))


def test_sggx_phase_broadcasts_points_against_views():
    """[P, 1] microflakes against [P, V] view directions give the phase of every (point, view) pair."""
    g = torch.Generator().manual_seed(3)
    log_scales = torch.randn(7, 3, generator=g, dtype=torch.float64)
    quats = torch.randn(7, 4, generator=g, dtype=torch.float64)
    light = torch.tensor([0.2, 0.9, -0.4], dtype=torch.float64)
    light = light / light.norm()
    views = torch.randn(7, 5, 3, generator=g, dtype=torch.float64)
    views = views / views.norm(dim=-1, keepdim=True)
    views[2, 3] = -light  # the degenerate half-vector, inside a broadcast batch
    broadcast = sggx_phase(log_scales[:, None], quats[:, None], light, views)
    assert broadcast.shape == (7, 5)
    flat = sggx_phase(log_scales.repeat_interleave(5, 0), quats.repeat_interleave(5, 0), light,
                      views.reshape(-1, 3))
    torch.testing.assert_close(broadcast.reshape(-1), flat)
    assert bool(torch.isfinite(broadcast).all())


def test_contraction_is_continuous_and_bounded():
    y = torch.tensor([[0.5, -0.2, 0.1], [1.0, 0.3, 0.0], [1.0 + 1e-9, 0.3, 0.0], [4.0, -8.0, 2.0], [1e9, 0, 0]],
                     dtype=torch.float64)
    c = contract(y)
    torch.testing.assert_close(c[0], y[0])
    torch.testing.assert_close(c[1], c[2], atol=1e-8, rtol=0)
    assert float(c.abs().max()) <= 2.0
    torch.testing.assert_close(c[3], (2 - 1 / 8.0) * y[3] / 8.0)


def test_airlight_is_the_extinction_weighted_albedo_times_ambient():
    field = _field(resolution=8)
    with torch.no_grad():  # half the inner nodes twice as dense with albedo 0.9, the rest 0.5
        inner = slice(2, 6)
        field.params["grid"][inner, inner, 2:4, 0:3] += math.log(2.0)
        field.params["grid"][inner, inner, 2:4, 3:6] = math.log(0.9 / 0.1)
    ambient = field.ambient
    axis = torch.linspace(-2, 2, 8)
    n_in = int((axis.abs() <= 1).sum()) ** 3  # nodes inside the box
    n_dense = int(((axis.abs() <= 1) & (torch.arange(8) >= 2) & (torch.arange(8) < 6)).sum()) ** 2 * 2
    expected = ambient * (2 * 0.9 * n_dense + 0.5 * (n_in - n_dense)) / (2 * n_dense + (n_in - n_dense))
    torch.testing.assert_close(field.airlight(), expected.to(field.airlight().dtype), rtol=1e-6, atol=1e-7)


def test_the_far_shell_covers_every_camera_ray_to_every_seed_point():
    """The medium ends beyond every surface the seed saw: a scene whose ground reaches far past the scene
    extent gets a far bound past the farthest seed point from every camera."""
    from types import SimpleNamespace

    from pipelines.model.gaussians import GaussianLearningRates
    from pipelines.model.hybrid import HybridModel, HybridOptions, farthest_point

    centers = np.array([[6.0, 0.0, 3.0], [-6.0, 0.0, 3.0], [0.0, -6.0, 3.0]])
    views = [SimpleNamespace(center=c) for c in centers]
    points = np.array([[0.0, 0.0, 0.0], [0.0, 80.0, 0.0]])  # the ground runs on to 80 units
    reach = farthest_point(SimpleNamespace(views=views), points)
    assert reach == pytest.approx(np.linalg.norm(points[1] - centers[2]))
    params, _ = _gaussians(n=2)
    raw = {"means": params.means, "sh_dc": torch.zeros(2, 3), "sh_rest": torch.zeros(2, 15, 3),
           "opacity_logits": torch.zeros(2), "log_scales": params.scales.log(), "quats": params.quats}
    model = HybridModel(raw, 6.6, GaussianLearningRates(), _field(dtype=torch.float32), HybridOptions(),
                        MediumInit(AIRLIGHT, (SIGMA,) * 3), reach=reach)
    distances = np.linalg.norm(points[None] - centers[:, None], axis=-1)
    assert model.far > distances.max() and model.far >= 10 * 6.6  # never nearer than the default
    near = HybridModel(dict(raw), 6.6, GaussianLearningRates(), _field(dtype=torch.float32), HybridOptions(),
                       MediumInit(AIRLIGHT, (SIGMA,) * 3), reach=5.0)
    assert near.far == pytest.approx(66.0)  # a compact scene keeps far_factor × extent


def test_the_height_rate_thins_the_medium_upward_and_keeps_the_centre():
    field = _field()
    centre = field.box_center[None]
    up, down = centre + torch.tensor([[0.0, 0.0, 1.5]], dtype=centre.dtype), centre - torch.tensor([[0.0, 0.0, 1.5]],
                                                                                                  dtype=centre.dtype)
    before = [field.query(p).sigma_direct for p in (centre, up, down)]
    torch.testing.assert_close(before[1], before[0])  # k = 0: no trend
    with torch.no_grad():
        field.params["height_rate"].fill_(0.5)  # σ_unit = 1: a scale height of 2 world units
    after = [field.query(p).sigma_direct for p in (centre, up, down)]
    torch.testing.assert_close(after[0], before[0])
    torch.testing.assert_close(after[1], before[0] * math.exp(-0.75))
    torch.testing.assert_close(after[2], before[0] * math.exp(0.75))
    with torch.no_grad():
        field.params["height_rate"].fill_(100.0)
    assert float(field.query(down).sigma_direct.max()) <= float(before[0].max()) * math.exp(8.0) * (1 + 1e-9)
