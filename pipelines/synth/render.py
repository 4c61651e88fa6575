"""Render one view: trace primary rays, shade (Lambertian, one sun with cast shadows, ambient), add the medium."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from . import textures as tx
from .cameras import Camera
from .scene import Scene, TextureSpec, cast, occluded

SHADOW_OFFSET = 1e-3  # shadow rays start this far along the normal (self-shadowing acne otherwise)


@dataclass(frozen=True)
class Lighting:
    sun_dir: tuple[float, float, float]    # unit vector toward the sun
    sun_color: tuple[float, float, float]  # E, irradiance-like radiance scale of the sun
    ambient: tuple[float, float, float]    # ambient light on the surfaces
    sky: tuple[float, float, float]        # clean radiance of rays that hit nothing


@dataclass(frozen=True)
class ViewRender:
    observed: np.ndarray       # [H, W, 3] float32, I before noise, clipping and quantisation
    clean: np.ndarray          # [H, W, 3] float32, J (medium-free radiance)
    depth: np.ndarray          # [H, W] float32 camera z-depth, inf where the ray hits nothing
    transmittance: np.ndarray  # [H, W, 3] float32
    inscatter: np.ndarray      # [H, W, 3] float32, S = I − J t: the light the medium adds (I before noise)


@dataclass
class SceneSource:
    """Where a scene's photos come from: its cameras, one view at a time, its points and its medium's record."""

    label: str
    cameras: list  # synth.cameras.Camera, in name order
    render: Callable[[int], Any]  # view index -> synth.render.ViewRender
    points: Callable[[list, list], list]  # (z-depths, clean images) of every view -> TrackedPoints
    medium_record: dict[str, object]
    scene_center: list[float]
    scene_radius: float
    scene: dict[str, object]  # what metadata.json says of the scene
    world: str = "z up, ground plane z = 0"
    veil_airlight: bool = False  # the airlight is not a parameter: fit it to the views' S and t


@functools.lru_cache(maxsize=64)
def load_texture(spec: TextureSpec) -> tx.MipTexture:
    sources = spec.source.split("+")
    if len(sources) == 1:
        return tx.make_texture(sources[0], spec.tint, spec.contrast)
    tiles = [tx.make_texture(s, spec.tint, spec.contrast) for s in sources]
    return tx.mosaic(tiles, columns=2, name=spec.source)


def shade_points(scene: Scene, lighting: Lighting, points: np.ndarray, d: np.ndarray, index: np.ndarray,
                 footprint_per_unit: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Clean radiance J of surface points [N, 3] on primitives ``index`` [N], seen along rays d [N, 3].

    ``footprint_per_unit`` [N] is the pixel's world size per unit distance (1 / f for a pinhole).
    """
    sun = np.asarray(lighting.sun_dir, float)
    albedo = np.empty((points.shape[0], 3), np.float32)
    normals = np.empty_like(points)
    for i in np.unique(index):
        sel = np.nonzero(index == i)[0]
        prim = scene.primitives[i]
        n, u, v = prim.surface(points[sel], d[sel])
        normals[sel] = n
        texture = load_texture(scene.textures[prim.material.texture])
        cos_in = np.abs(np.einsum("ij,ij->i", n, d[sel]))
        # Grazing views stretch the footprint; a partial correction keeps the texture sharp enough for SIFT.
        world = dist[sel] * footprint_per_unit[sel] / np.power(np.maximum(cos_in, 0.25), 0.75)
        albedo[sel] = tx.sample(texture, u, v, world / prim.material.scale * texture.width)
    n_dot_l = normals @ sun
    lit = n_dot_l > 0
    if np.any(lit):
        idx = np.nonzero(lit)[0]
        shadow = occluded(scene, points[idx] + SHADOW_OFFSET * normals[idx], np.broadcast_to(sun, (idx.size, 3)))
        lit[idx[shadow]] = False
    irradiance = np.asarray(lighting.ambient) + np.where(lit, n_dot_l, 0.0)[:, None] * np.asarray(lighting.sun_color)
    return (albedo * irradiance).astype(np.float32)


def render_view(scene: Scene, lighting: Lighting, camera: Camera, medium, chunk: int = 32768) -> ViewRender:
    """Ray-cast ``camera``'s pixel centres in chunks of ``chunk`` rays; every pixel independent of the chunking."""
    directions, z_per_unit = camera.pixel_rays()
    origin = camera.center
    n = directions.shape[0]
    observed = np.empty((n, 3), np.float32)
    clean = np.empty((n, 3), np.float32)
    depth = np.empty(n, np.float32)
    trans = np.empty((n, 3), np.float32)
    inscatter = np.empty((n, 3), np.float32)
    sun = np.asarray(lighting.sun_dir, float)
    footprint = np.full(n, 1.0 / camera.fx)
    for start in range(0, n, chunk):
        sl = slice(start, min(start + chunk, n))
        d = directions[sl]
        t, index = cast(scene, origin, d)
        hit = index >= 0
        j = np.empty((d.shape[0], 3), np.float32)
        j[~hit] = np.asarray(lighting.sky, np.float32)
        if np.any(hit):
            points = origin + t[hit, None] * d[hit]
            j[hit] = shade_points(scene, lighting, points, d[hit], index[hit], footprint[sl][hit], t[hit])
        obs, tr = medium.composite(j.astype(np.float64), t, origin, d, sun, np.asarray(lighting.sun_color))
        observed[sl] = obs
        clean[sl] = j
        depth[sl] = np.where(hit, t * z_per_unit[sl], np.inf)
        trans[sl] = tr
        inscatter[sl] = obs - j * tr
    shape = (camera.height, camera.width)
    return ViewRender(
        observed=observed.reshape(*shape, 3),
        clean=clean.reshape(*shape, 3),
        depth=depth.reshape(shape),
        transmittance=trans.reshape(*shape, 3),
        inscatter=inscatter.reshape(*shape, 3),
    )
