"""Render-stage library pieces: orbit / interpolated camera paths, MP4 writing, PNG / depth / .npy files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipelines.io.maps import (
    DEPTH_PNG_SCALE,
    colorize_depth,
    read_depth_png16,
    to_uint8,
    write_depth_png16,
    write_npy,
    write_png,
)
from pipelines.io.video import read_video_info, side_by_side, write_video
from pipelines.scene.colmap import View
from pipelines.scene.paths import interp_path, orbit_path, pose_curve

K = np.array([[50.0, 0.0, 32.0], [0.0, 50.0, 24.0], [0.0, 0.0, 1.0]])


def unit(v):
    return np.asarray(v, dtype=np.float64) / np.linalg.norm(v)


def look_at_view(name: str, center, target, up, roll_deg: float = 0.0) -> View:
    """A camera at ``center`` looking at ``target``, right axis ⊥ ``up`` (then rolled by ``roll_deg``)."""
    center = np.asarray(center, dtype=np.float64)
    z = unit(np.asarray(target) - center)
    x = unit(np.cross(z, up))
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    a = math.radians(roll_deg)
    roll = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    R = roll @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return View(name=name, image_id=len(name), K=K, cam_from_world=T, width=64, height=48)


def rot(v: View) -> np.ndarray:
    return v.cam_from_world[:3, :3]


def angle_between(a, b) -> float:
    return math.degrees(math.acos(np.clip(unit(a) @ unit(b), -1.0, 1.0)))


def rotation_angle(Ra, Rb) -> float:
    return math.acos(np.clip((np.trace(Ra.T @ Rb) - 1.0) / 2.0, -1.0, 1.0))


# ------------------------------------------------------------------------------------------------ orbit

CIRCLE_CENTER = np.array([1.0, 2.0, 0.5])
RADIUS = 3.0
NORMAL = unit([0.3, -0.25, 1.0])  # the tilted plane's normal, also the cameras' world up
E1 = unit(np.cross(NORMAL, [1.0, 0.0, 0.0]))
E2 = np.cross(NORMAL, E1)
TARGET = CIRCLE_CENTER + 0.4 * E1 - 0.3 * E2 + 0.8 * NORMAL  # off the circle's axis on purpose


def circle_point(theta: float) -> np.ndarray:
    return CIRCLE_CENTER + RADIUS * (math.cos(theta) * E1 + math.sin(theta) * E2)


def circle_cameras(degrees) -> list[View]:
    return [look_at_view(f"{i:03d}.png", circle_point(math.radians(d)), TARGET, NORMAL) for i, d in enumerate(degrees)]


INPUT_DEGREES = [10.0, 25.0, 60.0, 75.0, 130.0, 170.0, 200.0, 260.0]  # uneven, ordered e1 → e2


def plane_angle(c: np.ndarray) -> float:
    x = c - CIRCLE_CENTER
    return math.atan2(x @ E2, x @ E1)


def test_orbit_lies_on_the_fitted_circle_and_looks_at_the_target():
    inputs = circle_cameras(INPUT_DEGREES)
    n = 36
    path = orbit_path(inputs, n)
    assert [v.name for v in path] == [f"orbit_{k:05d}" for k in range(n)]
    assert all(v.width == 64 and v.height == 48 and np.array_equal(v.K, K) for v in path)
    centers = np.stack([v.center for v in path])
    offsets = centers - CIRCLE_CENTER
    assert np.abs(np.linalg.norm(offsets, axis=1) - RADIUS).max() < 1e-6 * RADIUS
    assert np.abs(offsets @ NORMAL).max() < 1e-6 * RADIUS
    # Starts at the first input camera, does not repeat it at the end.
    assert np.linalg.norm(centers[0] - inputs[0].center) < 1e-6 * RADIUS
    assert np.linalg.norm(centers[-1] - centers[0]) > 0.1
    for v in path:
        R = rot(v)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
        to_target = TARGET - v.center
        along = to_target @ R[2]
        assert along > 0  # the target is in front
        assert np.linalg.norm(to_target - along * R[2]) < 1e-6
        # No roll: the right axis is horizontal and "up" (−y) leans the same way as the photos' up.
        assert abs(R[0] @ NORMAL) < 1e-9
        expected_up = unit(NORMAL - (NORMAL @ R[2]) * R[2])
        assert angle_between(-R[1], expected_up) < 1.0
    # Evenly spaced, including the step that closes the loop.
    steps = np.linalg.norm(np.diff(np.vstack([centers, centers[:1]]), axis=0), axis=1)
    assert steps.max() - steps.min() < 1e-9
    assert steps.mean() == pytest.approx(2 * RADIUS * math.sin(math.pi / n), rel=1e-9)


def test_orbit_travels_the_way_the_inputs_are_ordered():
    forward = orbit_path(circle_cameras(INPUT_DEGREES), 12)
    step = np.angle(np.exp(1j * (plane_angle(forward[1].center) - plane_angle(forward[0].center))))
    assert step == pytest.approx(2 * math.pi / 12, abs=1e-9)
    backward = orbit_path(circle_cameras(INPUT_DEGREES[::-1]), 12)
    step = np.angle(np.exp(1j * (plane_angle(backward[1].center) - plane_angle(backward[0].center))))
    assert step == pytest.approx(-2 * math.pi / 12, abs=1e-9)


def test_orbit_up_agrees_with_pitched_photos_and_survives_collinear_centres():
    # Cameras on a line, all looking at one point: mean radius, still roll-free about the photos' up.
    up = np.array([0.0, 0.0, 1.0])
    target = np.array([0.0, 5.0, 0.0])
    inputs = [look_at_view(f"{i}.png", [x, 0.0, 1.0], target, up) for i, x in enumerate([-2.0, -1.0, 0.0, 1.0, 2.0])]
    path = orbit_path(inputs, 8)
    centers = np.stack([v.center for v in path])
    assert np.allclose(np.linalg.norm(centers - [0.0, 0.0, 1.0], axis=1), 1.2)  # mean of |x| = 1.2
    for v in path:
        R = rot(v)
        assert abs(R[0] @ up) < 1e-9 and -R[1] @ up > 0
        to_target = target - v.center
        assert np.linalg.norm(to_target - (to_target @ R[2]) * R[2]) < 1e-6


def test_paths_reject_bad_arguments():
    inputs = circle_cameras(INPUT_DEGREES[:3])
    for fn in (orbit_path, interp_path):
        with pytest.raises(ValueError):
            fn(inputs, 0)
        with pytest.raises(ValueError):
            fn([], 5)


# ----------------------------------------------------------------------------------------------- interp


def keyframes(equal_chords: bool) -> list[View]:
    """Five cameras with different positions, directions and rolls."""
    up = np.array([0.0, -0.2, 1.0])
    if equal_chords:  # equal angular steps on a circle: equal chords, so knots are evenly spaced
        centers = [circle_point(math.radians(d)) for d in (0.0, 40.0, 80.0, 120.0, 160.0)]
    else:
        centers = [[0.0, 0.0, 0.0], [1.0, 0.2, 0.1], [1.5, 1.5, 0.3], [3.5, 2.0, 0.0], [4.0, 4.0, 1.0]]
    targets = [[0.0, 5.0, 0.0], [2.0, 6.0, 1.0], [4.0, 4.0, -1.0], [6.0, 2.0, 0.0], [5.0, 8.0, 2.0]]
    rolls = [0.0, 10.0, -15.0, 30.0, 5.0]
    return [look_at_view(f"k{i}.png", c, t, up, r) for i, (c, t, r) in enumerate(zip(centers, targets, rolls))]


def test_interp_passes_through_every_keyframe():
    from scipy.spatial.transform import Rotation, Slerp

    keys = keyframes(equal_chords=False)
    knots, evaluate = pose_curve(keys)
    Rs, cs = evaluate(knots)
    for i, key in enumerate(keys):
        assert np.abs(Rs[i] - rot(key)).max() < 1e-12
        assert np.abs(cs[i] - key.center).max() < 1e-12
    # Midway between two knots: scipy's slerp midpoint of the two keyframe rotations.
    for i in range(len(keys) - 1):
        R_mid, _ = evaluate([(knots[i] + knots[i + 1]) / 2])
        ref = Slerp([0.0, 1.0], Rotation.from_matrix([rot(keys[i]), rot(keys[i + 1])]))(0.5).as_matrix()
        assert np.abs(R_mid[0] - ref).max() < 1e-12

    # Through interp_path itself: equal chords and n = 4·(N−1) + 1 put a frame on every keyframe and a
    # frame exactly midway between each pair.
    keys = keyframes(equal_chords=True)
    path = interp_path(keys, 4 * (len(keys) - 1) + 1)
    assert [v.name for v in path[:2]] == ["interp_00000", "interp_00001"]
    for i, key in enumerate(keys):
        v = path[4 * i]
        assert np.abs(rot(v) - rot(key)).max() < 1e-9
        assert np.abs(v.center - key.center).max() < 1e-9
    for i in range(len(keys) - 1):
        ref = Slerp([0.0, 1.0], Rotation.from_matrix([rot(keys[i]), rot(keys[i + 1])]))(0.5).as_matrix()
        assert np.abs(rot(path[4 * i + 2]) - ref).max() < 1e-9


def test_interp_is_smooth_and_orthonormal():
    keys = keyframes(equal_chords=False)
    n = 200
    path = interp_path(keys, n)
    assert len(path) == n
    assert np.abs(path[0].center - keys[0].center).max() < 1e-12
    assert np.abs(path[-1].center - keys[-1].center).max() < 1e-9
    Rs = np.stack([rot(v) for v in path])
    cs = np.stack([v.center for v in path])
    assert np.abs(Rs @ Rs.transpose(0, 2, 1) - np.eye(3)).max() < 1e-12
    assert np.all(np.linalg.det(Rs) > 0)
    # Frames are evenly spaced in chord length, Δs = L / (n − 1). A spline over chord length moves at about
    # unit speed, so a step above 2·Δs would be a jump (the largest keyframe gap spread over its share of the
    # frames, doubled).
    knots, _ = pose_curve(keys)
    ds = knots[-1] / (n - 1)
    steps = np.linalg.norm(np.diff(cs, axis=0), axis=1)
    assert steps.max() < 2.0 * ds
    # Slerp turns at a constant rate within a segment, so no step turns more than the fastest segment's
    # rate times Δs.
    key_angles = [rotation_angle(rot(a), rot(b)) for a, b in zip(keys[:-1], keys[1:])]
    fastest = max(a / l for a, l in zip(key_angles, np.diff(knots)))
    turns = [rotation_angle(a, b) for a, b in zip(Rs[:-1], Rs[1:])]
    assert max(turns) <= fastest * ds * (1 + 1e-6) + 1e-12


def test_interp_single_view_and_single_frame():
    key = keyframes(equal_chords=False)[1]
    copies = interp_path([key], 4)
    assert len(copies) == 4
    assert all(np.array_equal(v.cam_from_world, key.cam_from_world) for v in copies)
    one = interp_path(keyframes(equal_chords=False), 1)
    assert len(one) == 1 and np.allclose(one[0].cam_from_world, keyframes(equal_chords=False)[0].cam_from_world)


# ------------------------------------------------------------------------------------------------ video


def test_write_video_pads_odd_sizes_and_leaves_no_temp(tmp_path: Path):
    rng = np.random.default_rng(0)

    def frames():  # a generator: frames arrive one at a time
        for _ in range(12):
            yield rng.integers(0, 256, size=(25, 33, 3), dtype=np.uint8)

    out = tmp_path / "movie.mp4"
    out.write_bytes(b"old")  # replaced only once the new video is complete
    assert write_video(out, frames(), fps=10.0) == 12
    count, width, height, fps = read_video_info(out)
    assert (count, width, height) == (12, 34, 26)
    assert fps == pytest.approx(10.0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["movie.mp4"]


def test_write_video_errors_leave_nothing(tmp_path: Path):
    frame = np.zeros((16, 16, 3), dtype=np.uint8)
    with pytest.raises(RuntimeError, match="cannot open a video writer"):
        write_video(tmp_path / "missing" / "movie.mp4", [frame] * 3, fps=5.0)
    with pytest.raises(ValueError):
        write_video(tmp_path / "mixed.mp4", [frame, np.zeros((8, 8, 3), np.uint8)], fps=5.0)
    with pytest.raises(ValueError):
        write_video(tmp_path / "empty.mp4", iter([]), fps=5.0)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("height", [100, 720])
def test_side_by_side_labels_each_panel_corner(height: int):
    width = height * 4 // 3
    left = np.full((height, width, 3), 128, dtype=np.uint8)
    right = np.full((height, width, 3), 200, dtype=np.uint8)
    both = side_by_side(left, right, labels=("rgb", "clean"))
    assert both.dtype == np.uint8 and both.shape == (height, 2 * width, 3)
    for panel, base in ((both[:, :width], left), (both[:, width:], right)):
        changed = np.any(panel != base, axis=2)
        rows, cols = np.nonzero(changed)
        assert rows.size > 0
        # A label in the top-left corner, tall enough to read, and nothing drawn elsewhere.
        assert rows.max() < height // 3 and cols.max() < width // 2
        text_height = rows.max() - rows.min() + 1
        assert text_height >= 9 and text_height <= 0.2 * height
        assert panel[changed].max() >= 200 and panel[changed].min() == 0  # light text on a black box
    with pytest.raises(ValueError):
        side_by_side(left, right[:-1])


# ---------------------------------------------------------------------------------------- png / depth


def read_back(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    return img[:, :, ::-1] if img.ndim == 3 else img


def test_to_uint8_rounds_and_clips():
    values = np.array([0.0, 1.0, 0.5, -0.1, 1.2, np.nan, 10.4 / 255, 10.6 / 255])
    assert to_uint8(values).tolist() == [0, 255, 128, 0, 255, 0, 10, 11]
    assert to_uint8(np.array([3, 250], dtype=np.uint8)).tolist() == [3, 250]


def test_write_png_reads_back_identical(tmp_path: Path):
    rng = np.random.default_rng(1)
    images = {
        "float_rgb": rng.uniform(-0.1, 1.1, size=(9, 11, 3)),
        "uint8_rgb": rng.integers(0, 256, size=(9, 11, 3), dtype=np.uint8),
        "float_gray": rng.uniform(0, 1, size=(9, 11)),
        "uint8_gray1": rng.integers(0, 256, size=(9, 11, 1), dtype=np.uint8),
    }
    for name, image in images.items():
        path = tmp_path / f"{name}.png"
        write_png(path, image)
        expected = to_uint8(image)
        expected = expected[:, :, 0] if expected.ndim == 3 and expected.shape[2] == 1 else expected
        got = read_back(path)
        assert got.dtype == np.uint8 and np.array_equal(got, expected), name
    gray16 = rng.integers(0, 65536, size=(9, 11), dtype=np.uint16)
    write_png(tmp_path / "gray16.png", gray16)
    assert np.array_equal(read_back(tmp_path / "gray16.png"), gray16)
    with pytest.raises(ValueError):
        write_png(tmp_path / "bad.png", np.zeros((4, 4, 2)))
    array = rng.normal(size=(3, 4)).astype(np.float32)
    write_npy(tmp_path / "a.npy", array)
    assert np.array_equal(np.load(tmp_path / "a.npy"), array)
    names = {p.name for p in tmp_path.iterdir()}
    assert names == {f"{n}.png" for n in images} | {"gray16.png", "a.npy"}  # no temporary files left


def test_depth_png16_round_trip_zeros_and_clipping(tmp_path: Path):
    rng = np.random.default_rng(2)
    depth = rng.uniform(0.1, 60.0, size=(20, 30))
    depth[0, :5] = [0.0, -1.0, np.nan, np.inf, 1e-5]  # four invalid, one tiny but valid
    depth[1, :4] = [70.0, 100.0, 65.535, 65.5356]  # the first two and the last clip at 65535
    info = write_depth_png16(tmp_path / "d.png", depth)
    assert info["scale"] == DEPTH_PNG_SCALE and "millimetres" in info["unit"]
    valid = np.isfinite(depth) & (depth > 0)
    assert info["clipped_fraction"] == pytest.approx(3 / valid.sum())
    back = read_depth_png16(tmp_path / "d.png", DEPTH_PNG_SCALE)
    assert back.dtype == np.float32 and back.shape == depth.shape
    assert np.all(back[~valid] == 0)
    assert back[0, 4] == pytest.approx(1 / DEPTH_PNG_SCALE)  # still valid
    unclipped = valid & (depth * DEPTH_PNG_SCALE <= 65535.5)
    assert np.abs(back[unclipped] - depth[unclipped]).max() <= 1 / DEPTH_PNG_SCALE
    assert np.all(back[1, [0, 1, 3]] == np.float32(65.535))
    raw = read_back(tmp_path / "d.png")
    assert raw.dtype == np.uint16 and raw[1, 0] == 65535


def test_colorize_depth_invalid_black_and_range():
    pytest.importorskip("matplotlib")
    rng = np.random.default_rng(3)
    depth = rng.uniform(1.0, 10.0, size=(16, 24))
    depth[:2] = 0.0
    depth[2, :3] = [np.nan, -2.0, np.inf]
    rgb, (lo, hi) = colorize_depth(depth)
    assert rgb.dtype == np.uint8 and rgb.shape == (16, 24, 3)
    invalid = ~(np.isfinite(depth) & (depth > 0))
    assert np.all(rgb[invalid] == 0)
    assert np.all(rgb[~invalid].max(axis=1) > 0)
    good = depth[~invalid]
    assert (lo, hi) == pytest.approx(tuple(np.percentile(good, [2, 98])))
    # Linear, clamped, near at the far end of the map from far: all depths ≤ lo share one colour.
    near = (~invalid) & (depth <= lo)
    far = (~invalid) & (depth >= hi)
    assert len({tuple(c) for c in rgb[near]}) == 1 and len({tuple(c) for c in rgb[far]}) == 1
    assert not np.array_equal(rgb[near][0], rgb[far][0])
    fixed, used = colorize_depth(depth, lo=2.0, hi=5.0, cmap="viridis")
    assert used == (2.0, 5.0) and np.all(fixed[invalid] == 0)
