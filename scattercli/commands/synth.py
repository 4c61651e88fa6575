"""`scatter-recon synth OUT`: a synthetic scene in fog or water, with ground truth."""

from __future__ import annotations

from pathlib import Path

import click

from scattercli.options import overwrite_opt, seed_opt


def _floats(name: str, text: str | None, count: int) -> tuple[float, ...] | None:
    from pipelines.common.errors import UserError

    if text is None:
        return None
    try:
        values = tuple(float(x) for x in text.split(","))
    except ValueError:
        values = ()
    if len(values) != count:
        raise UserError(f"--{name} takes {count} comma-separated numbers (got '{text}')")
    return values


def _size(text: str) -> tuple[int, int]:
    from pipelines.common.errors import UserError

    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise UserError(f"--size must look like WxH, e.g. 200x150 (got '{text}')") from None
    return w, h


@click.command("synth")
@click.argument("out", type=click.Path(path_type=Path), metavar="OUT")
@click.option("--preset", default="fog", show_default=True, help="Medium: clear, fog or underwater.")
@click.option("--views", type=int, default=24, show_default=True,
              help="Number of cameras (--over: this many of the capture's photos, evenly by name; 0: all).")
@click.option("--size", default=None, help="Image size WxH in pixels [200x150; --over: the run's size].")
@click.option("--fov", type=float, default=60.0, show_default=True, help="Horizontal field of view, degrees.")
@click.option("--orbit-radius", type=float, default=6.0, show_default=True, help="Camera distance from --look-at (horizontal).")
@click.option("--orbit-height", type=float, default=3.2, show_default=True, help="Camera height above the ground.")
@click.option("--arc", type=float, default=100.0, show_default=True, help="Degrees spanned by the cameras (360: full orbit).")
@click.option("--arc-center", type=float, default=-90.0, show_default=True, help="Azimuth of the middle camera, degrees.")
@click.option("--height-wobble", type=float, default=0.4, show_default=True, help="± smooth variation of the camera height.")
@click.option("--look-at", default="0,0.5,0.3", show_default=True, help="Point the cameras look at, x,y,z.")
@click.option("--sun-dir", default="0.3,0.6,0.75", show_default=True, help="Direction toward the sun, x,y,z.")
@click.option("--sun-color", default="0.65,0.63,0.6", show_default=True, help="Sun radiance r,g,b.")
@click.option("--ambient", default="0.33,0.35,0.38", show_default=True, help="Ambient light on surfaces r,g,b.")
@click.option("--sky", default="0.62,0.72,0.86", show_default=True, help="Clean radiance of rays that hit nothing r,g,b.")
@click.option("--ground-half", type=float, default=7.0, show_default=True,
              help="The ground plane reaches this far from the scene centre (farther: more ground deep in the medium).")
@click.option("--density", type=float, default=None, help="Fog extinction σ0 at the ground, per unit [preset: 0.06].")
@click.option("--height-scale", type=float, default=None, help="Fog height scale H [2.0].")
@click.option("--airlight", default=None, help="Fog airlight A, r,g,b [0.72,0.75,0.8].")
@click.option("--beta-d", default=None, help="Water attenuation β_D, r,g,b [0.25,0.09,0.07].")
@click.option("--beta-b", default=None, help="Water back-scatter β_B, r,g,b [0.3,0.15,0.12].")
@click.option("--veil", default=None, help="Water veiling light B, r,g,b [0.05,0.22,0.3].")
@click.option("--sun-scatter", type=float, default=None, help="Weight of single-scattered sunlight, 0 = off [fog 2.0, water 0.05].")
@click.option("--phase", default=None, help="Phase function: hg or sggx [hg].")
@click.option("--hg-g", type=float, default=None, help="Henyey–Greenstein g [fog 0.6, water 0.8].")
@click.option("--sggx", default=None, help="SGGX matrix S11,S22,S33,S12,S13,S23 [1,1,0.3,0,0,0].")
@click.option("--march-steps", type=int, default=None, help="Fog: samples per ray for the sun term [32].")
@click.option("--far", type=float, default=None, help="Fog: far bound of background rays [40].")
@click.option("--gt", default="all", show_default=True, help="all, or test: gt depth/transmission only for every 8th view.")
@click.option("--inscatter", is_flag=True,
              help="Also write gt/inscatter/ (S = I − J t), so that (I − S) / t inverts a photo with the true medium.")
@click.option("--num-points", type=int, default=1500, show_default=True, help="Tracked surface points in sparse/0.")
@seed_opt
@click.option("--noise-std", type=float, default=0.0, show_default=True, help="Gaussian sensor noise std on images/ (0–1 units).")
@click.option("--noise-seed", type=int, default=0, show_default=True, help="Seed of the sensor noise (changes images/ only).")
@click.option("--exposure-jitter", type=float, default=0.0, show_default=True,
              help="Per-view RGB gain exp(N(0, S²)) on images/ only, as exposure and white balance change "
                   "between photos; the gains go to gt/exposure.json.")
@click.option("--chunk", type=int, default=32768, show_default=True, help="Rays per batch (memory only).")
@click.option("--renderer", default="raycast", show_default=True,
              help="raycast (this project's single-scattering ray caster) or mitsuba (Mitsuba 3's volumetric path "
                   "tracer: multiple scattering, a sun and a sky; needs the bench extra).")
@click.option("--albedo", default=None,
              help="mitsuba: the medium's single-scattering albedo r,g,b [fog 0.9,0.9,0.9; water 0.5,0.75,0.8].")
@click.option("--spp", type=int, default=256, show_default=True, help="mitsuba: samples per pixel.")
@click.option("--max-depth", type=int, default=32, show_default=True,
              help="mitsuba: longest light path (scattering events and bounces).")
@click.option("--over", type=click.Path(path_type=Path), default=None, metavar="WORK",
              help="Lay the medium on the real photos of a calibrated clear capture, with the depth of a run "
                   "trained on them (--run); the clean truth is the photo.")
@click.option("--run", "run", default=None, help="--over: the train run whose depth lays the medium [the newest].")
@click.option("--transmission", type=float, default=None,
              help="--over: set the extinction so that the median pixel keeps this transmittance [fog: 0.35].")
@click.option("--encoding", type=click.Choice(["linear", "srgb"]), default=None,
              help="How images/ and gt/clean/ store the light the scene is rendered in: linear (the values as "
                   "they are) or srgb (encoded as a camera writes a photo); recorded in metadata.json, which "
                   "calibrate reads [linear; --over: the capture's encoding].")
@overwrite_opt
def command(out: Path, **opts) -> None:
    """Render a synthetic scene seen through fog or water into OUT, with its ground truth.

    OUT gets images/ (the photos), sparse/0/ (a COLMAP text model with the true poses and exact
    tracks), gt/ (clean radiance, z-depth, transmittance, medium.json) and metadata.json. Medium
    options left out take the preset's value (in brackets); all are recorded in gt/medium.json.
    The same arguments give byte-identical files.

    --renderer mitsuba renders the same objects with Mitsuba 3's path tracer (an independent renderer's
    physics); --over WORK lays a known medium on a real clear capture instead, with a run's depth.

    \b
    Example:
      scatter-recon synth scenes/fog --preset fog --views 24 --size 200x150
      scatter-recon calibrate scenes/fog/images -o work/
      scatter-recon synth scenes/mi-fog --renderer mitsuba --density 0.1 --height-scale 2.5 --spp 256
      scatter-recon synth scenes/beer-fog --over work/beer --run 3dgs --preset fog --transmission 0.35
    """
    from pipelines.synthesize import SynthConfig, run

    vectors = {"look_at": 3, "sun_dir": 3, "sun_color": 3, "ambient": 3, "sky": 3, "airlight": 3,
               "beta_d": 3, "beta_b": 3, "veil": 3, "sggx": 6, "albedo": 3}
    for key, count in vectors.items():
        opts[key] = _floats(key.replace("_", "-"), opts[key], count)
    opts["size"] = _size(opts["size"]) if opts["size"] is not None else None
    opts["renderer"] = opts["renderer"].lower()
    opts["preset"] = opts["preset"].lower()
    result = run(SynthConfig(out=out, **opts))
    click.echo(str(result))
