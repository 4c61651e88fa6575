"""A video in (issue 42): frames chosen by overlap and sharpness, --frames and --every, the report's record,
SfM on the chosen frames, and broken videos."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from scattercli.main import cli
from tests.conftest import assert_clean_failure, make_synthetic

SLOW, FAST = 60, 40  # frames of the slow straight run (2 px a frame) and of the turn (12 px a frame)
BLURRED = (20, 21, 75, 76, 77)
FPS = 10.0


def invoke(*args):
    return CliRunner().invoke(cli, [str(a) for a in args], catch_exceptions=False)


def _texture(width: int, height: int, seed: int = 0) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    base = cv2.resize(rng.random((height // 4, width // 4)).astype(np.float32), (width, height),
                      interpolation=cv2.INTER_CUBIC)
    image = (np.clip(base, 0, 1) * 255).astype(np.uint8)
    for _ in range(width // 5):
        centre = (int(rng.integers(0, width)), int(rng.integers(0, height)))
        cv2.circle(image, centre, int(rng.integers(2, 8)), int(rng.integers(0, 255)), -1)
    return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)


@pytest.fixture(scope="module")
def pan(tmp_path_factory) -> Path:
    """A 160×120 window sliding over a texture: slowly, then fast (a turn), with five frames blurred."""
    import cv2

    texture = _texture(2000, 240)
    path = tmp_path_factory.mktemp("video") / "pan.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (160, 120))
    x = 0
    for i in range(SLOW + FAST):
        frame = texture[60:180, x:x + 160].copy()
        if i in BLURRED:
            frame = cv2.GaussianBlur(frame, (0, 0), 3)
        writer.write(frame)
        x += 2 if i < SLOW else 12
    writer.release()
    return path


def _choose(pan: Path, tmp_path: Path, **kw):
    from pipelines.scene import video_frames

    out = tmp_path / "frames"
    out.mkdir(parents=True)
    return video_frames.extract(pan, out, video_frames.SelectOptions(**kw)), out


def test_sharpness_is_judged_against_the_neighbouring_frames_not_a_fixed_number():
    from pipelines.scene.video_frames import blurred_frames

    murky = np.full(40, 5.0)  # a dull video: every frame's sharpness is low, and none is blurred
    murky[[10, 30]] = 1.0
    assert np.flatnonzero(blurred_frames(murky, 15, 0.6)).tolist() == [10, 30]
    assert np.flatnonzero(blurred_frames(murky * 1000, 15, 0.6)).tolist() == [10, 30]


def test_a_turn_gets_more_frames_than_a_slow_run_and_blurred_frames_are_never_kept(pan, tmp_path):
    selection, out = _choose(pan, tmp_path)
    indices = [k.index for k in selection.kept]
    assert selection.decoded == SLOW + FAST and selection.blurred == len(BLURRED)
    assert not set(indices) & set(BLURRED)
    slow = sum(i < SLOW for i in indices) / SLOW
    fast = sum(i >= SLOW for i in indices) / FAST
    assert fast > 3 * slow, (slow, fast, indices)
    # at 12 px a frame, a fifth of the 160 px width is gone within 3 frames: no kept gap is much longer
    fast_gaps = np.diff([i for i in indices if i >= SLOW])
    assert fast_gaps.max() <= 5, fast_gaps
    reasons = [k.reason for k in selection.kept]
    assert reasons[0] == "first" and set(reasons[1:-1]) == {"overlap"} and reasons[-1] in ("overlap", "last")
    assert indices[-1] == SLOW + FAST - 1  # the sequence ends where the video does
    assert all(k.overlap < selection.threshold for k in selection.kept if k.reason == "overlap")
    assert sorted(p.name for p in out.glob("*.png")) == [f"frame_{i:06d}.png" for i in indices]


def test_the_written_frames_are_the_videos_frames_at_their_index(pan, tmp_path):
    import cv2

    from pipelines.scene.video_frames import stream

    selection, out = _choose(pan, tmp_path)
    wanted = {k.index for k in selection.kept}
    for index, frame in enumerate(stream(pan)):
        if index in wanted:
            written = cv2.imread(str(out / f"frame_{index:06d}.png"))
            assert np.array_equal(written, frame), index


def test_frames_asks_for_a_count_and_gets_it(pan, tmp_path):
    for target in (6, 20):
        selection, _ = _choose(pan, tmp_path / str(target), target=target)
        assert abs(len(selection.kept) - target) <= 1, (target, len(selection.kept))
        assert not {k.index for k in selection.kept} & set(BLURRED)


def test_every_keeps_the_sharpest_unblurred_frame_of_each_window(pan, tmp_path):
    from pipelines.scene.video_frames import blurred_frames

    selection, _ = _choose(pan, tmp_path, every_s=2.0)
    windows = [k.index // 20 for k in selection.kept]  # 2 s at 10 fps
    assert windows == list(range(5))
    assert [k.reason for k in selection.kept] == ["first"] + ["spacing"] * 4
    assert not {k.index for k in selection.kept} & set(BLURRED)
    assert [k.time_s for k in selection.kept] == pytest.approx([k.index / FPS for k in selection.kept])


def test_a_broken_video_is_a_one_line_error_naming_it(tmp_path):
    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    assert_clean_failure(invoke("calibrate", empty, "-o", tmp_path / "w1"), "empty.mp4", "empty")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(np.random.default_rng(0).integers(0, 255, 50_000, dtype=np.uint8).tobytes())
    assert_clean_failure(invoke("calibrate", junk, "-o", tmp_path / "w2"), "junk.mp4")
    photos = tmp_path / "photos"
    photos.mkdir()
    assert_clean_failure(invoke("calibrate", photos, "-o", tmp_path / "w3", "--frames", "10"),
                         "photos", "not a video")
    # run hands the video and its frame options to calibrate, and stops there with the same line
    assert_clean_failure(invoke("run", junk, "-o", tmp_path / "w4", "--video-frames", "10"), "junk.mp4")
    assert_clean_failure(invoke("calibrate", junk, "-o", tmp_path / "w5", "--frames", "10", "--every", "1"),
                         "--frames and --every")


def test_calibrate_a_video_registers_its_chosen_frames_and_reports_each_one(tmp_path):
    # A `synth` scene's 48 views along a 100° arc, one video frame each: a smooth walk around the objects.
    import cv2

    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    scene = synth(SynthConfig(out=tmp_path / "scene", preset="clear", views=48, size=(320, 240), num_points=300,
                              gt="test"))
    views = sorted((scene / "images").iterdir())
    video = tmp_path / "dive.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 12.0, (320, 240))
    for path in views:
        writer.write(cv2.imread(str(path)))
    writer.release()
    work = tmp_path / "work"
    result = invoke("calibrate", video, "-o", work, "--frames", 12)
    assert result.exit_code == 0, result.output
    report = json.loads((work / "calibrate" / "report.json").read_text())
    kept = report["video"]["kept"]
    assert abs(len(kept) - 12) <= 1 and report["video"]["frames_decoded"] == 48
    assert kept[0]["reason"] == "first" and {k["reason"] for k in kept[1:]} <= {"overlap", "last"}
    assert [k["time_s"] for k in kept] == pytest.approx([k["index"] / 12.0 for k in kept])
    assert report["registered"] == report["total"] == len(kept)
    names = sorted(p.name for p in (work / "calibrate" / "images").iterdir())
    assert names == [f"frame_{k['index']:06d}.png" for k in kept]
    # the poses are the scene's: each frame's camera centre against the view it came from
    from pipelines.scene import colmap as colmap_io
    from tests.conftest import centre_alignment_error

    true_centres = colmap_io.camera_centers(colmap_io.read_model(scene / "sparse" / "0"))
    truth = {f"frame_{k['index']:06d}.png": true_centres[views[k["index"]].name] for k in kept}
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    found = colmap_io.camera_centers(colmap_io.read_model(work / "calibrate" / "sparse"))
    assert centre_alignment_error(found, truth, radius) < 0.02
    # up to date: the second call decodes nothing and re-runs nothing
    again = invoke("calibrate", video, "-o", work, "--frames", 12)
    assert again.exit_code == 0 and again.output.count("up to date") == 2, again.output
