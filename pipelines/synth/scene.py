"""The static scene and a vectorised ray caster.

Every primitive answers three questions for a batch of rays or points: where does a ray first hit me
(``intersect``), what is the outward normal and texture coordinate at a point on me (``surface``), and
give me points uniformly over my area (``sample``, for the SfM tracks). Texture coordinates are in tile
units (one tile = one texture image) and ``scale`` is the world size of one tile.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

EPS_T = 1e-4  # rays start this far from their origin (self-intersection of shadow and visibility rays)


@dataclass(frozen=True)
class Material:
    texture: str                      # a key of Scene.textures
    scale: float                      # world size of one texture tile


@dataclass(frozen=True)
class GroundPlane:
    """z = 0 for |x|, |y| ≤ half; one-sided, normal +z."""

    half: float
    material: Material
    sample_half: float  # tracks are drawn from the central part that every camera sees

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -o[:, 2] / d[:, 2]
        p = o + t[:, None] * d
        ok = (t > EPS_T) & (np.abs(p[:, 0]) <= self.half) & (np.abs(p[:, 1]) <= self.half)
        return np.where(ok, t, np.inf)

    def surface(self, p: np.ndarray, d: np.ndarray):
        n = np.zeros_like(p)
        n[:, 2] = 1.0
        s = self.material.scale
        return n, (p[:, 0] + self.half) / s, (self.half - p[:, 1]) / s

    def area(self) -> float:
        return (2 * self.sample_half) ** 2

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        xy = rng.uniform(-self.sample_half, self.sample_half, size=(n, 2))
        return np.concatenate([xy, np.zeros((n, 1))], axis=1)

    def describe(self) -> dict:
        return {"type": "ground_plane", "half_size": self.half, "texture": self.material.texture,
                "tile": self.material.scale}


@dataclass(frozen=True)
class Sphere:
    center: tuple[float, float, float]
    radius: float
    material: Material

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        oc = o - np.asarray(self.center)
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius ** 2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        t_near = -b - root
        t_far = -b + root
        t = np.where(t_near > EPS_T, t_near, t_far)
        return np.where((disc >= 0) & (t > EPS_T), t, np.inf)

    def surface(self, p: np.ndarray, d: np.ndarray):
        n = (p - np.asarray(self.center)) / self.radius
        lon = np.arctan2(n[:, 1], n[:, 0])
        lat = np.arcsin(np.clip(n[:, 2], -1.0, 1.0))
        s = self.material.scale
        return n, lon * self.radius / s, (math.pi / 2 - lat) * self.radius / s

    def area(self) -> float:
        return 4 * math.pi * self.radius ** 2

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        return np.asarray(self.center) + self.radius * v

    def describe(self) -> dict:
        return {"type": "sphere", "center": list(self.center), "radius": self.radius,
                "texture": self.material.texture, "tile": self.material.scale}


def _yaw_matrix(yaw_deg: float) -> np.ndarray:
    """World-from-local rotation about z."""
    a = math.radians(yaw_deg)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Box:
    """A box standing on the ground (base at z = base), rotated by ``yaw`` degrees about z."""

    center_xy: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float
    material: Material
    base: float = 0.0

    def _frame(self):
        c = np.array([self.center_xy[0], self.center_xy[1], self.base + self.size[2] / 2])
        return c, _yaw_matrix(self.yaw), np.asarray(self.size) / 2

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        c, rot, half = self._frame()
        ol = (o - c) @ rot
        dl = d @ rot
        dl = np.where(np.abs(dl) < 1e-12, 1e-12, dl)
        t1 = (-half - ol) / dl
        t2 = (half - ol) / dl
        t_min = np.minimum(t1, t2).max(axis=1)
        t_max = np.maximum(t1, t2).min(axis=1)
        t = np.where(t_min > EPS_T, t_min, t_max)
        return np.where((t_max >= t_min) & (t > EPS_T), t, np.inf)

    def surface(self, p: np.ndarray, d: np.ndarray):
        c, rot, half = self._frame()
        pl = (p - c) @ rot
        axis = np.argmax(np.abs(pl) / half, axis=1)
        sign = np.sign(pl[np.arange(len(pl)), axis])
        nl = np.zeros_like(pl)
        nl[np.arange(len(pl)), axis] = sign
        s = self.material.scale
        # Side faces: u along the face, v down from the top edge; top/bottom: x and y. Each face gets its
        # own offset into the texture so that no two faces look alike.
        face = axis * 2 + (sign > 0)
        u = np.where(axis == 0, sign * pl[:, 1], np.where(axis == 1, -sign * pl[:, 0], pl[:, 0]))
        v = np.where(axis == 2, pl[:, 1], half[2] - pl[:, 2])
        u = (u + half.max()) / s + 0.31 * face
        v = v / s + 0.17 * face
        return nl @ rot.T, u, v

    def area(self) -> float:
        x, y, z = self.size
        return 2 * (x * y + x * z + y * z)

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        c, rot, half = self._frame()
        x, y, z = self.size
        areas = np.array([y * z, y * z, x * z, x * z, x * y, x * y])
        face = rng.choice(6, size=n, p=areas / areas.sum())
        pl = rng.uniform(-1.0, 1.0, size=(n, 3)) * half
        axis = face // 2
        pl[np.arange(n), axis] = np.where(face % 2 == 1, 1.0, -1.0) * half[axis]
        return pl @ rot.T + c

    def describe(self) -> dict:
        return {"type": "box", "center_xy": list(self.center_xy), "size": list(self.size), "yaw_deg": self.yaw,
                "base": self.base, "texture": self.material.texture, "tile": self.material.scale}


@dataclass(frozen=True)
class UprightPlane:
    """A vertical two-sided rectangle; ``yaw`` is the direction of its normal in degrees."""

    center_xy: tuple[float, float]
    width: float
    height: float
    yaw: float
    material: Material
    base: float = 0.0

    def _frame(self):
        a = math.radians(self.yaw)
        normal = np.array([math.cos(a), math.sin(a), 0.0])
        tangent = np.array([-math.sin(a), math.cos(a), 0.0])
        origin = np.array([self.center_xy[0], self.center_xy[1], 0.0])
        return origin, normal, tangent

    def intersect(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        origin, normal, tangent = self._frame()
        denom = d @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((origin - o) @ normal) / denom
        p = o + t[:, None] * d
        s = (p - origin) @ tangent
        ok = (t > EPS_T) & (np.abs(s) <= self.width / 2) & (p[:, 2] >= self.base) & (p[:, 2] <= self.base + self.height)
        return np.where(ok, t, np.inf)

    def surface(self, p: np.ndarray, d: np.ndarray):
        origin, normal, tangent = self._frame()
        facing = np.where((d @ normal) < 0, 1.0, -1.0)  # two-sided: the normal faces the incoming ray
        n = facing[:, None] * normal
        s = (p - origin) @ tangent
        sc = self.material.scale
        return n, (s + self.width / 2) / sc, (self.base + self.height - p[:, 2]) / sc

    def area(self) -> float:
        return self.width * self.height

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        origin, normal, tangent = self._frame()
        s = rng.uniform(-self.width / 2, self.width / 2, size=n)
        z = rng.uniform(self.base, self.base + self.height, size=n)
        return origin + s[:, None] * tangent + z[:, None] * np.array([0.0, 0.0, 1.0])

    def describe(self) -> dict:
        return {"type": "upright_plane", "center_xy": list(self.center_xy), "width": self.width,
                "height": self.height, "yaw_deg": self.yaw, "base": self.base,
                "texture": self.material.texture, "tile": self.material.scale}


@dataclass(frozen=True)
class TextureSpec:
    source: str                               # a skimage.data image, or "+".join of four for a mosaic
    tint: tuple[float, float, float] = (1.0, 1.0, 1.0)
    contrast: float = 1.0


@dataclass(frozen=True)
class Scene:
    primitives: tuple
    textures: dict = field(default_factory=dict)  # name -> TextureSpec
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def radius(self) -> float:
        """Radius of the sphere around ``center`` that holds every object (the ground plane excluded)."""
        c = np.asarray(self.center)
        r = 0.0
        for prim in self.primitives:
            if isinstance(prim, Sphere):
                r = max(r, float(np.linalg.norm(np.asarray(prim.center) - c)) + prim.radius)
            elif isinstance(prim, (Box, UprightPlane)):
                r = max(r, float(np.linalg.norm(_corners(prim) - c, axis=1).max()))
        return r

    def describe(self) -> dict:
        return {
            "center": list(self.center),
            "radius": self.radius,
            "primitives": [p.describe() for p in self.primitives],
            "textures": {k: {"source": v.source, "tint": list(v.tint), "contrast": v.contrast}
                         for k, v in self.textures.items()},
        }


def default_scene(ground_half: float = 7.0) -> Scene:
    """A ground plane (``ground_half`` from the centre to each edge) with boxes, spheres and upright planes
    at several depths, every surface textured.

    Cameras look from −y towards +y; the upright planes stand at the back, so some rays pass them and
    leave the scene (background). A larger ground reaches farther into the medium behind the objects.
    """
    textures = {
        "ground": TextureSpec("grass+moon+gravel+clock", tint=(0.85, 0.8, 0.65), contrast=1.4),
        "brick": TextureSpec("brick", tint=(0.95, 0.55, 0.42), contrast=2.0),
        "coffee": TextureSpec("coffee"),
        "chelsea": TextureSpec("chelsea"),
        "astronaut": TextureSpec("astronaut"),
        "cells": TextureSpec("immunohistochemistry", contrast=1.5),
        "hubble": TextureSpec("hubble_deep_field", contrast=1.6),
        "camera": TextureSpec("camera", tint=(0.75, 0.85, 1.0)),
        "coins": TextureSpec("coins", tint=(1.0, 0.9, 0.6), contrast=1.3),
        "text": TextureSpec("text", tint=(0.9, 0.95, 0.7), contrast=1.2),
    }
    primitives = (
        GroundPlane(half=ground_half, material=Material("ground", 7.0), sample_half=4.0),
        Box((-1.3, 0.2), (1.2, 1.2, 1.2), 20.0, Material("brick", 1.2)),
        Box((1.5, -0.5), (1.0, 1.6, 0.8), -15.0, Material("coffee", 1.6)),
        Box((0.1, 1.6), (0.8, 0.8, 1.8), 35.0, Material("text", 0.9)),
        Sphere((0.2, -1.3, 0.6), 0.6, Material("astronaut", 1.9)),
        Sphere((-2.3, -1.3, 0.45), 0.45, Material("cells", 1.4)),
        UprightPlane((-1.6, 3.3), 2.6, 2.2, -90.0, Material("hubble", 2.6)),
        UprightPlane((2.0, 2.8), 2.2, 1.8, -110.0, Material("chelsea", 2.2), base=0.2),
        UprightPlane((3.6, 0.4), 1.6, 1.6, -160.0, Material("camera", 1.6)),
        Box((-3.4, 1.2), (0.7, 1.4, 0.6), 60.0, Material("coins", 1.4)),
    )
    return Scene(primitives=primitives, textures=textures, center=(0.0, 0.5, 0.6))


def _corners(prim) -> np.ndarray:
    """The 8 corners of a box, or the 4 of an upright plane, in world coordinates."""
    if isinstance(prim, Box):
        c, rot, half = prim._frame()
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
        return (signs * half) @ rot.T + c
    origin, _, tangent = prim._frame()
    return np.array([origin + s * prim.width / 2 * tangent + np.array([0.0, 0.0, z])
                     for s in (-1, 1) for z in (prim.base, prim.base + prim.height)])


def cast(scene: Scene, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First hit of each ray: (t [N] with inf for a miss, primitive index [N] with −1 for a miss).

    o: [N, 3] or [3] ray origins; d: [N, 3] unit directions.
    """
    o = np.broadcast_to(o, d.shape)
    t_best = np.full(d.shape[0], np.inf)
    index = np.full(d.shape[0], -1, np.int64)
    for i, prim in enumerate(scene.primitives):
        t = prim.intersect(o, d)
        closer = t < t_best
        t_best = np.where(closer, t, t_best)
        index = np.where(closer, i, index)
    return t_best, index


def occluded(scene: Scene, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """True where a ray from o along d hits anything (shadow rays toward a light at infinity)."""
    hit = np.zeros(d.shape[0], bool)
    for prim in scene.primitives:
        hit |= np.isfinite(prim.intersect(o, d))
    return hit
