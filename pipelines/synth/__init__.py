"""Synthetic scenes seen through fog or water, with ground truth (issue #3).

The pieces, each a plain module of pure functions and frozen dataclasses:

    cameras.py     pinhole cameras on an arc, COLMAP world-to-camera, OpenCV axes (x right, y down, z forward)
    textures.py    scikit-image's bundled images as tiled, mip-mapped albedo textures
    scene.py       the static scene (ground plane, boxes, spheres, upright planes) and a vectorised ray caster
    media.py       clear air, height fog with single-scattered sunlight, and the SeaThru water model
    render.py      one view: observed image I, clean radiance J, z-depth, transmittance
    colmap_text.py the COLMAP text model (cameras.txt, images.txt, points3D.txt) with exact tracks
    splats.py      the quickest scene: random Gaussians on a ring of cameras, written as a workspace

World frame: z up, ground at z = 0, lengths in scene units.
"""
