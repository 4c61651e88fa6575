"""scatter-recon synth: image formation, exact tracks, determinism, layout, and one-line CLI errors."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from pipelines.common.atomic import sha256_file
from pipelines.synthesize import SynthConfig, build_cameras, run

SMALL = dict(views=5, size=(64, 48), num_points=200)


def read_rgb(path: Path) -> np.ndarray:
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64) / 255.0


def cam_from_world(image) -> np.ndarray:
    """The image's world-to-camera pose as a 3×4 matrix (through the project's one pycolmap adapter)."""
    from pipelines.scene.colmap import cam_from_world as adapter

    return adapter(image)[:3]


def tree_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha256_file(p) for p in sorted(root.rglob("*")) if p.is_file()}


def assert_same_numbers(a: Path, b: Path) -> None:
    """The two text files have the same tokens, numbers equal to a relative 1e-12."""
    import re

    split = re.compile(r"[\s,:\[\]{}\"]+")
    ta, tb = split.split(a.read_text()), split.split(b.read_text())
    assert len(ta) == len(tb), a.name
    for x, y in zip(ta, tb):
        if x == y:
            continue
        try:
            fx, fy = float(x), float(y)
        except ValueError:
            raise AssertionError(f"{a.name}: {x!r} != {y!r}") from None
        assert abs(fx - fy) <= 1e-12 * max(1.0, abs(fx), abs(fy)), f"{a.name}: {x} != {y}"


@pytest.fixture(scope="module")
def fog_no_sun(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "fog"
    return run(SynthConfig(out=out, preset="fog", sun_scatter=0.0, density=0.15, **SMALL))


@pytest.fixture(scope="module")
def fog_sun(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "fog_sun"
    return run(SynthConfig(out=out, preset="fog", phase="sggx", **SMALL))


def check_koschmieder(scene: Path, tol: float) -> None:
    medium = json.loads((scene / "gt" / "medium.json").read_text())
    airlight = np.asarray(medium["airlight"])
    for image in sorted((scene / "images").glob("*.png")):
        observed = read_rgb(image)
        clean = read_rgb(scene / "gt" / "clean" / image.name)
        t = np.load(scene / "gt" / "transmission" / f"{image.stem}.npy").astype(np.float64)
        predicted = clean * t + airlight * (1 - t)
        assert np.abs(observed - predicted).max() <= tol, image.name


# ---------------------------------------------------------------- image formation

def test_layout(fog_no_sun: Path):
    names = [f"{i:04d}" for i in range(5)]
    assert sorted(p.stem for p in (fog_no_sun / "images").glob("*.png")) == names
    assert sorted(p.stem for p in (fog_no_sun / "gt" / "clean").glob("*.png")) == names
    depth = np.load(fog_no_sun / "gt" / "depth" / "0000.npy")
    trans = np.load(fog_no_sun / "gt" / "transmission" / "0000.npy")
    assert depth.dtype == np.float32 and depth.shape == (48, 64)
    assert trans.dtype == np.float32 and trans.shape == (48, 64, 3)
    assert np.isinf(depth).any() and np.isfinite(depth).any()  # sky above the scene, surfaces below
    assert ((trans > 0) & (trans <= 1)).all()
    medium = json.loads((fog_no_sun / "gt" / "medium.json").read_text())
    assert medium["preset"] == "fog" and medium["density"] == 0.15 and medium["sun_scatter"] == 0.0
    assert {"height_scale", "airlight", "phase", "hg_g", "sggx", "march_steps", "far"} <= medium.keys()
    meta = json.loads((fog_no_sun / "metadata.json").read_text())
    assert meta["config"]["density"] == 0.15 and meta["seeds"] == {"seed": 0, "noise_seed": 0}
    assert meta["scene_radius"] > 0 and meta["test_images"] == ["0000.png"]
    assert str(fog_no_sun) not in (fog_no_sun / "metadata.json").read_text()  # no absolute paths


def test_fog_without_sun_is_koschmieder(fog_no_sun: Path):
    # 8-bit rounding of I and of J: at most 0.5/255 each.
    check_koschmieder(fog_no_sun, tol=1.01 / 255)


def test_underwater_with_equal_coefficients_is_koschmieder(tmp_path: Path):
    beta = (0.3, 0.12, 0.08)
    scene = run(SynthConfig(out=tmp_path / "uw", preset="underwater", beta_d=beta, beta_b=beta, sun_scatter=0.0,
                            views=2, size=(48, 36), num_points=0))
    check_koschmieder(scene, tol=1.01 / 255)
    depth = np.load(scene / "gt" / "depth" / "0000.npy")
    t = np.load(scene / "gt" / "transmission" / "0000.npy")
    assert (t[np.isinf(depth)] == 0).all()  # background rays: I = B
    assert (t[..., 0] <= t[..., 2]).all()    # red is attenuated fastest


def test_clear_is_clean(tmp_path: Path):
    scene = run(SynthConfig(out=tmp_path / "clear", preset="clear", views=2, size=(48, 36), num_points=0))
    for image in (scene / "images").glob("*.png"):
        assert (image.read_bytes() == (scene / "gt" / "clean" / image.name).read_bytes())
    assert (np.load(scene / "gt" / "transmission" / "0001.npy") == 1).all()


def test_noise_residual_matches_std(tmp_path: Path):
    std = 0.03
    scene = run(SynthConfig(out=tmp_path / "noisy", preset="fog", sun_scatter=0.0, noise_std=std, views=2,
                            size=(64, 48), num_points=0))
    medium = json.loads((scene / "gt" / "medium.json").read_text())
    observed = read_rgb(scene / "images" / "0001.png")
    clean = read_rgb(scene / "gt" / "clean" / "0001.png")
    t = np.load(scene / "gt" / "transmission" / "0001.npy")
    residual = observed - (clean * t + np.asarray(medium["airlight"]) * (1 - t))
    assert abs(residual.std() - std) < 0.2 * std and abs(residual.mean()) < 0.1 * std


def test_sun_in_scattering_adds_light(fog_no_sun: Path, fog_sun: Path):
    # Same geometry and clean radiance; the sun term can only add radiance (SGGX phase).
    clean_a = read_rgb(fog_no_sun / "gt" / "clean" / "0002.png")
    clean_b = read_rgb(fog_sun / "gt" / "clean" / "0002.png")
    assert np.array_equal(clean_a, clean_b)
    medium = json.loads((fog_sun / "gt" / "medium.json").read_text())
    t = np.load(fog_sun / "gt" / "transmission" / "0002.npy")
    koschmieder = clean_b * t + np.asarray(medium["airlight"]) * (1 - t)
    excess = read_rgb(fog_sun / "images" / "0002.png") - koschmieder
    assert excess.min() >= -1.01 / 255 and excess.mean() > 1 / 255


def test_phase_functions_are_normalised():
    from pipelines.synth.media import henyey_greenstein, sggx_matrix, sggx_specular

    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(400_000, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    light = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    # Monte Carlo ∫ f dω over the sphere = 4π · mean(f) = 1.
    assert 4 * math.pi * henyey_greenstein(dirs @ light, 0.6).mean() == pytest.approx(1.0, abs=0.02)
    iso = sggx_specular(light, dirs[:10], np.eye(3))
    np.testing.assert_allclose(iso, 1 / (4 * math.pi))
    S = sggx_matrix((1.0, 0.6, 0.2, 0.1, 0.0, 0.05))
    assert 4 * math.pi * sggx_specular(light, dirs, S).mean() == pytest.approx(1.0, abs=0.03)


def test_output_independent_of_chunking():
    from pipelines.synth.render import render_view
    from pipelines.synth.scene import default_scene
    from pipelines.synthesize import build_lighting, build_medium, validate

    cfg = SynthConfig(out=Path("unused"), preset="fog", views=2, size=(40, 30))
    medium = build_medium("fog", validate(cfg))
    cam = build_cameras(cfg)[1]
    a = render_view(default_scene(), build_lighting(cfg), cam, medium, chunk=32768)
    b = render_view(default_scene(), build_lighting(cfg), cam, medium, chunk=97)
    for field in ("observed", "clean", "depth", "transmittance"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field


# ---------------------------------------------------------------- COLMAP model and tracks

def test_pycolmap_reads_model_with_true_poses(fog_no_sun: Path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(fog_no_sun / "sparse" / "0"))
    assert rec.num_images() == 5
    assert rec.num_points3D() == json.loads((fog_no_sun / "metadata.json").read_text())["num_points"] > 100
    cameras = build_cameras(SynthConfig(out=fog_no_sun, **SMALL))
    by_name = {img.name: img for img in rec.images.values()}
    for cam in cameras:
        pose = cam_from_world(by_name[cam.name])
        np.testing.assert_allclose(pose[:, :3], cam.R, atol=1e-12)
        np.testing.assert_allclose(pose[:, 3], cam.t, atol=1e-12)
    (camera,) = rec.cameras.values()
    assert camera.model.name == "PINHOLE" and (camera.width, camera.height) == (64, 48)
    np.testing.assert_allclose(camera.params, [cameras[0].fx, cameras[0].fy, 32, 24])


def test_every_track_element_reprojects_and_matches_depth(fog_no_sun: Path):
    import pycolmap

    rec = pycolmap.Reconstruction(str(fog_no_sun / "sparse" / "0"))
    cameras = {c.name: c for c in build_cameras(SynthConfig(out=fog_no_sun, **SMALL))}
    depths = {c: np.load(fog_no_sun / "gt" / "depth" / f"{Path(c).stem}.npy") for c in cameras}
    n_elements = 0
    for point in rec.points3D.values():
        assert point.track.length() >= 2
        for element in point.track.elements:
            image = rec.images[element.image_id]
            recorded = np.asarray(image.points2D[element.point2D_idx].xy)
            cam = cameras[image.name]
            uv, z = cam.project(np.asarray(point.xyz)[None])
            assert np.linalg.norm(uv[0] - recorded) < 0.5
            col, row = int(recorded[0]), int(recorded[1])
            assert abs(depths[image.name][row, col] - z[0]) <= 0.01 * z[0]
            n_elements += 1
    assert n_elements > 2 * rec.num_points3D()


def test_tracks_list_every_view_that_sees_the_point(fog_no_sun: Path):
    from pipelines.synth.colmap_text import observe
    from pipelines.synth.scene import default_scene

    import pycolmap

    rec = pycolmap.Reconstruction(str(fog_no_sun / "sparse" / "0"))
    ids = sorted(rec.points3D)[:50]
    xyz = np.stack([np.asarray(rec.points3D[i].xyz) for i in ids])
    cameras = build_cameras(SynthConfig(out=fog_no_sun, **SMALL))
    for image_id, cam in enumerate(cameras, start=1):
        depth = np.load(fog_no_sun / "gt" / "depth" / f"{Path(cam.name).stem}.npy")
        visible, _ = observe(default_scene(), cam, depth, xyz)
        listed = [any(e.image_id == image_id for e in rec.points3D[i].track.elements) for i in ids]
        assert list(visible) == listed


# ---------------------------------------------------------------- determinism

def test_same_arguments_give_identical_files(tmp_path: Path, fog_no_sun: Path):
    again = run(SynthConfig(out=tmp_path / "again", preset="fog", sun_scatter=0.0, density=0.15, **SMALL))
    assert tree_hashes(again) == tree_hashes(fog_no_sun)


def test_noise_seed_changes_noise_only(tmp_path: Path):
    base = SynthConfig(out=tmp_path / "a", preset="underwater", noise_std=0.02, noise_seed=1, views=3,
                       size=(48, 36), num_points=50)
    a = tree_hashes(run(base))
    b = tree_hashes(run(replace(base, out=tmp_path / "b", noise_seed=2)))
    c = tree_hashes(run(replace(base, out=tmp_path / "c")))
    assert a == c
    differ = {k for k in a if a[k] != b[k]}
    # the points' colours are the photos' (as real SfM's are): they take the noise, the points do not move
    assert differ == {f"images/{i:04d}.png" for i in range(3)} | {"metadata.json", "sparse/0/points3D.txt"}

    def points(scene: str) -> tuple[list, list]:
        rows = [line.split() for line in (tmp_path / scene / "sparse" / "0" / "points3D.txt").read_text().splitlines()
                if not line.startswith("#")]
        return [r[:4] + r[7:] for r in rows], [r[4:7] for r in rows]

    (geometry_a, colours_a), (geometry_b, colours_b) = points("a"), points("b")
    assert geometry_a == geometry_b and colours_a != colours_b
    meta_a = json.loads((tmp_path / "a" / "metadata.json").read_text())
    meta_b = json.loads((tmp_path / "b" / "metadata.json").read_text())
    meta_a["config"].pop("noise_seed"), meta_b["config"].pop("noise_seed")
    meta_a.pop("seeds"), meta_b.pop("seeds")
    assert meta_a == meta_b


def test_scene_seed_changes_the_sampled_points_only(tmp_path: Path):
    base = SynthConfig(out=tmp_path / "a", preset="fog", views=3, size=(48, 36), num_points=50, seed=1)
    a = tree_hashes(run(base))
    b = tree_hashes(run(replace(base, out=tmp_path / "b", seed=2)))
    assert {k for k in a if a[k] != b[k]} == {"sparse/0/images.txt", "sparse/0/points3D.txt", "metadata.json"}


def test_gt_test_writes_depth_and_transmission_for_test_views_only(tmp_path: Path):
    scene = run(SynthConfig(out=tmp_path / "t", preset="fog", gt="test", views=10, size=(32, 24), num_points=20))
    assert sorted(p.name for p in (scene / "gt" / "depth").iterdir()) == ["0000.npy", "0008.npy"]
    assert sorted(p.name for p in (scene / "gt" / "transmission").iterdir()) == ["0000.npy", "0008.npy"]
    assert len(list((scene / "gt" / "clean").iterdir())) == 10


def test_interrupted_run_leaves_nothing(tmp_path: Path, monkeypatch):
    import pipelines.synth.render as render

    calls = {"n": 0}
    original = render.render_view

    def failing(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(*args, **kwargs)

    monkeypatch.setattr(render, "render_view", failing)
    with pytest.raises(KeyboardInterrupt):
        run(SynthConfig(out=tmp_path / "x", views=3, size=(32, 24), num_points=0))
    assert list(tmp_path.iterdir()) == []


def test_overwrite_replaces(tmp_path: Path):
    out = tmp_path / "o"
    out.mkdir()
    (out / "old.txt").write_text("old")
    run(SynthConfig(out=out, views=1, size=(16, 12), num_points=0, overwrite=True))
    assert not (out / "old.txt").exists() and (out / "images" / "0000.png").exists()


# ---------------------------------------------------------------- command line

def invoke(*args: str):
    from scattercli.main import cli

    return CliRunner().invoke(cli, ["synth", *args], obj={})


def test_cli_writes_scene_and_prints_out(tmp_path: Path):
    out = tmp_path / "cli"
    result = invoke(str(out), "--preset", "underwater", "--views", "2", "--size", "32x24", "--num-points", "10",
                    "--beta-d", "0.3,0.1,0.1", "--noise-std", "0.01")
    assert result.exit_code == 0, result.output
    assert str(out) in result.output
    assert json.loads((out / "gt" / "medium.json").read_text())["beta_d"] == [0.3, 0.1, 0.1]


def test_cli_help_has_example():
    result = invoke("--help")
    assert result.exit_code == 0 and "Example:" in result.output and "scatter-recon synth" in result.output


@pytest.mark.parametrize(
    "args, fragment",
    [
        (["--density", "-0.1"], "--density must be ≥ 0"),
        (["--views", "0"], "--views must be at least 1"),
        (["--preset", "smoke"], "unknown preset 'smoke'"),
        (["--size", "64by48"], "--size must look like WxH"),
        (["--airlight", "1,2"], "--airlight takes 3 comma-separated numbers"),
        (["--preset", "fog", "--beta-d", "0.1,0.1,0.1"], "--beta-d applies to --preset underwater"),
        (["--phase", "mie"], "unknown --phase 'mie'"),
        (["--sggx", "1,1,-1,0,0,0"], "--sggx must be symmetric positive definite"),
        (["--gt", "some"], "unknown --gt 'some'"),
    ],
)
def test_cli_bad_options_give_one_line_errors(tmp_path: Path, args, fragment):
    out = tmp_path / "never"
    result = invoke(str(out), *args)
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and fragment in lines[0], result.output
    assert not out.exists()


def test_cli_unwritable_out_is_one_line(tmp_path: Path):
    blocker = tmp_path / "file.txt"
    blocker.write_text("x")
    result = invoke(str(blocker / "scene"), "--views", "1")
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(blocker / "scene") in lines[0] and "not a folder" in lines[0]


def test_cli_read_only_parent_is_one_line(tmp_path: Path):
    import os

    if os.geteuid() == 0:
        pytest.skip("root ignores folder permissions")
    parent = tmp_path / "ro"
    parent.mkdir()
    parent.chmod(0o500)
    try:
        result = invoke(str(parent / "scene"), "--views", "1")
    finally:
        parent.chmod(0o700)
    assert result.exit_code == 2 and len(result.output.strip().splitlines()) == 1
    assert "cannot write here" in result.output


def test_cli_refuses_non_empty_out(tmp_path: Path):
    out = tmp_path / "full"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = invoke(str(out), "--views", "1", "--size", "16x12")
    assert result.exit_code == 2
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and str(out) in lines[0] and "--overwrite" in lines[0]
    assert (out / "keep.txt").read_text() == "mine"


# ---------------------------------------------------------------- sample_data

SAMPLE_DATA = Path(__file__).resolve().parents[1] / "sample_data"


def readme_commands() -> list[list[str]]:
    lines = (SAMPLE_DATA / "README.md").read_text().splitlines()
    return [line.split()[1:] for line in lines if line.strip().startswith("scatter-recon synth sample_data/")]


@pytest.mark.parametrize("name", ["fog", "underwater"])
def test_sample_data_is_what_the_readme_commands_make(tmp_path: Path, name: str, monkeypatch):
    from pipelines.synthesize import _versions

    scene = SAMPLE_DATA / name
    if not (scene / "metadata.json").exists():
        pytest.skip(f"{scene} not present")
    meta = json.loads((scene / "metadata.json").read_text())
    if meta["versions"] != _versions():
        pytest.skip("made with other library versions; byte equality is not expected")
    (args,) = [a for a in readme_commands() if a[1] == f"sample_data/{name}"]
    monkeypatch.chdir(tmp_path)
    from scattercli.main import cli

    result = CliRunner().invoke(cli, ["-q", *args], obj={})
    assert result.exit_code == 0, result.output
    made, shipped = tree_hashes(tmp_path / "sample_data" / name), tree_hashes(scene)
    assert sorted(made) == sorted(shipped)
    # Pixels and arrays byte for byte. The text of the COLMAP model and metadata.json holds float64 math
    # printed to 17 digits, whose last bit differs between CPUs (the shipped files were made on an Intel
    # Xeon; an AMD EPYC prints e.g. 0.4838097293908784 for 0.4838097293908783): same words, same numbers
    # to 1e-12.
    for rel in made:
        if rel.endswith((".txt", ".json")):
            assert_same_numbers(tmp_path / "sample_data" / name / rel, scene / rel)
        else:
            assert made[rel] == shipped[rel], rel
    assert len(meta["test_images"]) >= 3 and set(meta["gt_depth_transmission_images"]) == set(meta["test_images"])


# ---------------------------------------------------------------- the generalisation sweep's settings

TINY = dict(views=2, size=(48, 36), num_points=0)


def _mean_transmission(scene: Path) -> float:
    return float(np.mean([np.load(p) for p in sorted((scene / "gt" / "transmission").glob("*.npy"))]))


def test_denser_and_homogeneous_fog_lower_the_transmission(tmp_path: Path):
    light = run(SynthConfig(out=tmp_path / "light", preset="fog", density=0.03, **TINY))
    dense = run(SynthConfig(out=tmp_path / "dense", preset="fog", density=0.2, **TINY))
    flat = run(SynthConfig(out=tmp_path / "flat", preset="fog", density=0.2, height_scale=1e6, **TINY))
    t_light, t_dense, t_flat = map(_mean_transmission, (light, dense, flat))
    assert t_light > t_dense > t_flat  # thicker fog, and no thinning with height, hide more
    assert t_light > 0.5 and t_flat < 0.4


def test_a_sky_without_radiance_is_black_in_the_clean_image(tmp_path: Path):
    scene = run(SynthConfig(out=tmp_path / "dark", preset="fog", sky=(0.0, 0.0, 0.0), **TINY))
    depth = np.load(scene / "gt" / "depth" / "0000.npy")
    clean = read_rgb(scene / "gt" / "clean" / "0000.png")
    observed = read_rgb(scene / "images" / "0000.png")
    assert np.isinf(depth).sum() > 50  # the view has sky
    assert clean[np.isinf(depth)].max() == 0 and observed[np.isinf(depth)].min() > 0.2  # the fog still glows


def test_a_larger_ground_reaches_farther(tmp_path: Path):
    small = run(SynthConfig(out=tmp_path / "small", preset="fog", ground_half=7.0, **TINY))
    large = run(SynthConfig(out=tmp_path / "large", preset="fog", ground_half=20.0, **TINY))
    d_small, d_large = (np.load(s / "gt" / "depth" / "0000.npy") for s in (small, large))
    assert np.isinf(d_large).sum() < np.isinf(d_small).sum()
    assert np.nanmax(np.where(np.isfinite(d_large), d_large, np.nan)) > \
        1.5 * np.nanmax(np.where(np.isfinite(d_small), d_small, np.nan))


def test_the_saved_inscatter_makes_the_oracle_exact(tmp_path: Path):
    """I = J t + S: the view's own float numbers invert exactly; the 8-bit photo inverts to within its
    quantisation divided by t."""
    from pipelines.metrics.groundtruth import oracle_clean
    from pipelines.synth.render import render_view
    from pipelines.synthesize import build_cameras, build_lighting, build_medium, validate
    from pipelines.synth.scene import default_scene

    cfg = SynthConfig(out=tmp_path / "o", preset="fog", density=0.12, inscatter=True, **TINY)
    view = render_view(default_scene(), build_lighting(cfg), build_cameras(cfg)[0],
                       build_medium("fog", validate(cfg)))
    inverted = (view.observed - view.inscatter) / view.transmittance
    seen = view.transmittance > 0.05  # float32 rounding of I and S, divided by t
    assert seen.mean() > 0.5 and np.abs(inverted - view.clean)[seen].max() < 1e-4
    scene = run(cfg)
    depth = np.load(scene / "gt" / "depth" / "0000.npy")
    t = np.load(scene / "gt" / "transmission" / "0000.npy")
    oracle = oracle_clean(read_rgb(scene / "images" / "0000.png"), t,
                          np.load(scene / "gt" / "inscatter" / "0000.npy"))
    surfaces = np.isfinite(depth)
    error = np.abs(oracle - read_rgb(scene / "gt" / "clean" / "0000.png"))[surfaces]
    assert (error <= (0.5 / 255) / t[surfaces] + 0.5 / 255 + 1e-6).all()
    # and without --inscatter nothing more is written (the sample scenes stay as they are)
    plain = run(replace(cfg, out=tmp_path / "plain", inscatter=False))
    assert not (plain / "gt" / "inscatter").exists()


def test_effective_airlight_is_the_ambient_one_without_a_sun_and_brighter_with_one(tmp_path: Path):
    """A_eff, the least-squares A of S = A (1 − t), is gt/medium.json's A where the in-scatter is ambient only
    (from the saved S, and from the 8-bit photo minus J t), and brighter in every channel with a sun."""
    from pipelines.metrics.groundtruth import effective_airlight, read_gt_array, read_gt_kind

    found = {}
    for sun in (0.0, 3.0):
        scene = run(SynthConfig(out=tmp_path / f"sun{sun}", preset="fog", density=0.12, sun_scatter=sun,
                                inscatter=True, **TINY))
        gt = scene / "gt"
        assert read_gt_kind(gt) == "fog"
        names = sorted(p.name for p in (scene / "images").glob("*.png"))
        found[sun] = effective_airlight([(read_gt_array(gt, "inscatter", n), read_gt_array(gt, "transmission", n))
                                         for n in names])
        if sun == 0.0:
            from_photos = effective_airlight([
                (read_rgb(scene / "images" / n) - read_rgb(gt / "clean" / n) * read_gt_array(gt, "transmission", n),
                 read_gt_array(gt, "transmission", n)) for n in names])
            assert from_photos == pytest.approx(found[sun], abs=0.01)
    airlight = np.asarray(json.loads((tmp_path / "sun0.0" / "gt" / "medium.json").read_text())["airlight"])
    assert found[0.0] == pytest.approx(airlight, abs=1e-3)
    assert np.all(found[3.0] > airlight + 0.01), (found[3.0], airlight)
    assert effective_airlight([(np.zeros((4, 4, 3)), np.ones((4, 4, 3)))]) is None  # no medium: no veil to fit


def test_exposure_jitter_scales_each_photo_by_its_recorded_gain_and_leaves_the_truth(tmp_path: Path):
    plain = run(SynthConfig(out=tmp_path / "plain", preset="fog", **TINY))
    jittered = run(SynthConfig(out=tmp_path / "jit", preset="fog", exposure_jitter=0.2, **TINY))
    record = json.loads((jittered / "gt" / "exposure.json").read_text())
    gains = record["gains"]
    assert sorted(gains) == ["0000.png", "0001.png"] and all(len(g) == 3 for g in gains.values())
    assert len({g for view in gains.values() for g in view}) == 6  # one draw per view and channel
    assert all(0.3 < g < 3.0 for view in gains.values() for g in view)
    assert not (plain / "gt" / "exposure.json").exists()
    for name, gain in gains.items():
        # The truth is untouched: clean radiance and depth are the same bytes.
        assert (plain / "gt" / "clean" / name).read_bytes() == (jittered / "gt" / "clean" / name).read_bytes()
        # The photo is the gain times the unjittered radiance: 8-bit on both sides, so within about one
        # level where neither side clips.
        a, b = read_rgb(plain / "images" / name) * 255.0, read_rgb(jittered / "images" / name) * 255.0
        expected = a * np.asarray(gain)
        unclipped = (expected < 253) & (b < 254) & (a > 1) & (b > 1)
        assert unclipped.mean() > 0.5 and np.abs(b - expected)[unclipped].max() < 2.0
    # Recorded where used, and only there: scenes without jitter keep their metadata as it was.
    assert json.loads((jittered / "metadata.json").read_text())["config"]["exposure_jitter"] == 0.2
    assert "exposure_jitter" not in json.loads((plain / "metadata.json").read_text())["config"]
