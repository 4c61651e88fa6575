"""Medium separation on a scene of another renderer's physics (issue 33): `hybrid` against `3dgs`.

Its own file so that the suite's workers (`--dist loadfile`) run it beside tests/test_quality.py, not after it.
"""

from __future__ import annotations

import pytest

from .test_quality import _train_both, assert_takes_the_medium_off
from .test_train import REPO

MITSUBA_SCENE = REPO / "tests" / "data" / "mitsuba_fog"
MITSUBA_STEPS = 500


@pytest.fixture(scope="module")
def mitsuba_runs(tmp_path_factory) -> dict[str, dict]:
    """A scene of another renderer's physics (issue 33): Mitsuba 3's volumetric path tracer, homogeneous fog of
    extinction 0.15 with HG g 0.7, multiple scattering, a sun and a sky; 12 views of 96×72, the points
    coloured by the photos as SfM colours them. Rendered once by `synth --renderer mitsuba` (its settings in
    metadata.json) and committed, so that CI needs no Mitsuba and no rendering time."""
    return _train_both(MITSUBA_SCENE, tmp_path_factory.mktemp("mitsuba") / "work", "fog", steps=MITSUBA_STEPS,
                       downscale=1)


@pytest.mark.slow
def test_hybrid_takes_another_renderers_fog_off_the_surfaces(mitsuba_runs):
    assert_takes_the_medium_off(mitsuba_runs)
