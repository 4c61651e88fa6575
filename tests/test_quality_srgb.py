"""Medium separation on a scene as a camera writes it (issue 41): rendered in linear light by Mitsuba 3, the
files sRGB-encoded, `hybrid` against `3dgs`.

Its own file so that the suite's workers (`--dist loadfile`) run it beside the other quality tests.
"""

from __future__ import annotations

import json

import pytest

from .test_quality import _train_both, assert_takes_the_medium_off
from .test_train import REPO

SRGB_SCENE = REPO / "tests" / "data" / "mitsuba_fog_srgb"
SRGB_STEPS = 500


@pytest.fixture(scope="module")
def srgb_runs(tmp_path_factory) -> dict[str, dict]:
    """tests/data/mitsuba_fog's scene and light (Mitsuba 3, homogeneous fog of extinction 0.15, HG g 0.7,
    multiple scattering, a sun and a sky; 12 views of 96×72), written by `synth --encoding srgb` as a camera
    would (its settings in metadata.json): the medium's law holds only after the photos are decoded."""
    return _train_both(SRGB_SCENE, tmp_path_factory.mktemp("srgb") / "work", "fog", steps=SRGB_STEPS, downscale=1)


def test_the_committed_scene_says_it_is_srgb():
    meta = json.loads((SRGB_SCENE / "metadata.json").read_text())
    assert meta["encoding"] == "srgb" and meta["config"]["renderer"] == "mitsuba"
    assert sum(p.stat().st_size for p in SRGB_SCENE.rglob("*") if p.is_file()) < 1_000_000


@pytest.mark.slow
def test_hybrid_takes_an_srgb_written_fog_off_the_surfaces(srgb_runs):
    calib = srgb_runs["hybrid"]["run_dir"].parent.parent / "calibrate"
    assert json.loads((calib / "metadata.json").read_text())["encoding"] == "srgb"  # read with no flag
    assert_takes_the_medium_off(srgb_runs)
