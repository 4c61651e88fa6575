"""The other sources of `synth`: Mitsuba 3's path tracer (--renderer mitsuba) and real photos under a laid
medium (--over): their truth, their geometry, their errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipelines.synthesize import SynthConfig, run as synth

TINY = dict(views=3, size=(48, 36), num_points=150, spp=16, inscatter=True)


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64) / 255.0


def _mitsuba():
    return pytest.importorskip("mitsuba", reason="the Mitsuba renderer needs the bench extra (pip install '.[bench]')")


# ---------------------------------------------------------------- the medium's optical depth (no Mitsuba)

def test_graded_fog_optical_depth_is_the_integral_of_the_grid_mitsuba_interpolates():
    """The transmittance written for a graded fog integrates the same piecewise-linear σ(z) Mitsuba's
    cell-centred grid gives (clamped beyond the end nodes): checked against a fine midpoint sum, for rays up,
    down, level and out of the box."""
    from pipelines.synth.physical import PhysicalMedium

    medium = PhysicalMedium("fog", (0.2, 0.2, 0.2), (0.9,) * 3, 0.7, 2.0, box_half=8.0, top=10.0, grid_nodes=16)
    origin = np.array([0.5, -3.0, 2.0])
    dirs = np.array([[0.0, 0.6, 0.8], [0.0, 0.8, -0.6], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    dist = np.array([6.0, 3.0, 4.0, 50.0])  # the last leaves the box at z = 10
    got = medium.optical_depth(origin, dirs, dist)
    z_nodes, values = medium.node_heights(), medium.node_values()
    for d, s, tau in zip(dirs, dist, got):
        length = min(s, float(medium.box_exit(origin, d[None])[0]))
        u = (np.arange(200_000) + 0.5) / 200_000 * length
        z = origin[2] + u * d[2]
        expected = 0.2 * np.interp(z, z_nodes, values).sum() * (length / len(u))
        assert tau[0] == pytest.approx(expected, rel=1e-5)
    assert got[3, 0] == pytest.approx(0.2 * np.interp(np.linspace(2, 10, 400_001), z_nodes, values).mean() * 8, rel=1e-4)
    homogeneous = PhysicalMedium("water", (0.3, 0.1, 0.05), (0.5,) * 3, 0.8, None, 8.0, 6.0)
    assert np.allclose(homogeneous.optical_depth(origin, dirs[:1], np.array([2.0])), [[0.6, 0.2, 0.1]])


def test_the_medium_box_closes_every_ray():
    from pipelines.synth.physical import PhysicalMedium

    medium = PhysicalMedium("fog", (0.1,) * 3, (0.9,) * 3, 0.7, None, box_half=5.0, top=4.0, z_min=-1.0)
    exit_ = medium.box_exit(np.zeros(3), np.array([[1.0, 0, 0], [0, 0, 1.0], [0, 0, -1.0], [0.6, 0.8, 0]]))
    assert np.allclose(exit_, [5.0, 4.0, 1.0, 6.25])


# ---------------------------------------------------------------- Mitsuba scenes

@pytest.fixture(scope="module")
def mitsuba_scenes(tmp_path_factory) -> dict[str, Path]:
    _mitsuba()
    root = tmp_path_factory.mktemp("mitsuba")
    scenes = {}
    for name, density in (("thin", 0.03), ("dense", 0.2)):
        scenes[name] = synth(SynthConfig(out=root / name, preset="fog", renderer="mitsuba", density=density, **TINY))
    return scenes


def test_mitsuba_layout_and_truth(mitsuba_scenes):
    scene = mitsuba_scenes["thin"]
    names = ["0000.png", "0001.png", "0002.png"]
    assert sorted(p.name for p in (scene / "images").iterdir()) == names
    assert sorted(p.name for p in (scene / "gt" / "clean").iterdir()) == names
    depth = np.load(scene / "gt" / "depth" / "0001.npy")
    trans = np.load(scene / "gt" / "transmission" / "0001.npy")
    assert depth.shape == (36, 48) and trans.shape == (36, 48, 3)
    assert np.isinf(depth).any() and np.isfinite(depth).any()
    medium = json.loads((scene / "gt" / "medium.json").read_text())
    assert medium["renderer"] == "mitsuba" and medium["density"] == 0.03 and len(medium["airlight"]) == 3
    assert 0 < min(medium["airlight"]) and max(medium["airlight"]) < 2  # the veil the photos show, fitted
    meta = json.loads((scene / "metadata.json").read_text())
    assert meta["config"]["renderer"] == "mitsuba" and meta["config"]["spp"] == 16
    # fog: the camera ray's transmittance of a homogeneous medium is exp(−σ · range) to the surface
    from pipelines.synthesize import build_cameras

    camera = build_cameras(SynthConfig(out=scene, **{k: v for k, v in TINY.items() if k in ("views", "size")}))[1]
    dirs, z_per_unit = camera.pixel_rays()
    surface = np.isfinite(depth.ravel())
    expected = np.exp(-0.03 * depth.ravel()[surface] / z_per_unit[surface])
    assert np.allclose(trans[..., 0].ravel()[surface], expected, rtol=1e-5)


def test_a_denser_mitsuba_fog_lowers_the_transmission_and_veils_more(mitsuba_scenes):
    def mean_transmission(scene: Path) -> float:
        return float(np.mean([np.load(p).mean() for p in (scene / "gt" / "transmission").glob("*.npy")]))

    thin, dense = mitsuba_scenes["thin"], mitsuba_scenes["dense"]
    assert mean_transmission(dense) < mean_transmission(thin) - 0.2
    # the photos differ from the clean images far more through the denser fog
    def departure(scene: Path) -> float:
        return float(np.mean([np.abs(read_rgb(p) - read_rgb(scene / "gt" / "clean" / p.name)).mean()
                              for p in (scene / "images").glob("*.png")]))

    assert departure(dense) > 2 * departure(thin)


def test_the_clean_image_is_the_foggy_render_when_the_fog_has_no_extinction(tmp_path: Path):
    """The clean truth is the same scene through a sensor with no medium. With an extinction of 0 the two
    renders see the same light; they differ by Monte Carlo noise only (their samples are not the same), as
    much as two clean renders of other seeds differ, and their means agree."""
    _mitsuba()
    from pipelines.synthesize import build_cameras, build_lighting
    from pipelines.synth.physical import PhysicalLighting, PhysicalRenderer, physical_medium
    from pipelines.synth.scene import default_scene

    cfg = SynthConfig(out=tmp_path, views=2, size=(48, 36))
    cameras = build_cameras(cfg)
    light = build_lighting(cfg)
    lighting = PhysicalLighting(light.sun_dir, light.sun_color, light.sky)
    params = {"density": 0.0, "height_scale": None, "albedo": (0.9, 0.9, 0.9), "hg_g": 0.7, "far": 40.0}
    renderer = PhysicalRenderer(default_scene(7.0), lighting, physical_medium("fog", params, 7.0, 4.0), cameras,
                                spp=64, max_depth=16, seed=0)
    observed, clean = renderer._render(renderer.observed_scene, 0, 0), renderer._render(renderer.clean_scene, 0, 1)
    other = renderer._render(renderer.clean_scene, 0, 2)
    noise = np.abs(clean - other).mean()
    assert np.abs(observed - clean).mean() <= 1.3 * noise
    assert np.allclose(observed.mean((0, 1)), clean.mean((0, 1)), rtol=0.02)
    # and through a real fog they do differ, by much more than the noise
    params["density"] = 0.15
    foggy = PhysicalRenderer(default_scene(7.0), lighting, physical_medium("fog", params, 7.0, 4.0), cameras,
                             spp=64, max_depth=16, seed=0)
    assert np.abs(foggy._render(foggy.observed_scene, 0, 0) - clean).mean() > 3 * noise


def test_mitsuba_images_agree_with_the_true_poses(mitsuba_scenes):
    """The points of sparse/0 project, in every view that tracks them, onto pixels of Mitsuba's photos that
    show their colour (a point's colour is the mean of its observations, as real SfM gives it): Mitsuba's
    camera is the COLMAP pose. Shifting the pixels by 3 breaks the agreement."""
    import pycolmap

    scene = mitsuba_scenes["thin"]
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    images = {im.image_id: read_rgb(scene / "images" / im.name) for im in rec.images.values()}
    agree, shifted = [], []
    for point in rec.points3D.values():
        for element in point.track.elements:
            image = rec.images[element.image_id]
            u, v = np.floor(image.points2D[element.point2D_idx].xy).astype(int)
            picture = images[element.image_id]
            colour = np.asarray(point.color) / 255.0
            agree.append(np.abs(picture[v, u] - colour).mean())
            shifted.append(np.abs(picture[(v + 3) % picture.shape[0], (u + 3) % picture.shape[1]] - colour).mean())
    assert len(agree) > 50
    assert np.median(agree) < 0.4 * np.median(shifted)


def test_the_same_mitsuba_arguments_give_the_same_files(tmp_path: Path, mitsuba_scenes):
    again = synth(SynthConfig(out=tmp_path / "again", preset="fog", renderer="mitsuba", density=0.03, **TINY))
    for path in sorted(p for p in mitsuba_scenes["thin"].rglob("*") if p.is_file()):
        rel = path.relative_to(mitsuba_scenes["thin"])
        assert (again / rel).read_bytes() == path.read_bytes(), rel


def test_mitsuba_water_is_lit_from_above_and_attenuates_red_fastest(tmp_path: Path):
    _mitsuba()
    scene = synth(SynthConfig(out=tmp_path / "water", preset="underwater", renderer="mitsuba",
                              beta_d=(0.4, 0.15, 0.1), sun_dir=(0.1, 0.1, 0.99), **TINY))
    trans = np.load(scene / "gt" / "transmission" / "0000.npy")
    depth = np.load(scene / "gt" / "depth" / "0000.npy")
    surface = np.isfinite(depth)
    assert (trans[surface][:, 0] < trans[surface][:, 2]).all()
    veil = json.loads((scene / "gt" / "medium.json").read_text())["airlight"]
    assert veil[0] < veil[2]  # the veil of water that takes red first is blue-green


@pytest.mark.parametrize("args, fragment", [
    (["--renderer", "mitsuba", "--airlight", "0.8,0.8,0.8"], "--airlight does not apply with --renderer mitsuba"),
    (["--renderer", "mitsuba", "--preset", "underwater", "--veil", "0.1,0.2,0.3"], "--veil does not apply"),
    (["--renderer", "mitsuba", "--albedo", "1.5,0.5,0.5"], "--albedo must be in [0, 1]"),
    (["--albedo", "0.5,0.5,0.5"], "--albedo applies to --renderer mitsuba"),
    (["--renderer", "pbrt"], "unknown --renderer 'pbrt'"),
    (["--renderer", "mitsuba", "--spp", "0"], "--spp must be at least 1"),
    (["--transmission", "0.3"], "--run and --transmission apply with --over"),
])
def test_bad_source_options_are_one_line_errors(tmp_path: Path, args, fragment):
    from scattercli.main import cli

    result = CliRunner().invoke(cli, ["synth", str(tmp_path / "out"), *args], obj={})
    assert result.exit_code == 2 and fragment in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


# ---------------------------------------------------------------- real photos under a laid medium

@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    """A clear 'capture' (a synthetic clear scene imported with its poses) and a short 3dgs run on it."""
    from scattercli.main import cli

    root = tmp_path_factory.mktemp("capture")
    scene = synth(SynthConfig(out=root / "clear", preset="clear", views=8, size=(64, 48), num_points=300))
    work = root / "work"
    runner = CliRunner()
    for args in (["calibrate", str(scene / "images"), "-o", str(work), "--colmap", str(scene / "sparse" / "0")],
                 ["seed", str(work)],
                 ["train", str(work), "--model", "3dgs", "--run", "clear", "--max-steps", "60", "--eval-every", "0"]):
        result = runner.invoke(cli, ["-q", *args], obj={})
        assert result.exit_code == 0, result.output
    return work


def _laid(capture: Path, out: Path, **medium) -> Path:
    return synth(SynthConfig(out=out, over=capture, run="clear", views=0, inscatter=True, num_points=0, **medium))


def test_no_medium_gives_back_the_photos(capture: Path, tmp_path: Path):
    scene = _laid(capture, tmp_path / "none", preset="fog", density=0.0, airlight=(0.0, 0.0, 0.0))
    photos = sorted((capture / "calibrate" / "images").iterdir())
    assert [p.stem for p in photos] == [p.stem for p in sorted((scene / "images").iterdir())]
    for photo in photos:
        assert np.array_equal(read_rgb(photo), read_rgb(scene / "images" / f"{photo.stem}.png"))
        assert np.array_equal(read_rgb(photo), read_rgb(scene / "gt" / "clean" / f"{photo.stem}.png"))


def test_the_laid_fog_is_koschmieder_with_the_runs_depth(capture: Path, tmp_path: Path):
    """t = exp(−σ r), r the distance along each pixel's ray to the run's rendered depth; I = J t + A (1 − t);
    the poses and points are the capture's."""
    import pycolmap

    scene = _laid(capture, tmp_path / "fog", preset="fog", density=0.1, airlight=(0.8, 0.8, 0.85))
    rec = pycolmap.Reconstruction(str(scene / "sparse" / "0"))
    source = pycolmap.Reconstruction(str(capture / "calibrate" / "sparse"))
    assert rec.num_reg_images() == source.num_reg_images() and rec.num_points3D() > 100
    for image in rec.images.values():
        stem = Path(image.name).stem
        depth = np.load(scene / "gt" / "depth" / f"{stem}.npy")
        trans = np.load(scene / "gt" / "transmission" / f"{stem}.npy")
        camera = rec.cameras[image.camera_id]
        fx, fy, cx, cy = camera.params
        cols, rows = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
        ranges = depth * np.sqrt(1 + ((cols - cx) / fx) ** 2 + ((rows - cy) / fy) ** 2)
        seen = np.isfinite(depth)
        assert seen.mean() > 0.5
        assert np.allclose(trans[seen][:, 1], np.exp(-0.1 * ranges[seen]), rtol=1e-5)
        clean = read_rgb(scene / "gt" / "clean" / f"{stem}.png")
        predicted = clean * trans + np.array([0.8, 0.8, 0.85]) * (1 - trans)
        assert np.abs(read_rgb(scene / "images" / f"{stem}.png") - predicted).max() <= 1.01 / 255
    medium = json.loads((scene / "gt" / "medium.json").read_text())
    assert medium["sigma"] == [0.1, 0.1, 0.1] and medium["airlight"] == [0.8, 0.8, 0.85]


def test_the_median_transmission_sets_the_extinction_and_water_is_seathru(capture: Path, tmp_path: Path):
    scene = _laid(capture, tmp_path / "water", preset="underwater", transmission=0.4,
                  beta_d=(0.3, 0.12, 0.08), beta_b=(0.25, 0.11, 0.07), veil=(0.05, 0.35, 0.45))
    medium = json.loads((scene / "gt" / "medium.json").read_text())
    assert medium["median_transmission"] == pytest.approx(0.4, abs=0.01)
    ratio = np.asarray(medium["sigma"]) / np.array([0.3, 0.12, 0.08])
    assert np.allclose(ratio, ratio[0]) and np.allclose(np.asarray(medium["sigma_back"]) / [0.25, 0.11, 0.07], ratio[0])
    name = sorted((scene / "images").iterdir())[0].stem
    trans = np.load(scene / "gt" / "transmission" / f"{name}.npy")
    inscatter = np.load(scene / "gt" / "inscatter" / f"{name}.npy")
    depth = np.load(scene / "gt" / "depth" / f"{name}.npy")
    seen = np.isfinite(depth)
    back = 1 - np.exp(np.log(trans[seen]) * (np.asarray(medium["sigma_back"]) / np.asarray(medium["sigma"])))
    assert np.allclose(inscatter[seen], back * np.asarray(medium["airlight"]), atol=1e-5)
    assert medium["airlight"] == [0.05, 0.35, 0.45]


def test_over_errors_are_one_line(capture: Path, tmp_path: Path):
    from scattercli.main import cli

    cases = [(["--over", str(tmp_path / "nowhere")], "no workspace here"),
             (["--over", str(capture), "--run", "missing"], "no train run named 'missing'"),
             (["--over", str(capture), "--size", "64x48"], "--size does not apply with --over"),
             (["--over", str(capture), "--preset", "clear"], "--over lays a medium on clear photos"),
             (["--over", str(capture), "--density", "0.1", "--transmission", "0.3"], "give one"),
             (["--over", str(capture), "--height-scale", "2"], "--height-scale does not apply with --over")]
    for args, fragment in cases:
        result = CliRunner().invoke(cli, ["synth", str(tmp_path / "out"), *args], obj={})
        assert result.exit_code == 2 and fragment in result.output, (args, result.output)
        assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_extinction_for_a_median_transmission():
    from pipelines.synth.over import extinction_for

    ranges = [np.array([[1.0, 2.0], [3.0, np.inf]]), np.array([[2.0, 2.0]])]
    sigma = extinction_for(ranges, 0.5)
    assert sigma == pytest.approx(math.log(2) / 2, rel=1e-9)
    beta = np.array([0.3, 0.1, 0.05])
    scale = extinction_for(ranges, 0.5, tuple(beta))  # the extinctions are scale · β / mean(β)
    assert np.exp(-scale * beta / beta.mean() * 2.0).mean() == pytest.approx(0.5, abs=1e-9)
