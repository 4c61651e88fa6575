"""Rasterizer tests: the torch twin (gradcheck, analytic cases), the native CPU kernel against the twin
(forward and every gradient), and CUDA against CPU where a GPU is present."""

from __future__ import annotations

import math

import pytest
import torch

from pipelines.raster import Camera, GaussianParams, RenderOutput, available_backends, rasterize
from pipelines.raster import torch_ref

CPU_BACKENDS = ["torch", "cpu"]


@pytest.fixture(autouse=True)
def _one_intra_op_thread():
    """The twin is thousands of tiny ops; on a shared 2-core machine two OpenMP threads per op stall at
    every barrier whenever the other core is busy (measured: 0.1 s -> 20 s). One thread keeps the file fast."""
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def make_camera(width: int, height: int, focal: float | None = None, pose_seed: int | None = None,
                dtype=torch.float32) -> Camera:
    f = focal if focal is not None else 0.9 * width
    K = torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    viewmat = torch.eye(4, dtype=dtype)
    if pose_seed is not None:  # a small rotation and shift, so the world-to-camera path is exercised
        g = torch.Generator().manual_seed(pose_seed)
        axis_angle = 0.15 * torch.randn(3, generator=g, dtype=torch.float64)
        angle = axis_angle.norm()
        k = axis_angle / angle
        kx = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=torch.float64)
        R = torch.eye(3, dtype=torch.float64) + torch.sin(angle) * kx + (1 - torch.cos(angle)) * kx @ kx
        viewmat[:3, :3] = R.to(dtype)
        viewmat[:3, 3] = (0.1 * torch.randn(3, generator=g, dtype=torch.float64)).to(dtype)
    return Camera(viewmat=viewmat, K=K, width=width, height=height)


def random_scene(n: int, camera: Camera, channels: int, seed: int, dtype=torch.float32,
                 px_sigma: tuple[float, float] = (0.5, 4.0)):
    """Gaussians spread over (and a bit beyond) the view, a few behind the camera, random anisotropy."""
    g = torch.Generator().manual_seed(seed)
    fx = float(camera.K[0, 0])
    z = 1.0 + 4.0 * torch.rand(n, generator=g, dtype=torch.float64)
    z[: max(1, n // 20)] *= -1.0  # behind the camera: culled
    half = torch.tensor([camera.width / 2 / fx, camera.height / 2 / fx], dtype=torch.float64)
    xy = (2 * torch.rand(n, 2, generator=g, dtype=torch.float64) - 1) * 1.3 * half * z.abs()[:, None]
    mean_cam = torch.cat([xy, z[:, None]], dim=1)
    R = camera.viewmat[:3, :3].double()
    t = camera.viewmat[:3, 3].double()
    means = (mean_cam - t) @ R  # world = R^T (cam - t)
    lo, hi = px_sigma
    sigma_px = lo * (hi / lo) ** torch.rand(n, 1, generator=g, dtype=torch.float64)
    aniso = torch.exp(0.4 * torch.randn(n, 3, generator=g, dtype=torch.float64))
    scales = sigma_px * aniso * z.abs()[:, None] / fx
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    opacities = 0.02 + 0.97 * torch.rand(n, generator=g, dtype=torch.float64)
    colors = torch.rand(n, channels, generator=g, dtype=torch.float64)
    gp = GaussianParams(means=means.to(dtype), quats=quats.to(dtype), scales=scales.to(dtype),
                        opacities=opacities.to(dtype))
    return gp, colors.to(dtype)


def leaf_copy(gp: GaussianParams, colors: torch.Tensor):
    leaves = [t.detach().clone().requires_grad_(True) for t in (gp.means, gp.quats, gp.scales, gp.opacities, colors)]
    return GaussianParams(*leaves[:4]), leaves[4], leaves


def weighted_loss(out: RenderOutput, seed: int) -> torch.Tensor:
    """A random linear functional of every output, so each output's gradient path is exercised."""
    g = torch.Generator().manual_seed(seed)
    terms = []
    for t in (out.colors, out.depth, out.alpha):
        terms.append((t * torch.randn(t.shape, generator=g, dtype=torch.float64).to(t.dtype)).sum())
    return sum(terms)


def render_with_grads(backend: str, gp, colors, camera, background=None, tile_size=16, seed=0):
    g2, c2, leaves = leaf_copy(gp, colors)
    out = rasterize(g2, camera, c2, backend=backend, background=background, tile_size=tile_size)
    weighted_loss(out, seed).backward()
    grads = {name: leaf.grad for name, leaf in zip(("means", "quats", "scales", "opacities", "colors"), leaves)}
    grads["means2d"] = out.means2d.grad
    return out, grads


# ------------------------------------------------------------------------------------------------
# native CPU kernel against the twin


@pytest.mark.parametrize(
    "n, width, height, channels, tile_size, seed",
    [
        (40, 37, 29, 1, 16, 0),
        (600, 64, 48, 3, 16, 1),
        (3000, 128, 96, 9, 16, 2),
        (900, 50, 42, 3, 8, 3),
        (1500, 97, 61, 9, 16, 4),
        (700, 45, 38, 3, 12, 5),  # a tile size without a SIMD instantiation: the generic path
        (1200, 80, 70, 1, 32, 6),
    ],
)
def test_native_matches_twin(n, width, height, channels, tile_size, seed):
    camera = make_camera(width, height, pose_seed=seed)
    gp, colors = random_scene(n, camera, channels, seed)
    background = torch.linspace(0.1, 0.9, channels) if seed % 2 else None
    ref, ref_grads = render_with_grads("torch", gp, colors, camera, background, tile_size, seed)
    nat, nat_grads = render_with_grads("cpu", gp, colors, camera, background, tile_size, seed)

    # the scene has to exercise something: visible and culled Gaussians, covered and empty pixels
    assert 0 < int((ref.radii > 0).sum()) < n
    assert float(ref.alpha.detach().max()) > 0.9
    torch.testing.assert_close(nat.radii, ref.radii, rtol=0, atol=0)
    torch.testing.assert_close(nat.means2d.detach(), ref.means2d.detach(), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(nat.colors, ref.colors, rtol=1e-5, atol=2e-5)
    torch.testing.assert_close(nat.alpha, ref.alpha, rtol=1e-5, atol=2e-5)
    torch.testing.assert_close(nat.depth, ref.depth, rtol=1e-4, atol=1e-4)
    for name in ("means", "quats", "scales", "opacities", "colors", "means2d"):
        ref_g, nat_g = ref_grads[name], nat_grads[name]
        assert nat_g is not None, name
        scale = float(ref_g.abs().max())
        assert scale > 0, name
        torch.testing.assert_close(nat_g, ref_g, rtol=1e-3, atol=2e-4 * scale, msg=lambda m: f"{name}: {m}")


def test_native_float64_inputs_and_no_grad():
    camera = make_camera(40, 32, dtype=torch.float64)
    gp, colors = random_scene(200, camera, 3, seed=7, dtype=torch.float64)
    with torch.no_grad():
        out = rasterize(gp, camera, colors, backend="cpu")
        ref = rasterize(gp, camera, colors, backend="torch")
    assert out.colors.dtype == torch.float64 and not out.means2d.requires_grad
    torch.testing.assert_close(out.colors, ref.colors, rtol=1e-4, atol=1e-4)
    _, grads = render_with_grads("cpu", gp, colors, camera)
    assert grads["means"].dtype == torch.float64 and bool(torch.isfinite(grads["means"]).all())


@pytest.mark.parametrize("n", [1500, 9000])  # 9000: above the size where the per-Gaussian loops go parallel
def test_native_deterministic_across_thread_counts(n):
    camera = make_camera(80, 64, pose_seed=11)
    gp, colors = random_scene(n, camera, 3, seed=11)
    saved = torch.get_num_threads()
    results = []
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            results.append(render_with_grads("cpu", gp, colors, camera))
    finally:
        torch.set_num_threads(saved)
    (o1, g1), (o2, g2) = results
    assert torch.equal(o1.colors, o2.colors) and torch.equal(o1.depth, o2.depth)
    for name in g1:
        assert torch.equal(g1[name], g2[name]), name


@pytest.mark.parametrize(
    "kind, tile_size",
    [("needles", 16), ("needles", 32), ("large", 16), ("large", 8), ("dense", 16), ("dense", 32)],
)
def test_native_matches_twin_extreme_footprints(kind, tile_size):
    """Footprints the native kernel's per-row chord bounds must still cover exactly: thin needles at every
    angle, Gaussians wider than a tile, and a dense opaque scene where most pixels hit the stop rule."""
    camera = make_camera(72, 56, pose_seed=21)
    seed = {"needles": 21, "large": 22, "dense": 23}[kind]
    if kind == "needles":
        gp, colors = random_scene(600, camera, 3, seed, px_sigma=(0.5, 6.0))
        squash = torch.tensor([6.0, 0.08, 1.0])  # one long axis, one very short one
        gp = GaussianParams(gp.means, gp.quats, gp.scales * squash, gp.opacities)
    elif kind == "large":
        gp, colors = random_scene(150, camera, 3, seed, px_sigma=(4.0, 14.0))
    else:
        gp, colors = random_scene(2500, camera, 3, seed, px_sigma=(1.0, 5.0))
        gp = GaussianParams(gp.means, gp.quats, gp.scales, 0.6 + 0.39 * gp.opacities)
    ref, ref_grads = render_with_grads("torch", gp, colors, camera, None, tile_size, seed)
    nat, nat_grads = render_with_grads("cpu", gp, colors, camera, None, tile_size, seed)
    torch.testing.assert_close(nat.colors, ref.colors, rtol=1e-5, atol=2e-5)
    torch.testing.assert_close(nat.alpha, ref.alpha, rtol=1e-5, atol=2e-5)
    torch.testing.assert_close(nat.depth, ref.depth, rtol=1e-4, atol=1e-4)
    for name in ("means", "quats", "scales", "opacities", "colors", "means2d"):
        ref_g, nat_g = ref_grads[name], nat_grads[name]
        scale = float(ref_g.abs().max())
        assert scale > 0, name
        torch.testing.assert_close(nat_g, ref_g, rtol=1e-3, atol=2e-4 * scale, msg=lambda m: f"{name}: {m}")


# ------------------------------------------------------------------------------------------------
# the twin itself


def test_twin_gradcheck_float64():
    camera = make_camera(12, 10, focal=12.0, dtype=torch.float64)
    # large, moderately opaque Gaussians near the centre: every pixel is far from the 1/255 cut-off,
    # nothing approaches T_min or alpha_max, and the boxes cover every 4x4 tile
    means = torch.tensor([[0.05, -0.02, 2.0], [-0.1, 0.08, 2.5], [0.02, 0.1, 3.0]], dtype=torch.float64)
    quats = torch.tensor([[1.0, 0.2, -0.1, 0.3], [0.9, -0.3, 0.2, 0.1], [1.0, 0.0, 0.4, -0.2]], dtype=torch.float64)
    scales = torch.tensor([[0.9, 0.6, 0.8], [0.7, 1.0, 0.6], [0.8, 0.9, 1.1]], dtype=torch.float64)
    opacities = torch.tensor([0.35, 0.5, 0.6], dtype=torch.float64)
    colors = torch.tensor([[0.9, 0.1], [0.2, 0.8], [0.5, 0.5]], dtype=torch.float64)
    inputs = tuple(t.clone().requires_grad_(True) for t in (means, quats, scales, opacities, colors))

    def render(m, q, s, o, c):
        out = rasterize(GaussianParams(m, q, s, o), camera, c, backend="torch", tile_size=4)
        return out.colors, out.depth, out.alpha

    out = render(*inputs)
    assert float(out[2].detach().min()) > 0.1  # every pixel is covered well above the cut-offs
    # fast mode: random projections of the Jacobian (the full one needs a backward pass per output pixel)
    assert torch.autograd.gradcheck(render, inputs, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True)


def test_twin_means2d_grad_is_the_2d_mean_gradient():
    camera = make_camera(48, 40, pose_seed=3, dtype=torch.float64)
    gp, colors = random_scene(120, camera, 3, seed=3, dtype=torch.float64)
    out, _ = render_with_grads("torch", gp, colors, camera, seed=9)
    # the same gradient, taken directly w.r.t. the projected means of the twin's maths
    proj = torch_ref.project(gp.means, gp.quats, gp.scales, camera.viewmat, camera.intrinsics,
                             camera.width, camera.height, camera.near, camera.far)
    m2d = proj.means2d.detach().clone().requires_grad_(True)
    from dataclasses import replace
    color, depth, alpha = torch_ref.composite_tiles(replace(proj, means2d=m2d), gp.opacities, colors,
                                                    camera.width, camera.height, 16)
    hit = alpha > 1e-6
    depth = torch.where(hit, depth / alpha.clamp_min(1e-6), torch.zeros_like(depth))
    direct = RenderOutput(colors=color, depth=depth[..., None], alpha=alpha[..., None], means2d=m2d, radii=proj.radii)
    weighted_loss(direct, 9).backward()
    assert float(m2d.grad.abs().max()) > 0
    torch.testing.assert_close(out.means2d.grad, m2d.grad)


# ------------------------------------------------------------------------------------------------
# analytic cases, on both CPU backends


def _single(mean, scale, opacity, quat=(1.0, 0.0, 0.0, 0.0)):
    return GaussianParams(
        means=torch.tensor([mean], dtype=torch.float32),
        quats=torch.tensor([quat], dtype=torch.float32),
        scales=torch.tensor([scale], dtype=torch.float32),
        opacities=torch.tensor([opacity], dtype=torch.float32),
    )


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_isotropic_gaussian_at_centre(backend):
    width = height = 65  # odd, so the principal point (32.5) is a pixel centre
    f, z, s, opacity = 80.0, 2.0, 0.05, 0.8
    camera = make_camera(width, height, focal=f)
    colour = torch.tensor([[0.25, 0.5, 1.0]])
    out = rasterize(_single((0.0, 0.0, z), (s, s, s), opacity), camera, colour, backend=backend)
    var = (f * s / z) ** 2 + torch_ref.EPS2D  # projected variance in px^2, with the dilation
    assert int(out.radii[0]) == math.ceil(3 * math.sqrt(var))
    torch.testing.assert_close(out.means2d[0], torch.tensor([32.5, 32.5]))
    torch.testing.assert_close(out.colors[32, 32], opacity * colour[0])  # the peak
    for k in (1, 2, 3):  # the radial profile
        expected = opacity * math.exp(-0.5 * k * k / var)
        torch.testing.assert_close(out.alpha[32, 32 + k, 0], torch.tensor(expected), rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(out.alpha[32 - k, 32, 0], torch.tensor(expected), rtol=1e-5, atol=1e-6)
    # footprint: the disc where opacity * exp(-d^2 / 2 var) >= 1/255
    footprint = math.pi * 2 * var * math.log(255 * opacity)
    assert abs(int((out.alpha > 0).sum()) - footprint) < 0.1 * footprint
    lit = out.alpha[..., 0] > 0
    torch.testing.assert_close(out.depth[..., 0][lit], torch.full((int(lit.sum()),), z))
    assert float(out.depth[..., 0][~lit].abs().max()) == 0.0


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_two_overlapping_gaussians_front_dominates(backend):
    camera = make_camera(33, 33, focal=40.0)
    red, green = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]

    def render(z_red, z_green, swap_order=False):
        means = [[0.0, 0.0, z_red], [0.0, 0.0, z_green]]
        cols = [red, green]
        if swap_order:  # input order must not matter, only depth
            means, cols = means[::-1], cols[::-1]
        gp = GaussianParams(torch.tensor(means), torch.tensor([[1.0, 0, 0, 0]] * 2),
                            torch.full((2, 3), 0.1), torch.tensor([0.9, 0.9]))
        return rasterize(gp, camera, torch.tensor(cols), backend=backend).colors[16, 16]

    red_front = render(2.0, 3.0)
    torch.testing.assert_close(red_front, torch.tensor([0.9, 0.1 * 0.9, 0.0]))
    green_front = render(3.0, 2.0)
    torch.testing.assert_close(green_front, torch.tensor([0.1 * 0.9, 0.9, 0.0]))
    torch.testing.assert_close(render(2.0, 3.0, swap_order=True), red_front)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_transmittance_stop_rule(backend):
    # five stacked Gaussians of opacity 0.95: T = 0.05, 2.5e-3, 1.25e-4, then 6.25e-6 < 1e-4, so the
    # fourth is dropped (3DGS rule) and compositing stops before the fifth
    camera = make_camera(17, 17, focal=20.0)
    n = 5
    gp = GaussianParams(torch.tensor([[0.0, 0.0, 2.0 + k] for k in range(n)]), torch.tensor([[1.0, 0, 0, 0]] * n),
                        torch.full((n, 3), 0.5), torch.full((n,), 0.95))
    out = rasterize(gp, camera, torch.eye(n), backend=backend)
    t_before = [1.0, 0.05, 0.0025]
    expected = torch.tensor([t * 0.95 for t in t_before] + [0.0, 0.0])
    torch.testing.assert_close(out.colors[8, 8], expected)
    torch.testing.assert_close(out.alpha[8, 8, 0], torch.tensor(1 - 1.25e-4))


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_culled_behind_camera_and_outside_image(backend):
    camera = make_camera(32, 24, focal=30.0)
    gp = GaussianParams(
        means=torch.tensor([[0.0, 0.0, -2.0], [0.0, 0.0, 0.005], [50.0, 0.0, 2.0], [0.0, -40.0, 2.0], [0.0, 0.0, 2.0]]),
        quats=torch.tensor([[1.0, 0, 0, 0]] * 5), scales=torch.full((5, 3), 0.05), opacities=torch.full((5,), 0.9),
    )
    colors = torch.ones(5, 3, requires_grad=True)
    means = gp.means.clone().requires_grad_(True)
    out = rasterize(GaussianParams(means, gp.quats, gp.scales, gp.opacities), camera, colors, backend=backend)
    assert out.radii.tolist()[:4] == [0, 0, 0, 0] and int(out.radii[4]) > 0
    out.colors.sum().backward()
    assert float(means.grad[:4].abs().max()) == 0.0 and float(colors.grad[:4].abs().max()) == 0.0
    assert float(colors.grad[4].abs().min()) > 0.0
    # only the visible one is drawn: identical to rendering it alone
    alone = rasterize(_single((0.0, 0.0, 2.0), (0.05,) * 3, 0.9), camera, torch.ones(1, 3), backend=backend)
    torch.testing.assert_close(out.colors.detach(), alone.colors)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_degenerate_scales_and_zero_quaternion(backend):
    camera = make_camera(21, 21, focal=20.0)
    gp = GaussianParams(
        means=torch.tensor([[0.0, 0.0, 2.0], [0.3, 0.0, 2.0], [-0.3, 0.2, 2.0]]),
        quats=torch.tensor([[1.0, 0, 0, 0], [0.0, 0.0, 0.0, 0.0], [0.3, 0.1, 0.0, 0.9]]),
        scales=torch.tensor([[0.0, 0.0, 0.0], [1e-12, 1e-12, 1e-12], [1e-8, 0.0, 0.2]]),
        opacities=torch.tensor([0.7, 0.6, 0.5]),
    )
    g2, colors, leaves = leaf_copy(gp, torch.tensor([[1.0], [1.0], [1.0]]))
    out = rasterize(g2, camera, colors, backend=backend)
    # a zero-size Gaussian is the dilation kernel alone: peak = opacity, radius ceil(3 sqrt(0.3)) = 2
    torch.testing.assert_close(out.colors[10, 10, 0], torch.tensor(0.7))
    assert int(out.radii[0]) == math.ceil(3 * math.sqrt(torch_ref.EPS2D))
    (out.colors.sum() + out.depth.sum()).backward()
    for t in (out.colors, out.depth, out.alpha, *[leaf.grad for leaf in leaves]):
        assert bool(torch.isfinite(t).all())


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_zero_opacity_draws_nothing(backend):
    camera = make_camera(16, 16, focal=16.0)
    out = rasterize(_single((0.0, 0.0, 2.0), (0.2, 0.2, 0.2), 0.0), camera, torch.ones(1, 2),
                    backend=backend, background=torch.tensor([0.3, 0.6]))
    assert int(out.radii[0]) > 0  # projected, just transparent
    assert float(out.alpha.abs().max()) == 0.0 and float(out.depth.abs().max()) == 0.0
    torch.testing.assert_close(out.colors, torch.tensor([0.3, 0.6]).expand(16, 16, 2))


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_empty_scene_gives_background(backend):
    camera = make_camera(20, 12)
    empty = GaussianParams(torch.zeros(0, 3, requires_grad=True), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0))
    background = torch.tensor([0.2, 0.4, 0.6])
    out = rasterize(empty, camera, torch.zeros(0, 3), backend=backend, background=background)
    assert out.colors.shape == (12, 20, 3) and out.depth.shape == (12, 20, 1) and out.alpha.shape == (12, 20, 1)
    assert out.means2d.shape == (0, 2) and out.radii.shape == (0,)
    torch.testing.assert_close(out.colors.detach(), background.expand(12, 20, 3))
    assert float(out.alpha.detach().abs().max()) == 0.0 and float(out.depth.detach().abs().max()) == 0.0
    if backend == "cpu":  # the autograd Function runs its backward even with nothing to differentiate
        out.colors.sum().backward()
        assert empty.means.grad is not None and empty.means.grad.shape == (0, 3)


def test_bad_inputs_are_rejected():
    camera = make_camera(8, 8)
    gp = _single((0.0, 0.0, 2.0), (0.1, 0.1, 0.1), 0.5)
    with pytest.raises(ValueError):
        rasterize(gp, camera, torch.ones(2, 3))
    with pytest.raises(ValueError):
        rasterize(gp, camera, torch.ones(1, 3), background=torch.ones(2))
    with pytest.raises(ValueError):
        rasterize(gp, camera, torch.ones(1, 3), backend="metal")
    with pytest.raises(ValueError):
        GaussianParams(torch.zeros(2, 3), torch.zeros(2, 4), torch.zeros(2, 3), torch.zeros(3))
    with pytest.raises(ValueError):
        Camera(viewmat=torch.eye(4), K=torch.eye(3), width=8, height=8, near=0.0)
    assert {"torch", "cpu"} <= set(available_backends())


def test_build_lock_recovers_from_a_build_killed_mid_compile(tmp_path):
    """A build killed while holding torch's baton must not make the next build (`make setup`) wait forever."""
    import signal
    import subprocess
    import sys
    import time

    directory = tmp_path / "ext"
    directory.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time, pathlib\n"
        "from pipelines.raster.native import build_lock\n"
        f"d = pathlib.Path({str(directory)!r})\n"
        "with build_lock(d):\n"
        "    (d / 'lock').touch()\n"  # what torch's FileBaton does when a build starts
        "    print('held', flush=True)\n"
        "    time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        from pipelines.raster.native import build_lock

        import fcntl
        with open(directory.with_name("ext.flock"), "a+") as handle:  # a live build is not disturbed
            with pytest.raises(BlockingIOError):
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert (directory / "lock").exists()
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=10)
        start = time.monotonic()
        with build_lock(directory):
            assert not (directory / "lock").exists()
        assert time.monotonic() - start < 5
    finally:
        holder.kill()
        holder.wait()


# ------------------------------------------------------------------------------------------------
# CUDA (gsplat) against the native CPU kernel


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_cuda_matches_cpu():
    pytest.importorskip("gsplat")
    camera = make_camera(96, 72, pose_seed=5)
    gp, colors = random_scene(2000, camera, 3, seed=5)
    cpu, cpu_grads = render_with_grads("cpu", gp, colors, camera)
    dev = torch.device("cuda")
    cam_gpu = Camera(camera.viewmat.to(dev), camera.K.to(dev), camera.width, camera.height)
    gp_gpu = GaussianParams(*(t.to(dev) for t in (gp.means, gp.quats, gp.scales, gp.opacities)))
    gpu, gpu_grads = render_with_grads("cuda", gp_gpu, colors.to(dev), cam_gpu)
    # gsplat bins with its own (tighter) radii, so pixels at the 3-sigma rim may differ slightly
    torch.testing.assert_close(gpu.colors.cpu(), cpu.colors, rtol=1e-3, atol=2e-2)
    torch.testing.assert_close(gpu.alpha.cpu(), cpu.alpha, rtol=1e-3, atol=2e-2)
    torch.testing.assert_close(gpu.means2d.detach().cpu(), cpu.means2d.detach(), rtol=1e-4, atol=1e-3)
    assert torch.equal(gpu.radii.cpu() > 0, cpu.radii > 0)
    for name in ("means", "quats", "scales", "opacities", "colors", "means2d"):
        ref, got = cpu_grads[name], gpu_grads[name].cpu()
        cos = torch.nn.functional.cosine_similarity(ref.flatten(), got.flatten(), dim=0)
        assert float(cos) > 0.98, name
