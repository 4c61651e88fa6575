"""One camera of a trained model as the images a person looks at: what `render` writes and the viewer shows.

`render_frame` renders every component of one camera into numpy arrays (the images clamped to [0, 1], in
linear light; `display` and `render` encode them with the photos' encoding);
`render` writes them to disk and `view` sends them to the browser, so the two cannot disagree.
`display` turns a frame into the 8-bit picture of one viewer mode, and `blend_medium` is its slider.
"""

from __future__ import annotations

import numpy as np
import torch

from ..raster import Camera

MODES = ("rgb", "clean", "medium", "depth", "transmission")
MEDIUM_MODES = ("clean", "medium", "transmission")  # modes that say something only where there is a medium


@torch.no_grad()
def render_frame(model, camera: Camera, sh_degree: int, backend: str = "auto") -> dict[str, np.ndarray]:
    """rgb, clean, medium [H, W, 3] and alpha [H, W] in [0, 1]; depth [H, W] (z, 0 where nothing is hit);
    transmission [H, W, 3], all float32 on the host."""
    render = model.render(camera, sh_degree=sh_degree, backend=backend, components=True)
    if render.rgb.device.type == "cuda":
        torch.cuda.synchronize()

    def image(t: torch.Tensor) -> np.ndarray:
        return t.clamp(0, 1).float().cpu().numpy()

    return {"rgb": image(render.rgb), "clean": image(render.clean), "medium": image(render.medium),
            "alpha": image(render.alpha[..., 0]),
            "depth": render.depth[..., 0].float().cpu().numpy(),
            "transmission": render.transmission.float().cpu().numpy()}


def blend_medium(frame: dict[str, np.ndarray], amount: float) -> np.ndarray:
    """The picture with the medium's density scaled by ``amount`` (0: clean, 1: the rgb render exactly).

    Per pixel, in the one-surface picture of the image formation (SPEC §1): the direct light is the clean
    colour Ĵ times the transmission T, and the medium adds Î_vol = A (1 − T) of its own light A. Scaling
    the density by b turns T into T^b, so the direct part becomes Ĵ T^b and the medium's part
    Î_vol (1 − T^b) / (1 − T). What the render's direct light Î_surf = rgb − Î_vol differs from Ĵ T (several
    surfaces along the ray) is carried over in proportion b, so that b = 1 gives the rgb render itself.
    """
    b = float(np.clip(amount, 0.0, 1.0))
    clean, rgb, medium = frame["clean"], frame["rgb"], frame["medium"]
    if b >= 1.0:
        return rgb
    if b <= 0.0:
        return clean
    trans = np.clip(frame["transmission"], 0.0, 1.0)
    trans_b = trans ** b
    opaque = 1.0 - trans
    # (1 − T^b) / (1 − T) → b as T → 1 (clear air)
    veil = np.where(opaque > 1e-4, (1.0 - trans_b) / np.maximum(opaque, 1e-4), b)
    surface = rgb - medium
    out = clean * trans_b + medium * veil + (surface - clean * trans) * b
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def display(frame: dict[str, np.ndarray], mode: str, blend: float = 1.0,
            depth_range: tuple[float, float] | None = None, encoding: str = "linear") -> np.ndarray:
    """The uint8 [H, W, 3] picture of one mode: rgb (through ``blend_medium``), clean, medium, depth
    (turbo, near red; ``depth_range`` or the frame's own 2nd-98th percentile) or transmission. The frame is
    in linear light; rgb, clean and medium are encoded with the photos' ``encoding`` (SPEC §1a)."""
    from ..io.encoding import encode
    from ..io.maps import colorize_depth, to_uint8

    if mode == "rgb":
        return to_uint8(encode(blend_medium(frame, blend), encoding))
    if mode in ("clean", "medium"):
        return to_uint8(encode(np.clip(frame[mode], 0.0, 1.0), encoding))
    if mode == "transmission":
        return to_uint8(np.clip(frame[mode], 0.0, 1.0))
    if mode == "depth":
        lo, hi = depth_range if depth_range is not None else (None, None)
        return colorize_depth(frame["depth"], lo, hi)[0]
    raise ValueError(f"unknown view mode {mode!r} (one of {', '.join(MODES)})")
