"""Linear light (SPEC §1a, issue 41): the sRGB curve, the scene's recorded encoding, photos decoded once
when read, every written image encoded back, and the medium's start reading an sRGB photo's light."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pipelines.common.errors import UserError
from pipelines.io import encoding as enc
from pipelines.scene.dataset import load_dataset, read_encoding


def test_every_8bit_value_round_trips_through_linear_light():
    codes = np.arange(256)
    linear = enc.decode_table("srgb")
    assert linear.dtype == np.float32 and np.all(np.diff(linear) > 0)  # strictly increasing
    assert linear[0] == 0 and linear[255] == pytest.approx(1.0, abs=1e-7)
    assert np.array_equal(enc.to_uint8(linear, "srgb"), codes)
    assert np.array_equal(enc.to_uint8(enc.decode_table("linear"), "linear"), codes)
    # the linear table is value / 255 in float32, bit for bit (photos of linear scenes read as before)
    assert np.array_equal(enc.decode_table("linear"), codes.astype(np.uint8).astype(np.float32) / 255.0)


def test_the_srgb_curve_against_its_definition():
    # IEC 61966-2-1 at a few points worked by hand: 0.5 encoded -> 0.2140 linear; 0.04045 is the knee
    assert float(enc.srgb_decode(np.float64(0.5))) == pytest.approx(((0.5 + 0.055) / 1.055) ** 2.4, rel=1e-12)
    assert float(enc.srgb_decode(np.float64(0.5))) == pytest.approx(0.21404, abs=1e-5)
    assert float(enc.srgb_decode(np.float64(0.04))) == pytest.approx(0.04 / 12.92, rel=1e-12)
    assert float(enc.srgb_encode(np.float64(0.0031308))) == pytest.approx(0.04045, abs=1e-6)  # continuous
    # SPEC §1a's example: with A = 0.8 and a true t = 0.5 in linear light, an encoded dark surface (0.05)
    # looks as if t were 0.34, a bright one (0.5) as if 0.47
    def apparent_t(j: float) -> float:
        seen = enc.srgb_encode(np.float64(j * 0.5 + 0.8 * 0.5))
        return float((seen - enc.srgb_encode(np.float64(0.8))) / (enc.srgb_encode(np.float64(j))
                                                                 - enc.srgb_encode(np.float64(0.8))))
    assert apparent_t(0.05) == pytest.approx(0.34, abs=0.01)
    assert apparent_t(0.5) == pytest.approx(0.47, abs=0.01)


def test_torch_and_numpy_agree_and_the_torch_curve_has_gradients():
    x = torch.linspace(-0.1, 1.2, 1001, dtype=torch.float64, requires_grad=True)
    y = enc.srgb_encode(x)
    assert np.allclose(y.detach().numpy(), enc.srgb_encode(x.detach().numpy()), atol=1e-12)
    assert np.allclose(enc.srgb_decode(y).detach().numpy()[x.detach().numpy() >= 0],
                       x.detach().numpy()[x.detach().numpy() >= 0], atol=1e-12)
    y.sum().backward()
    grad = x.grad.numpy()
    assert np.all(np.isfinite(grad)) and np.all(grad[x.detach().numpy() > 0] > 0)
    inside = (x.detach() > 0.01) & (x.detach() < 1.0)
    assert torch.autograd.gradcheck(enc.srgb_encode, (x.detach()[inside][::50].clone().requires_grad_(),))
    assert y.dtype == torch.float64 and enc.srgb_encode(torch.zeros(2, dtype=torch.float32)).dtype == torch.float32


def test_a_scene_folder_says_its_encoding(tmp_path):
    assert read_encoding(tmp_path)[0] == "srgb"  # photos: no record
    (tmp_path / "metadata.json").write_text(json.dumps({"generator": "scatter-recon synth", "config": {}}))
    assert read_encoding(tmp_path)[0] == "linear"  # a synth scene from before scenes said so
    (tmp_path / "metadata.json").write_text(json.dumps({"generator": "scatter-recon synth", "encoding": "srgb"}))
    assert read_encoding(tmp_path)[0] == "srgb"
    (tmp_path / "metadata.json").write_text(json.dumps({"encoding": "gamma22"}))
    with pytest.raises(UserError, match=r"metadata.json: unknown encoding 'gamma22'"):
        read_encoding(tmp_path)
    (tmp_path / "metadata.json").write_text("{not json")
    with pytest.raises(UserError, match=r"metadata.json: not valid JSON"):
        read_encoding(tmp_path)


@pytest.fixture(scope="module")
def srgb_fog(tmp_path_factory):
    """A homogeneous fog rendered in linear light and written twice: as the values are, and sRGB-encoded as a
    camera writes it; the same views, points and medium (σ = 0.1, A = 0.72/0.75/0.8, no sun in-scatter)."""
    from pipelines.synthesize import SynthConfig, run as synth

    root = tmp_path_factory.mktemp("srgbfog")
    common = dict(preset="fog", views=12, size=(96, 72), density=0.1, height_scale=1000.0, sun_scatter=0.0,
                  num_points=800, gt="test")
    scenes = {e: synth(SynthConfig(out=root / f"scene-{e}", encoding=e, **common)) for e in ("linear", "srgb")}
    return root, scenes


def _calibrate(scene, work, encoding: str):
    from pipelines.calibrate import CalibrateConfig, run as calibrate

    return calibrate(CalibrateConfig(images=scene / "images", work=work, colmap=scene / "sparse" / "0",
                                     encoding=encoding))


def test_synth_writes_srgb_as_a_camera_would_and_says_so(srgb_fog):
    import cv2

    _, scenes = srgb_fog
    meta = {e: json.loads((s / "metadata.json").read_text()) for e, s in scenes.items()}
    assert meta["srgb"]["encoding"] == "srgb" and meta["linear"]["encoding"] == "linear"
    name = meta["srgb"]["images"][3]
    lin = cv2.imread(str(scenes["linear"] / "images" / name))[..., ::-1]
    srgb = cv2.imread(str(scenes["srgb"] / "images" / name))[..., ::-1]
    # the same light: the sRGB file decodes to the linear file's values within both quantisations
    decoded = enc.decode_table("srgb")[srgb]
    assert np.abs(decoded - lin / 255.0).max() < 1.5 / 255 + 1e-6
    assert srgb.mean() > lin.mean() + 10  # the curve lifts every mid-tone


def test_photos_and_track_colours_come_in_linear_light(srgb_fog, tmp_path):
    import cv2

    _, scenes = srgb_fog
    calib = _calibrate(scenes["srgb"], tmp_path / "auto", "auto")  # read from the scene's metadata.json
    assert json.loads((calib / "metadata.json").read_text())["encoding"] == "srgb"
    data = load_dataset(calib)
    assert data.encoding == "srgb"
    raw = cv2.imread(str(calib / "images" / data.views[2].name))[..., ::-1]
    assert np.array_equal(data.images[2], enc.decode_table("srgb")[raw])
    rows, cols = np.array([3, 40, 71]), np.array([0, 50, 95])
    assert np.array_equal(data.images.pixels(2, rows, cols), data.images[2][rows, cols])
    import pycolmap

    rec = pycolmap.Reconstruction(str(calib / "sparse"))
    first = data.tracks[0]
    assert np.allclose(first.rgb, enc.decode_table("srgb")[np.asarray(rec.points3D[first.id].color)], atol=1e-7)
    forced = load_dataset(_calibrate(scenes["srgb"], tmp_path / "lin", "linear"))
    assert forced.encoding == "linear" and np.array_equal(forced.images[2], raw.astype(np.float32) / 255.0)


def _start_transmission(calib) -> tuple[np.ndarray, np.ndarray]:
    """(fitted, true) transmission at every training observation of the tracks, from the medium's start
    (`medium_init.fit_from_tracks` on the tracks' colours, as `train` runs it)."""
    from pipelines.model import medium_init
    from pipelines.model.gaussians import scene_extent

    data = load_dataset(calib)
    extent = scene_extent(data)
    dist, colour, track, _ = medium_init.track_observations(data, data.split("train"))
    fit = medium_init.fit_from_tracks(dist, colour, track, np.concatenate([[0.0], np.geomspace(1e-3, 10, 80) / extent]))
    return np.exp(-np.asarray(fit.sigma)[None] * dist[:, None]), np.exp(-0.1 * dist)[:, None]


@pytest.mark.slow
def test_the_start_reads_an_srgb_photos_transmission_only_when_decoded(srgb_fog, tmp_path):
    """Issue 41: the start's transmission on the sRGB-written scene is the one it reads on the same light
    written linearly (within 5 %) when the photos are decoded, and far from it when they are taken as
    linear. Measured: 0.873 / 0.884 / 0.905 of the truth decoded, 0.884 / 0.884 / 0.915 on the linear file,
    0.70 / 0.68 / 0.67 read as linear (the track fit's own bias against the truth is the same 12 % on the
    linear file: tests/test_medium_init.py holds the fit's tolerance)."""
    _, scenes = srgb_fog
    on_linear, truth = _start_transmission(_calibrate(scenes["linear"], tmp_path / "l", "auto"))
    decoded, _ = _start_transmission(_calibrate(scenes["srgb"], tmp_path / "s", "srgb"))
    taken_linear, _ = _start_transmission(_calibrate(scenes["srgb"], tmp_path / "x", "linear"))
    ratio = np.median(decoded / on_linear, axis=0)
    assert np.all(np.abs(ratio - 1) < 0.05), ratio
    assert np.all(np.abs(np.median(decoded / truth, axis=0) - 1) < 0.15), np.median(decoded / truth, axis=0)
    wrong = np.median(taken_linear / truth, axis=0)
    assert np.all(wrong < 0.8), wrong  # an sRGB photo taken as linear light looks far denser


def test_written_images_are_encoded_back():
    from pipelines.model.frames import display

    linear = np.full((2, 2, 3), 0.2140412, np.float32)
    frame = {"rgb": linear, "clean": linear, "medium": linear * 0, "transmission": np.ones_like(linear),
             "depth": np.ones((2, 2), np.float32), "alpha": np.ones((2, 2), np.float32)}
    assert display(frame, "clean", encoding="srgb")[0, 0, 0] == 128  # 0.214 linear is mid-grey encoded
    assert display(frame, "clean", encoding="linear")[0, 0, 0] == 55
    assert display(frame, "transmission", encoding="srgb")[0, 0, 0] == 255  # not a colour: not encoded
