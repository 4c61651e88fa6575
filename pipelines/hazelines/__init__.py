"""Single-image haze-lines: airlight, transmission and restoration (Berman, Treibitz & Avidan).

    from pipelines.hazelines import estimate_airlight, estimate_transmission, dehaze_image, DehazeResult

- ``estimate_airlight(image)`` — airlight [3] (ICCP 2017 Hough vote; ``medium="water"``: veiling light)
- ``estimate_transmission(image, airlight, medium="fog", t_min=0.1)`` — [H, W, 3] float32 (CVPR 2016;
  water: TPAMI 2020 per-channel t_c = t_B^{β_c/β_B})
- ``dehaze_image(image, medium="fog", airlight=None)`` — all of it as a frozen ``DehazeResult``

Images are float [H, W, 3] in [0, 1], treated as linear radiance (I = J t + A (1 − t)). Everything is
deterministic: the colour clustering starts from a uniform grid, not a random seed.
"""

from .restore import DehazeResult, dehaze_image, estimate_airlight, estimate_transmission

__all__ = ["DehazeResult", "dehaze_image", "estimate_airlight", "estimate_transmission"]
