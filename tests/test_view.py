"""scatter-recon view: the frames it shows, the medium slider, the server's life, and a real browser.

The browser test needs Debian's chromium (``apt-get install chromium``, or ``make browser-deps`` as root)
and is skipped with that reason without it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from .browser import Browser, find_chromium
from .test_render_eval import BACKEND, scene, trained  # noqa: F401  (module fixtures: a trained 3dgs and hybrid)
from .test_train import CLI, _env


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


# ---------------------------------------------------------------- the frames


def test_the_viewers_frame_is_what_render_writes(trained):  # noqa: F811
    """The viewer renders a training camera into exactly the images `render` writes for it, and a browser
    camera placed at that view (pose and vertical field of view) is the same camera."""
    import cv2

    from pipelines.model.frames import display
    from pipelines.render import RenderConfig
    from pipelines.render import run as render
    from pipelines.scene.views import camera_from_pose, camera_from_view, view_pose
    from pipelines.view import Scene, ViewConfig

    out = render(RenderConfig(work=trained, run_name="hybrid", split="train", path="none", medium_resolution=4,
                              backend=BACKEND, force=True))
    scene_ = Scene(ViewConfig(work=trained, run_name="hybrid", backend=BACKEND))
    for view in scene_.train_views[:2]:
        stem = Path(view.name).stem
        frame = scene_.frame(camera_from_view(view))
        for mode in ("rgb", "clean", "medium"):
            written = cv2.imread(str(out / "train" / mode / f"{stem}.png"))[..., ::-1]
            assert np.array_equal(display(frame, mode, 1.0), written), (stem, mode)
        assert np.array_equal(frame["depth"], np.load(out / "train" / "depth" / f"{stem}.npy"))
        assert np.array_equal(frame["transmission"], np.load(out / "train" / "transmission" / f"{stem}.npy"))

        c2w, fov = view_pose(view)
        posed = camera_from_pose(c2w, fov, view.width, view.height)
        exact = camera_from_view(view)
        assert torch.allclose(posed.viewmat, exact.viewmat, atol=1e-5)
        assert torch.allclose(posed.K, exact.K, atol=1e-4)  # the synthetic cameras are centred, square pixels
        # a canvas of the photo's shape gets a still of the photo's size
        still = scene_.camera(c2w, fov, view.width / view.height)
        assert (still.width, still.height) == (view.width, view.height)


def test_the_moving_size_follows_the_measured_cost(trained):  # noqa: F811
    """The moving size shrinks with the measured cost per pixel, to MIN_SIDE pixels at least, and is the
    preview scale for a quick model."""
    from pipelines.scene.views import camera_from_view
    from pipelines.view import MIN_SIDE, Scene, ViewConfig

    scene_ = Scene(ViewConfig(work=trained, run_name="hybrid", backend=BACKEND))
    view = scene_.train_views[0]
    aspect = view.width / view.height
    before = scene_.pixel_s
    scene_.frame(camera_from_view(view), measure=True)
    assert before > 0 and scene_.pixel_s > 0 and scene_.pixel_s != before  # measured on the stills
    scene_.pixel_s = 1.0  # as slow as can be
    small = scene_.camera(np.eye(4), 1.0, aspect, scene_.moving_scale(aspect))
    assert min(small.width, small.height) == MIN_SIDE
    scene_.pixel_s = 1e-12
    assert scene_.moving_scale(aspect) == scene_.preview_scale


def test_the_modes_follow_the_model(trained):  # noqa: F811
    from pipelines.view import Scene, ViewConfig, Viewer

    for run, modes in (("3dgs", ("rgb", "depth")), ("hybrid", ("rgb", "clean", "medium", "depth", "transmission"))):
        viewer = Viewer(Scene(ViewConfig(work=trained, run_name=run, backend=BACKEND)), "127.0.0.1", _free_port(),
                        trained / "view")
        try:
            assert viewer.mode.options == modes and viewer.blend.disabled == (run == "3dgs")
            assert len(viewer.frustums) == len(viewer.scene.train_views) and viewer.points is not None
        finally:
            viewer.stop()


def test_the_medium_slider_runs_from_clean_to_the_photograph():
    """0 gives the clean image, 1 the rgb render bit for bit; between, a one-surface pixel is the image
    formation with the density scaled: Ĵ T^b + A (1 − T^b)."""
    from pipelines.model.frames import blend_medium

    rng = np.random.default_rng(0)
    clean = rng.uniform(0, 1, (4, 5, 3)).astype(np.float32)
    trans = rng.uniform(0.05, 1.0, (4, 5, 3)).astype(np.float32)
    trans[0, 0] = 1.0  # clear air in one pixel
    airlight = np.float32([0.7, 0.75, 0.8])
    medium = airlight * (1 - trans)
    frame = {"clean": clean, "rgb": clean * trans + medium, "medium": medium, "transmission": trans}
    assert np.array_equal(blend_medium(frame, 0.0), clean)
    assert np.array_equal(blend_medium(frame, 1.0), frame["rgb"])
    for b in (0.25, 0.5, 0.9):
        expected = clean * trans**b + airlight * (1 - trans**b)
        assert np.abs(blend_medium(frame, b) - expected).max() < 1e-5
    halfway = blend_medium(frame, 0.5)
    assert np.array_equal(halfway[0, 0], clean[0, 0])  # nothing to take away in clear air
    assert np.abs(halfway - clean).mean() > 0.02 and np.abs(halfway - frame["rgb"]).mean() > 0.02


# ---------------------------------------------------------------- the server


def _start(work: Path, *args: str, quiet: bool = False) -> tuple[subprocess.Popen, str]:
    """``view`` as a process of its own group; (process, address) once it says where it serves (even
    with -q)."""
    proc = subprocess.Popen([*CLI, *(["-q"] if quiet else []), "view", str(work), *args], env=_env(),
                            stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("view:") and " at http://" in line:
            return proc, line.split(" at ")[1].split()[0]
    proc.wait(timeout=30)
    raise AssertionError("view did not start:\n" + "".join(lines))


def _group_gone(pgid: int) -> bool:
    try:
        os.killpg(pgid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.mark.parametrize("signame,quiet", [("SIGINT", False), ("SIGTERM", True)])
def test_the_server_stops_on_a_signal_within_two_seconds_and_leaves_nothing(trained, signame, quiet):  # noqa: F811
    port = _free_port()
    proc, address = _start(trained, "--run", "hybrid", "--port", str(port), "--backend", BACKEND, quiet=quiet)
    assert address == f"http://127.0.0.1:{port}"
    t0 = time.monotonic()
    proc.send_signal(getattr(signal, signame))
    rest = proc.communicate(timeout=30)[0]
    took = time.monotonic() - t0
    assert proc.returncode == 0, rest
    assert took < 2.0, f"{signame}: stopped after {took:.2f} s"
    assert (f"view: stopped ({signame})" in rest) != quiet and "Traceback" not in rest
    assert _group_gone(proc.pid)
    with socket.socket() as probe:  # the port is free again
        probe.bind(("127.0.0.1", port))


def test_a_bad_port_a_taken_port_and_a_missing_run_are_one_line_errors(trained):  # noqa: F811
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = {("--port", "70000"): "error: --port must be between 1 and 65535, got 70000",
                 ("--port", str(port)): f"error: --port {port}: cannot listen on 127.0.0.1:{port}",
                 ("--run", "nope"): "error: "}
        for args, start in cases.items():
            done = subprocess.run([*CLI, "view", str(trained), *args], env=_env(), capture_output=True, text=True,
                                  timeout=120)
            output = (done.stdout + done.stderr).strip().splitlines()
            assert done.returncode != 0 and len(output) == 1 and output[0].startswith(start), (args, output)
            assert "nope" in output[0] or args[0] == "--port"


# ---------------------------------------------------------------- a real browser

PICK_MODE = """
(async () => {
  const label = Array.from(document.querySelectorAll('label')).find(l => l.innerText.trim() === 'Mode');
  if (!label) return 'no Mode control';
  const input = document.getElementById(label.htmlFor);
  input.click();
  await new Promise(r => setTimeout(r, 300));
  const option = Array.from(document.querySelectorAll('[role=option]')).find(o => o.innerText.trim() === '%s');
  if (!option) return 'no option %s';
  option.click();
  await new Promise(r => setTimeout(r, 100));
  return input.value;
})()
"""
CLICK_SAVE = """
(() => {
  const button = Array.from(document.querySelectorAll('button')).find(b => b.innerText.trim() === 'Save view');
  if (!button) return false;
  button.click();
  return true;
})()
"""


def _canvas(shot: np.ndarray) -> np.ndarray:
    """The part of the page that is only the rendered scene: the lower left, away from the GUI panel and the
    notifications."""
    h, w = shot.shape[:2]
    return shot[h // 2: h - 40, 60: w // 2].astype(np.float64)


def _wait_for_picture(browser: Browser, previous: np.ndarray | None, timeout: float = 60.0) -> np.ndarray:
    """The first screenshot whose scene area has a picture (and differs from ``previous``)."""
    t0 = time.monotonic()
    while True:
        shot = browser.screenshot()
        area = _canvas(shot)
        if area.std() > 8 and (previous is None or np.abs(area - _canvas(previous)).mean() > 2):
            time.sleep(0.5)  # let the still replace the preview
            return browser.screenshot()
        assert time.monotonic() - t0 < timeout, "the page never showed a picture"
        time.sleep(0.25)


@pytest.mark.skipif(find_chromium() is None, reason="no chromium (Debian: apt-get install chromium, or "
                                                   "`make browser-deps` as root)")
def test_a_real_browser_shows_the_fog_and_the_clean_scene_and_saves_the_view(trained, tmp_path):  # noqa: F811
    port = _free_port()
    proc, address = _start(trained, "--run", "hybrid", "--port", str(port), "--backend", BACKEND)
    try:
        with Browser(800, 600) as browser:
            browser.open(address)
            rgb = _wait_for_picture(browser, None)
            assert browser.evaluate(PICK_MODE % ("clean", "clean")) == "clean"
            clean = _wait_for_picture(browser, rgb)
            for shot in (rgb, clean):
                assert _canvas(shot).std() > 8  # not blank
            assert np.abs(_canvas(rgb) - _canvas(clean)).mean() > 2  # the medium came off
            import cv2  # keep the two screenshots where a person can look at them

            cv2.imwrite(str(tmp_path / "rgb.png"), rgb[..., ::-1])
            cv2.imwrite(str(tmp_path / "clean.png"), clean[..., ::-1])
            saved_root = trained / "view"
            before = set(saved_root.glob("hybrid-*")) if saved_root.exists() else set()
            assert browser.evaluate(CLICK_SAVE) is True
            t0 = time.monotonic()
            while not (set(saved_root.glob("hybrid-*")) - before if saved_root.exists() else set()):
                assert time.monotonic() - t0 < 30, "Save view wrote nothing"
                time.sleep(0.2)
            # Ctrl-C with the tab still open and its camera moving: the render in flight ends, then the server
            browser.evaluate("window.dispatchEvent(new WheelEvent('wheel', {deltaY: 40}))")
            t0 = time.monotonic()
            proc.send_signal(signal.SIGINT)
            rest = proc.communicate(timeout=30)[0]
            took = time.monotonic() - t0
        assert took < 2.0, f"stopped {took:.2f} s after SIGINT with a tab open"
        saved = sorted(set(saved_root.glob("hybrid-*")) - before)[0]
        names = {p.name for p in saved.iterdir()}
        assert {"rgb.png", "clean.png", "medium.png", "depth.png", "transmission.png", "depth.npy",
                "camera.json"} <= names
        record = json.loads((saved / "camera.json").read_text())
        assert record["run"] == "hybrid" and record["mode"] == "clean" and len(record["camera_to_world"]) == 4
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            rest = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0 and "Traceback" not in rest, rest
    assert _group_gone(proc.pid)
    assert "view: saved the current view" in rest
