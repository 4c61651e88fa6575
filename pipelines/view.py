"""Stage `view`: a trained run in the browser (viser), with and without the medium.

The server renders with the project's own renderer (`model.frames.render_frame`, the function `render`
writes its images with), so every model can be looked at: 3dgs, hybrid, full, nerf. Each browser tab gets
a render thread. While its camera moves, it renders at ``preview_scale`` of the still size, or smaller
where the stills' measured cost per pixel says that size would fall under MOVING_FPS; once the camera
has rested for ``SETTLE_S`` it renders the still. A change of mode or of the medium slider only recomposes
the last frame (no new render). The still's long side is that of the training photos unless
``max_size`` says otherwise, and its shape follows the browser's canvas.

The scene shows the training cameras as frustums with their photos (a click moves the view there) and the
SfM points. "Save view" writes every mode of the current view at the still size to
``WORK/view/<run>-NNN/``. Ctrl-C or SIGTERM stops the server, waits for the renders in flight and returns.
"""

from __future__ import annotations

import signal
import socket
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .common.console import always, info
from .common.errors import UserError

SETTLE_S = 0.2  # the camera has stopped when no update came for this long
MOVING_FPS = 8.0  # what a moving frame's size is chosen for (the goal is 5)
MIN_SIDE = 16  # pixels of a moving frame's short side, however slow the model
THUMB_HEIGHT = 96  # pixels of the photos shown in the frustums
JPEG_QUALITY = (75, 90)  # moving, still
STOP_WAIT_S = 0.5  # how long a stop waits for viser to close its connections
BEYOND = 160.0  # the depth sent where a ray hits nothing (viser's depth encoding ends at 167.7 scene units)


@dataclass
class ViewConfig:
    work: Path
    run_name: str | None = None
    host: str = "127.0.0.1"
    port: int = 8080
    backend: str = "auto"
    max_size: int = 0  # long side of the still in pixels; 0: that of the training photos
    preview_scale: float = 0.5  # side of the moving image against the still


def check_address(host: str, port: int) -> None:
    """A one-line error when the server could not listen on ``host``:``port``."""
    if not 1 <= int(port) <= 65535:
        raise UserError(f"--port must be between 1 and 65535, got {port}")
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as exc:
        raise UserError(f"--host {host}: {exc.strerror or exc}") from None
    family, _, _, _, address = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            raise UserError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror or exc})") from None


class Scene:
    """The loaded run and what the viewer needs of it: the model, its cameras, the still size."""

    def __init__(self, cfg: ViewConfig):
        from .model.registry import get_spec
        from .scene.views import camera_from_pose, view_pose
        from .train.config import sh_degree_at, training_device
        from .train.runs import find_run, load_run

        self.run_dir = find_run(Path(cfg.work), cfg.run_name)
        self.name = self.run_dir.name
        self.device = training_device(cfg.backend)
        self.backend = cfg.backend
        self.model, self.dataset, tcfg, self.step = load_run(self.run_dir, self.device, load_images=False)
        self.sh_degree = sh_degree_at(self.step, tcfg.sh_degree_interval, tcfg.max_sh_degree)
        self.has_medium = get_spec(self.model.name).has_medium
        train = self.dataset.split("train")
        self.train_views = [self.dataset.views[i] for i in train]
        self.depth_range = self.dataset.depth_range(train)
        first = self.train_views[0]
        self.max_size = int(cfg.max_size) or max(int(first.width), int(first.height))
        self.preview_scale = float(cfg.preview_scale)
        self.lock = threading.Lock()  # one render at a time: the CPU renderer uses every core
        # seconds per pixel of a frame, measured on every still (a NeRF on the CPU costs ~10^4 times a splat)
        self.pixel_s, self.guessed = 0.0, True
        # a guess at the cost, from a quarter-size render of the first photo's view, until the first still
        quarter = (max(8, round(first.width / 4)), max(8, round(first.height / 4)))
        self.frame(camera_from_pose(*view_pose(first), *quarter, self.device), measure=True)

    def moving_scale(self, aspect: float) -> float:
        """Side scale of a moving frame: ``preview_scale``, or less where the model is too slow for
        MOVING_FPS at that size (a NeRF on the CPU), but never under MIN_SIDE pixels."""
        width, height = still_size(self.max_size, aspect)
        budget = np.sqrt((1.0 / MOVING_FPS) / max(self.pixel_s * width * height, 1e-12))
        floor = MIN_SIDE / max(1, min(width, height))
        return float(min(self.preview_scale, max(budget, floor), 1.0))

    def camera(self, c2w: np.ndarray, fov_y: float, aspect: float, scale: float = 1.0):
        """The rasterizer camera for a browser camera (camera-to-world in OpenCV axes, vertical FOV)."""
        from .scene.views import camera_from_pose

        width, height = still_size(self.max_size, aspect)
        width, height = max(8, round(width * scale)), max(8, round(height * scale))
        return camera_from_pose(c2w, fov_y, width, height, self.device)

    def frame(self, camera, measure: bool = False) -> dict[str, np.ndarray]:
        """Every component of ``camera`` (`render_frame`); with ``measure``, its cost per pixel updates
        the estimate. Only large frames measure: a small one's fixed costs would inflate the estimate,
        which would shrink the moving frames, which would inflate it more."""
        from .model.frames import render_frame

        t0 = time.perf_counter()
        with self.lock:
            frame = render_frame(self.model, camera, self.sh_degree, self.backend)
        if measure:
            spent = (time.perf_counter() - t0) / (camera.width * camera.height)
            # the start-up frame's guess is replaced by the first still, later stills are averaged in
            self.pixel_s = spent if self.guessed else 0.7 * self.pixel_s + 0.3 * spent
            self.guessed = camera.width * camera.height < 0.2 * np.prod(still_size(self.max_size, 4 / 3))
        return frame


def still_size(long_side: int, aspect: float) -> tuple[int, int]:
    """(width, height) of the still: ``long_side`` on the longer axis, the canvas's aspect."""
    aspect = float(aspect) if aspect and np.isfinite(aspect) and aspect > 0 else 4 / 3
    if aspect >= 1:
        return int(long_side), max(1, round(long_side / aspect))
    return max(1, round(long_side * aspect)), int(long_side)


class ClientView(threading.Thread):
    """One browser tab: renders its camera when it changes (small while it moves), recomposes on a mode
    or slider change, and keeps the last full-size frame for "Save view"."""

    def __init__(self, app: "Viewer", client):
        super().__init__(name=f"view-client-{client.client_id}", daemon=False)
        self.app, self.client = app, client
        self.changed = threading.Condition()
        self.version, self.last_move = 0, 0.0
        self.frame, self.frame_still, self.frame_version = None, False, -1
        self.first_image_s: float | None = None
        self.connected = time.monotonic()
        self.closed = threading.Event()  # the tab went away
        client.camera.on_update(lambda _camera: self.moved())

    def moved(self) -> None:
        with self.changed:
            self.version += 1
            self.last_move = time.monotonic()
            self.changed.notify()

    def recompose(self) -> None:
        with self.changed:
            if self.frame is not None:
                self._show(self.frame, self.frame_still)

    def pose(self):
        cam = self.client.camera
        from viser.transforms import SO3

        c2w = np.eye(4)
        c2w[:3, :3] = SO3(np.asarray(cam.wxyz, dtype=np.float64)).as_matrix()
        c2w[:3, 3] = np.asarray(cam.position, dtype=np.float64)
        return c2w, float(cam.fov), float(cam.aspect)

    def run(self) -> None:
        while not (self.app.stopping.is_set() or self.closed.is_set()):
            with self.changed:
                self.changed.wait(0.05)
                version, moving = self.version, time.monotonic() - self.last_move < SETTLE_S
                if version == self.frame_version and (self.frame_still or moving):
                    continue
            still = not moving
            try:
                c2w, fov, aspect = self.pose()
                scene = self.app.scene
                camera = scene.camera(c2w, fov, aspect, 1.0 if still else scene.moving_scale(aspect))
                frame = scene.frame(camera, measure=still)
            except Exception as exc:  # a closed tab mid-render, or a bug: say it once, keep serving others
                if not (self.app.stopping.is_set() or self.closed.is_set()):
                    info(f"view: a render failed ({type(exc).__name__}: {exc})")
                return
            with self.changed:
                self.frame, self.frame_still, self.frame_version = frame, still, version
                self._show(frame, still)

    def _show(self, frame, still: bool) -> None:
        from .model.frames import display

        image = display(frame, self.app.mode.value, float(self.app.blend.value), self.app.scene.depth_range,
                        self.app.scene.dataset.encoding)
        # the depth lets the browser hide the cameras and points behind the rendered surfaces
        depth = np.where(frame["depth"] > 0, frame["depth"], BEYOND).astype(np.float32)
        self.client.scene.set_background_image(image, format="jpeg", jpeg_quality=JPEG_QUALITY[int(still)],
                                               depth=depth)
        if self.first_image_s is None:
            self.first_image_at = time.monotonic()
            self.first_image_s = self.first_image_at - self.connected
            self.app.first_images.append(self.first_image_s)

    def still_frame(self) -> dict[str, np.ndarray]:
        """The current view at the still size (the cached frame when it is one)."""
        with self.changed:
            if self.frame is not None and self.frame_still and self.frame_version == self.version:
                return self.frame
        c2w, fov, aspect = self.pose()
        return self.app.scene.frame(self.app.scene.camera(c2w, fov, aspect))


class Viewer:
    """The viser server, its scene and GUI, and a `ClientView` per tab."""

    def __init__(self, scene: Scene, host: str, port: int, out_dir: Path):
        import viser

        from .model.frames import MEDIUM_MODES, MODES

        self.scene, self.out_dir = scene, out_dir
        self.stopping = threading.Event()
        self.clients: dict[int, ClientView] = {}
        self.first_images: list[float] = []
        self.saved = 0
        self.server = viser.ViserServer(host=host, port=port, label=f"scatter-recon · {scene.name}", verbose=False)
        modes = MODES if scene.has_medium else tuple(m for m in MODES if m not in MEDIUM_MODES)
        gui = self.server.gui
        gui.add_markdown(f"**{scene.name}** ({getattr(scene.model, 'name', '?')}), step {scene.step}")
        self.mode = gui.add_dropdown("Mode", modes, initial_value="rgb")
        self.blend = gui.add_slider("Medium", min=0.0, max=1.0, step=0.01, initial_value=1.0,
                                    disabled=not scene.has_medium,
                                    hint="0: the medium removed; 1: as photographed (rgb mode)")
        self.show_cameras = show_cameras = gui.add_checkbox("Training cameras", initial_value=True)
        self.hidden = -1  # the frustum of the training camera a tab jumped to
        show_points = gui.add_checkbox("SfM points", initial_value=True)
        save = gui.add_button("Save view", hint=f"every mode of this view → {out_dir}")
        self.mode.on_update(lambda _e: self._recompose_all())
        self.blend.on_update(lambda _e: self._recompose_all())
        self.frustums = self._add_cameras()
        self.points = self._add_points()
        show_cameras.on_update(lambda _e: [setattr(f, "visible", show_cameras.value and k != self.hidden)
                                           for k, f in enumerate(self.frustums)])
        show_points.on_update(lambda _e: setattr(self.points, "visible", show_points.value) if self.points else None)
        save.on_click(lambda event: self._save(event.client))
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    # ---- the scene ----
    def _add_cameras(self) -> list:
        from viser.transforms import SO3

        from .io.images import read_image
        from .scene.views import view_pose

        handles = []
        radius = float(self.scene.dataset.scene_radius)
        for view in self.scene.train_views:
            c2w, fov = view_pose(view)
            photo = self.scene.dataset.root / "images" / view.name
            thumb = _thumbnail(read_image(photo)) if photo.is_file() else None
            frustum = self.server.scene.add_camera_frustum(
                f"/cameras/{Path(view.name).stem}", fov=float(fov), aspect=view.width / view.height,
                scale=0.08 * radius, image=thumb, format="jpeg", wxyz=SO3.from_matrix(c2w[:3, :3]).wxyz,
                position=c2w[:3, 3], color=(40, 120, 220), thickness=1.5, thickness_units="screen")
            frustum.on_click(lambda event, c2w=c2w, fov=fov, k=len(handles): self._jump(event.client, c2w, fov, k))
            handles.append(frustum)
        return handles

    def _add_points(self):
        tracks = self.scene.dataset.tracks
        if not tracks:
            return None
        xyz = np.array([t.xyz for t in tracks], dtype=np.float32)
        from .io.encoding import to_uint8

        rgb = to_uint8(np.clip(np.array([t.rgb for t in tracks]), 0, 1), self.scene.dataset.encoding)
        return self.server.scene.add_point_cloud("/sfm_points", points=xyz, colors=rgb,
                                                 point_size=0.006 * float(self.scene.dataset.scene_radius))

    def _connect(self, client) -> None:
        from .scene.views import view_pose

        c2w, fov = view_pose(self.scene.train_views[0])
        client.camera.up_direction = -c2w[:3, 1]  # the first photo's up
        self._jump(client, c2w, fov, 0)
        worker = ClientView(self, client)
        self.clients[client.client_id] = worker
        worker.start()
        worker.moved()

    def _disconnect(self, client) -> None:
        worker = self.clients.pop(client.client_id, None)
        if worker is not None:
            worker.closed.set()

    def _jump(self, client, c2w: np.ndarray, fov: float, index: int) -> None:
        """Move ``client``'s camera to training camera ``index``; its frustum, whose photo would cover the
        render from there, is hidden (and the one hidden before shown again)."""
        from viser.transforms import SO3

        if self.frustums and self.show_cameras.value:
            for k, frustum in enumerate(self.frustums):
                frustum.visible = k != index
        self.hidden = index

        with client.atomic():
            client.camera.fov = float(fov)
            client.camera.wxyz = SO3.from_matrix(c2w[:3, :3]).wxyz
            client.camera.position = c2w[:3, 3]
            client.camera.look_at = c2w[:3, 3] + c2w[:3, 2] * float(self.scene.dataset.scene_radius)

    def _recompose_all(self) -> None:
        for worker in list(self.clients.values()):
            worker.recompose()

    # ---- saving ----
    def _save(self, client) -> None:
        worker = self.clients.get(client.client_id)
        if worker is None:
            return
        frame = worker.still_frame()
        c2w, fov, aspect = worker.pose()
        self.saved += 1
        target = save_frame(self.out_dir, f"{self.scene.name}-{self.saved:03d}", frame, self.mode.value,
                            float(self.blend.value), self.scene, c2w, fov, aspect)
        info(f"view: saved the current view → {target}")
        client.add_notification("Saved", str(target), auto_close_seconds=4.0)

    def stop(self) -> None:
        """End the renders (the one in flight finishes), then the server. viser's own stop waits up to 6 s
        for an open tab's websocket to close; it gets STOP_WAIT_S here, and a tab still open then is cut
        when the process ends (nothing is being written by then)."""
        self.stopping.set()
        for worker in list(self.clients.values()):
            worker.join(timeout=1.0)
        closer = threading.Thread(target=self.server.stop, name="viser-stop", daemon=True)
        closer.start()
        closer.join(timeout=STOP_WAIT_S)


def _thumbnail(image: np.ndarray) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    scale = THUMB_HEIGHT / h
    return cv2.resize(image, (max(1, round(w * scale)), THUMB_HEIGHT), interpolation=cv2.INTER_AREA)


def save_frame(out_dir: Path, name: str, frame: dict[str, np.ndarray], mode: str, blend: float, scene: Scene,
               c2w: np.ndarray, fov: float, aspect: float) -> Path:
    """Every mode of one frame as PNG (depth also as float32 .npy) and the camera as JSON, in a folder that
    appears whole (written beside it, then renamed)."""
    from .common.atomic import new_staging_dir, replace_dir, write_json
    from .io import maps
    from .model.frames import MODES, display

    target = Path(out_dir) / name
    staging = new_staging_dir(target)
    for m in MODES:
        maps.write_png(staging / f"{m}.png", display(frame, m, 1.0, scene.depth_range, scene.dataset.encoding))
    if blend < 1.0:
        maps.write_png(staging / f"rgb_medium_{blend:.2f}.png",
                       display(frame, "rgb", blend, encoding=scene.dataset.encoding))
    maps.write_npy(staging / "depth.npy", frame["depth"])
    height, width = frame["depth"].shape[:2]
    record = {"run": scene.name, "step": scene.step, "mode": mode, "medium_blend": blend,
              "width": width, "height": height, "fov_y_rad": fov, "aspect": aspect,
              "camera_to_world": np.asarray(c2w).tolist(), "axes": "OpenCV (x right, y down, z forward)",
              "depth_range": list(scene.depth_range)}
    write_json(staging / "camera.json", record)
    replace_dir(staging, target)
    return target


def run(cfg: ViewConfig) -> Path:
    """Serve until SIGINT or SIGTERM; returns WORK/view (where "Save view" writes)."""
    if not 0 < cfg.preview_scale <= 1:
        raise UserError(f"--preview-scale must be in (0, 1], got {cfg.preview_scale}")
    if cfg.max_size < 0:
        raise UserError(f"--max-size must be ≥ 0 (0: the training photos' size), got {cfg.max_size}")
    check_address(cfg.host, cfg.port)
    scene = Scene(cfg)
    out_dir = Path(cfg.work) / "view"
    stop = threading.Event()
    received: list[str] = []

    def on_signal(signum, _frame) -> None:
        received.append(signal.Signals(signum).name)
        stop.set()

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        viewer = Viewer(scene, cfg.host, cfg.port, out_dir)
        # all interfaces: this machine's name, which another machine can open
        shown = socket.gethostname() if cfg.host in ("0.0.0.0", "::", "") else cfg.host
        address = f"http://{f'[{shown}]' if ':' in shown else shown}:{viewer.server.get_port()}"
        always(f"view: {scene.name} ({getattr(scene.model, 'name', '?')}, step {scene.step}) at {address} "
             f"(Ctrl-C stops); saved views → {out_dir}")
        t0 = time.monotonic()
        while not stop.wait(0.2):
            pass
        viewer.stop()
        info(f"view: stopped ({received[0] if received else 'done'}) after {time.monotonic() - t0:.0f} s"
             + (f"; first image {min(viewer.first_images):.2f} s after a tab connected" if viewer.first_images else ""))
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    return out_dir
