"""Scenes rendered by an independent, physically based renderer: Mitsuba 3's volumetric path tracer.

The ray caster of `render.py` and the model share their maths (single scattering, one airlight), so a
sweep of its scenes cannot tell a model that fits the physics from one that fits the renderer. This
module renders the same kind of scene (`scene.default_scene`, the arc cameras) with Mitsuba 3
(``volpath``: multiple scattering, Henyey–Greenstein phase, next-event estimation through the medium),
so every light path crosses the medium as it would in the world:

    fog    σ_t(x) = σ0 · e^{−z/H} (a grid volume, or homogeneous without H), grey, albedo ρ; lit by a
           directional sun and a sky of constant radiance (none for a dark sky)
    water  a homogeneous σ_t per channel and albedo per channel, lit from above: a sun from near the
           zenith and a down-welling area light over the water surface; the sides of the water are dark
    clear  no medium

The truth written beside the photos (the `synth` layout):

- the clean image J of SPEC §1 is the same scene rendered with a sensor that has no medium: camera rays
  travel in vacuum, every other path (the sun's, the sky's, inter-reflections) still crosses the medium,
  so the surfaces are lit as they are in the medium and only the camera ray's attenuation and veil are
  gone;
- the z-depth comes from the analytic geometry (`scene.cast`, the same shapes Mitsuba renders), the
  transmittance t = e^{−∫σ_t} of the camera ray from the same field Mitsuba integrates (its grid is
  cell-centred and trilinear: piecewise linear in z here, integrated exactly), and the in-scatter
  S = I − J t;
- the airlight is not a parameter of such a scene: it is the least-squares A of S = A (1 − t) over every
  pixel of every view (`groundtruth.effective_airlight`), recorded in gt/medium.json as the veil the
  photos show.

Mitsuba is a benchmark dependency (``pip install 'scatter-recon[bench]'``), never a runtime one; the
``scalar_rgb`` variant is used since the LLVM variants crash on these machines' LLVM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..common.errors import UserError
from .cameras import Camera
from .render import ViewRender, load_texture
from .scene import Box, GroundPlane, Scene, Sphere, UprightPlane, cast

VARIANT = "scalar_rgb"
Vec3 = tuple[float, float, float]


def load_mitsuba():
    """The mitsuba module in the ``scalar_rgb`` variant, or a one-line UserError saying how to get it."""
    try:
        import mitsuba as mi
    except ImportError:
        raise UserError("--renderer mitsuba needs the mitsuba package: pip install 'scatter-recon[bench]'") from None
    mi.set_variant(VARIANT)
    return mi


@dataclass(frozen=True)
class PhysicalMedium:
    """The medium Mitsuba renders, and the camera rays' optical depth through it (for gt/transmission)."""

    kind: str  # "fog" | "water" | "clear"
    sigma: Vec3  # extinction at z = 0 per scene unit (fog: grey)
    albedo: Vec3  # single-scattering albedo
    hg_g: float  # Henyey–Greenstein asymmetry
    height_scale: float | None  # fog: σ(z) = σ0 e^{−z/H}; None: homogeneous
    box_half: float  # the medium fills |x|, |y| ≤ box_half ...
    top: float  # ... and z_min ≤ z ≤ top
    z_min: float = -0.5
    grid_nodes: int = 128  # z nodes of the height-falloff grid

    @property
    def graded(self) -> bool:
        return self.kind == "fog" and self.height_scale is not None

    def node_heights(self) -> np.ndarray:  # [G] world z of the grid's cell centres (Mitsuba's convention)
        n = self.grid_nodes
        return self.z_min + (np.arange(n) + 0.5) / n * (self.top - self.z_min)

    def node_values(self) -> np.ndarray:  # [G] σ / σ0 at the nodes
        return np.exp(-self.node_heights() / float(self.height_scale))

    def box_exit(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:  # [3], [N, 3] -> [N] distance to leave the box
        lo = np.array([-self.box_half, -self.box_half, self.z_min])
        hi = np.array([self.box_half, self.box_half, self.top])
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        far = np.where(np.abs(d) > 1e-12, np.maximum(t1, t2), np.inf)
        return np.clip(far.min(axis=1), 0.0, None)

    def optical_depth(self, o: np.ndarray, d: np.ndarray, s: np.ndarray) -> np.ndarray:  # -> [N, 3]
        """∫_0^s σ_t(o + u d) du per channel (s clipped to where the ray leaves the medium). The graded fog
        is piecewise linear in z between the grid's nodes (clamped beyond them), integrated exactly."""
        sigma = np.asarray(self.sigma, np.float64)
        if self.kind == "clear":
            return np.zeros((len(d), 3))
        length = np.minimum(s, self.box_exit(o, d))
        if not self.graded:
            return length[:, None] * sigma
        z_nodes, values = self.node_heights(), self.node_values()
        # F(z) = ∫ σ/σ0 dz from the first node, linear beyond the end nodes (the grid clamps there)
        cumulative = np.concatenate([[0.0], np.cumsum(0.5 * (values[1:] + values[:-1]) * np.diff(z_nodes))])

        def antiderivative(z: np.ndarray) -> np.ndarray:
            inside = np.clip(z, z_nodes[0], z_nodes[-1])
            k = np.clip(np.searchsorted(z_nodes, inside, side="right") - 1, 0, len(z_nodes) - 2)
            step = z_nodes[k + 1] - z_nodes[k]
            x = inside - z_nodes[k]  # within segment k, σ/σ0 is linear: its integral is quadratic
            part = cumulative[k] + values[k] * x + (values[k + 1] - values[k]) * x * x / (2 * step)
            below = np.minimum(z - z_nodes[0], 0.0) * values[0]
            above = np.maximum(z - z_nodes[-1], 0.0) * values[-1]
            return part + below + above

        z0 = np.full(len(d), o[2])
        z1 = o[2] + length * d[:, 2]
        flat = np.abs(d[:, 2]) < 1e-9
        dz = np.where(flat, 1.0, d[:, 2])
        rising = (antiderivative(z1) - antiderivative(z0)) / dz
        level = np.interp(z0, z_nodes, values)
        scaled = np.where(flat, level * length, rising)
        return np.maximum(scaled, 0.0)[:, None] * sigma


def _transform(mi, matrix: np.ndarray):
    return mi.ScalarTransform4f(np.asarray(matrix, np.float64).tolist())


def _affine(rotation: np.ndarray, scale, translation) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, np.float64) @ np.diag(np.asarray(scale, np.float64))
    m[:3, 3] = translation
    return m


def _material(mi, scene: Scene, name: str, repeat_u: float, repeat_v: float, two_sided: bool) -> dict:
    texture = load_texture(scene.textures[name]).levels[0]
    bitmap = mi.Bitmap(np.ascontiguousarray(texture, np.float32))  # linear albedo, as the ray caster reads it
    bsdf = {"type": "diffuse", "reflectance": {
        "type": "bitmap", "bitmap": bitmap, "filter_type": "bilinear", "wrap_mode": "repeat",
        "to_uv": mi.ScalarTransform4f().scale([float(repeat_u), float(repeat_v), 1.0])}}
    return {"type": "twosided", "bsdf": bsdf} if two_sided else bsdf


def _shapes(mi, scene: Scene) -> dict[str, dict]:
    """Mitsuba shapes with exactly the geometry `scene.cast` intersects, textured by the scene's textures."""
    shapes = {}
    for i, prim in enumerate(scene.primitives):
        tile = prim.material.scale
        if isinstance(prim, GroundPlane):  # rectangle: [-1, 1]² in z = 0, normal +z, uv over the whole of it
            shape = {"type": "rectangle", "to_world": _transform(mi, _affine(np.eye(3), (prim.half, prim.half, 1), (0, 0, 0))),
                     "bsdf": _material(mi, scene, prim.material.texture, 2 * prim.half / tile, 2 * prim.half / tile, False)}
        elif isinstance(prim, Sphere):
            r = prim.radius
            shape = {"type": "sphere", "center": list(prim.center), "radius": r,
                     "bsdf": _material(mi, scene, prim.material.texture, 2 * math.pi * r / tile, math.pi * r / tile, False)}
        elif isinstance(prim, Box):  # cube: [-1, 1]³, uv [0, 1]² per face
            center, rotation, half = prim._frame()
            repeat = 2 * float(np.mean(half)) / tile
            shape = {"type": "cube", "to_world": _transform(mi, _affine(rotation, half, center)),
                     "bsdf": _material(mi, scene, prim.material.texture, repeat, repeat, False)}
        elif isinstance(prim, UprightPlane):  # a rectangle turned upright: local x along the plane, y up, z its normal
            origin, normal, tangent = prim._frame()
            rotation = np.stack([tangent, [0.0, 0.0, 1.0], normal], axis=1)
            center = origin + np.array([0.0, 0.0, prim.base + prim.height / 2])
            shape = {"type": "rectangle",
                     "to_world": _transform(mi, _affine(rotation, (prim.width / 2, prim.height / 2, 1), center)),
                     "bsdf": _material(mi, scene, prim.material.texture, prim.width / tile, prim.height / tile, True)}
        else:
            raise TypeError(f"no Mitsuba shape for {type(prim).__name__}")
        shapes[f"shape_{i:02d}"] = shape
    return shapes


def _sensor(mi, camera: Camera, spp: int, medium: bool) -> dict:
    """A perspective sensor at ``camera``'s pose. Mitsuba's camera frame is x left, y up, z forward, so its
    to_world is the OpenCV camera-to-world rotation with the x and y axes negated."""
    to_world = np.eye(4)
    to_world[:3, :3] = camera.R.T @ np.diag([-1.0, -1.0, 1.0])
    to_world[:3, 3] = camera.center
    if not (abs(camera.cx - camera.width / 2) < 1e-9 and abs(camera.cy - camera.height / 2) < 1e-9
            and abs(camera.fx - camera.fy) < 1e-9):
        raise ValueError("the Mitsuba sensor takes centred square-pixel pinhole cameras")
    sensor = {"type": "perspective", "fov_axis": "x",
              "fov": math.degrees(2 * math.atan(camera.width / (2 * camera.fx))),
              "to_world": _transform(mi, to_world),
              "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height,
                       "rfilter": {"type": "box"}, "pixel_format": "rgb"},
              "sampler": {"type": "independent", "sample_count": int(spp)}}
    if medium:
        sensor["medium"] = {"type": "ref", "id": "medium"}
    return sensor


@dataclass(frozen=True)
class PhysicalLighting:
    sun_dir: Vec3  # unit, toward the sun
    sun_color: Vec3  # radiance of a white Lambertian surface facing the sun (irradiance π × this)
    sky: Vec3  # fog / clear: radiance of the sky in every direction; water: the down-welling radiance


def _medium_dict(mi, medium: PhysicalMedium) -> dict:
    phase = {"type": "hg", "g": float(medium.hg_g)}
    albedo = {"type": "rgb", "value": [float(a) for a in medium.albedo]}
    if medium.graded:
        values = medium.node_values().astype(np.float32).reshape(-1, 1, 1, 1)  # [z, y, x, 1]
        span = (2 * medium.box_half, 2 * medium.box_half, medium.top - medium.z_min)
        to_world = _affine(np.eye(3), span, (-medium.box_half, -medium.box_half, medium.z_min))
        return {"type": "heterogeneous", "phase": phase, "albedo": albedo, "scale": float(medium.sigma[0]),
                "sigma_t": {"type": "gridvolume", "grid": mi.VolumeGrid(values), "filter_type": "trilinear",
                            "to_world": _transform(mi, to_world)}}
    return {"type": "homogeneous", "phase": phase, "albedo": albedo,
            "sigma_t": {"type": "rgb", "value": [float(s) for s in medium.sigma]}}


def scene_dict(mi, scene: Scene, lighting: PhysicalLighting, medium: PhysicalMedium, cameras: list[Camera],
               spp: int, max_depth: int, camera_in_medium: bool) -> dict:
    """The Mitsuba scene: shapes, lights, the medium in a box around everything, one sensor per camera."""
    out: dict = {"type": "scene", "integrator": {"type": "volpath", "max_depth": int(max_depth), "rr_depth": 8}}
    shapes = _shapes(mi, scene)
    in_medium = medium.kind != "clear"
    if in_medium:
        out["medium"] = _medium_dict(mi, medium)
        for shape in shapes.values():  # every path leaving a surface starts in the medium
            shape["exterior"] = {"type": "ref", "id": "medium"}
        center = (0.0, 0.0, (medium.top + medium.z_min) / 2)
        half = (medium.box_half, medium.box_half, (medium.top - medium.z_min) / 2)
        out["medium_box"] = {"type": "cube", "to_world": _transform(mi, _affine(np.eye(3), half, center)),
                             "bsdf": {"type": "null"}, "interior": {"type": "ref", "id": "medium"}}
    out.update(shapes)
    sun = np.asarray(lighting.sun_dir, np.float64)
    sun = sun / np.linalg.norm(sun)
    if max(lighting.sun_color) > 0:
        out["sun"] = {"type": "directional", "direction": [float(x) for x in -sun],
                      "irradiance": {"type": "rgb", "value": [math.pi * float(c) for c in lighting.sun_color]}}
    if max(lighting.sky) > 0:
        radiance = {"type": "rgb", "value": [float(c) for c in lighting.sky]}
        if medium.kind == "water":  # down-welling light through the water surface, which closes the box
            size = medium.box_half
            down = _affine(np.diag([1.0, -1.0, -1.0]), (size, size, 1), (0.0, 0.0, medium.top - 1e-3))
            # a null interface: the sun passes through it, and a camera ray looking up sees its radiance
            out["surface_light"] = {"type": "rectangle", "to_world": _transform(mi, down), "bsdf": {"type": "null"},
                                    "emitter": {"type": "area", "radiance": radiance},
                                    "exterior": {"type": "ref", "id": "medium"}}
        else:
            out["sky"] = {"type": "constant", "radiance": radiance}
    for i, cam in enumerate(cameras):
        out[f"sensor_{i:04d}"] = _sensor(mi, cam, spp, medium=in_medium and camera_in_medium)
    return out


class PhysicalRenderer:
    """Both Mitsuba scenes of one synthetic scene (sensors in the medium, and without it), loaded once."""

    def __init__(self, scene: Scene, lighting: PhysicalLighting, medium: PhysicalMedium, cameras: list[Camera],
                 spp: int, max_depth: int, seed: int):
        self.mi = load_mitsuba()
        self.scene, self.medium, self.cameras = scene, medium, cameras
        self.seed, self.spp = int(seed), int(spp)
        self.observed_scene = self.mi.load_dict(scene_dict(self.mi, scene, lighting, medium, cameras, spp,
                                                           max_depth, camera_in_medium=True))
        self.clean_scene = (self.observed_scene if medium.kind == "clear" else
                            self.mi.load_dict(scene_dict(self.mi, scene, lighting, medium, cameras, spp, max_depth,
                                                         camera_in_medium=False)))

    def _render(self, which, index: int, salt: int) -> np.ndarray:
        image = self.mi.render(which, sensor=index, seed=(self.seed * 1_000_003 + 2 * index + salt) % (2 ** 31))
        return np.asarray(image, np.float32)[..., :3]

    def render_view(self, index: int) -> ViewRender:
        camera = self.cameras[index]
        observed = self._render(self.observed_scene, index, 0)
        clean = observed if self.medium.kind == "clear" else self._render(self.clean_scene, index, 1)
        directions, z_per_unit = camera.pixel_rays()
        hit_t, _ = cast(self.scene, camera.center, directions)
        depth = np.where(np.isfinite(hit_t), hit_t * z_per_unit, np.inf)
        trans = np.exp(-self.medium.optical_depth(camera.center, directions, hit_t))
        shape = (camera.height, camera.width)
        trans = trans.reshape(*shape, 3).astype(np.float32)
        return ViewRender(observed=observed, clean=clean, depth=depth.reshape(shape).astype(np.float32),
                          transmittance=trans, inscatter=(observed - clean * trans).astype(np.float32))


def physical_medium(preset: str, params: dict, ground_half: float, camera_top: float) -> PhysicalMedium:
    """The medium of ``synth --renderer mitsuba`` from its resolved options. The box reaches 1 unit beyond
    the ground; fog rises to where a graded fog has thinned 1000-fold (or to half ``far`` for a homogeneous
    one), water to 2 units above the highest camera, its surface."""
    half = ground_half + 1.0
    if preset == "clear":
        return PhysicalMedium("clear", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0, None, half, camera_top + 2.0)
    albedo = tuple(float(a) for a in params["albedo"])
    if preset == "fog":
        height = params.get("height_scale")
        top = max(camera_top + 2.0, height * math.log(1000.0) if height else float(params["far"]) / 2)
        sigma = float(params["density"])
        return PhysicalMedium("fog", (sigma,) * 3, albedo, float(params["hg_g"]),
                              float(height) if height else None, half, top)
    return PhysicalMedium("water", tuple(float(b) for b in params["beta_d"]), albedo, float(params["hg_g"]), None,
                          half, camera_top + 2.0)


def mitsuba_source(preset: str, params: dict, cameras: list[Camera], lighting: PhysicalLighting, ground_half: float,
                   *, spp: int, max_depth: int, seed: int, num_points: int):
    """`synth --renderer mitsuba`: the default scene and arc cameras rendered by Mitsuba, as a SceneSource."""
    from .colmap_text import track_points
    from .render import SceneSource
    from .scene import default_scene

    scene = default_scene(ground_half)
    top = max(float(c.center[2]) for c in cameras)
    medium = physical_medium(preset, params, ground_half, top)
    renderer = PhysicalRenderer(scene, lighting, medium, cameras, spp, max_depth, seed)
    record = {"preset": preset, "renderer": "mitsuba", "airlight": None,
              **{k: (list(v) if isinstance(v, tuple) else v) for k, v in params.items()},
              "box": {"half": medium.box_half, "z_min": medium.z_min, "top": medium.top},
              "lights": {"sun_dir": list(lighting.sun_dir), "sun_color": list(lighting.sun_color),
                         "sky": list(lighting.sky)},
              "transmission": {"clear": "1 everywhere",
                               "fog": "exp(-integral of sigma_t along the camera ray to the surface, or to the "
                                      "medium box for background rays)",
                               "underwater": "exp(-sigma_t * range) per channel, to the surface or to the box"}[preset]}
    return SceneSource(
        label=f"synth {preset} (mitsuba, {spp} spp)", cameras=cameras, render=renderer.render_view,
        points=lambda depths, cleans: track_points(scene, cameras, depths, cleans, np.random.default_rng(seed),
                                                   num_points),
        medium_record=record, scene_center=list(scene.center), scene_radius=scene.radius, scene=scene.describe(),
        veil_airlight=preset != "clear")
