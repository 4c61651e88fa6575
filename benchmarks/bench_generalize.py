"""Does the medium come off scenes nobody tuned it on? Three families of scenes, 3dgs against hybrid on each,
the oracle and the ceiling, median and worst per family.

    .venv/bin/python benchmarks/bench_generalize.py --ceiling              # every family (~3 h on 2 cores)
    .venv/bin/python benchmarks/bench_generalize.py --families mitsuba,real --models hybrid --reuse 3dgs,ceiling
    .venv/bin/python benchmarks/bench_generalize.py --scenes fog-dark-sky,water-murky --models hybrid
    .venv/bin/python benchmarks/bench_generalize.py --full              # the record: 320×240, 30 views, 3000 steps
    .venv/bin/python benchmarks/bench_generalize.py --train-args "--medium-tv 0"   # a change, on every scene
    .venv/bin/python benchmarks/bench_generalize.py --jitter 0.1 --models hybrid --tag affine \
        --train-args "--appearance affine"          # photos of changing exposure, runs kept as hybrid-affine
    .venv/bin/python benchmarks/bench_generalize.py --encodings srgb  # every scene as a camera writes it only

A setting tuned on the scenes of one renderer is tuned to that renderer, so every default is judged on
three families at once (``FAMILY``):

- ``synth``: this project's own ray caster (`synth`): fog from light (extinction 0.03 at the ground) to
  dense (0.2), homogeneous and height-dependent (scale height 1 to 5), sun in-scatter from none to strong
  with Henyey–Greenstein g from 0.3 to 0.8, a sky with its own clean radiance and one with none, cameras
  near and far, water from clear to murky, clear air, sensor noise and other seeds;
- ``mitsuba``: the same objects rendered by Mitsuba 3's volumetric path tracer (`synth --renderer
  mitsuba`: multiple scattering, HG phase, a directional sun and a sky, fog homogeneous and graded, water
  lit from above), an independent renderer's physics, none of whose light transport the model shares;
- ``real``: real photos of a clear capture (``../shared/data/beer``, 71 photos, its COLMAP model imported)
  under a known medium (`synth --over`, with the depth of a 3dgs run trained once on all of them).

Each family is judged in both encodings (``--encodings linear,srgb``, SPEC §1a): every source renders (or,
for the real family, lays its medium on) in linear light, and the scene's files hold that light as it is
(``linear``) or sRGB-encoded as a camera writes a photo (``srgb``; `synth --encoding srgb`). The workspace
reads the encoding from the scene's metadata.json; the summaries are per family, kind and encoding.

Each scene is made once and cached under ``--cache`` with its poses imported and seeded; changed
settings make it again (the real family's capture and its depth run are cached too).

For every scene each model trains with the same poses, steps and seed (``--force``: the code may have
changed since the cached run) and is scored by `eval --gt`: test PSNR on the foggy photos, clean PSNR on the
surfaces (pixels whose true depth is finite) and on the surfaces the photos still show (true
transmission above 0.3), depth AbsRel, the airlight (veiling light) error, training time. The oracle is
the test photos inverted with the true medium, (I − S) / t, scored the same way: what a perfect method
could recover from those 8-bit photos. One JSON line per scene, then one summary line per family and kind
of scene (median and worst) with the goals of issue 33 checked.

``--ceiling`` also trains 3dgs on the scene's clean images (gt/clean, the same poses, seed points, steps and
seed) and scores it the same way: what this backbone reproduces of the clean image when it has no medium to
take off at all. The oracle gap then splits into the backbone's own part (oracle − ceiling), which no
medium model can close at these sizes and steps, and the medium's part (ceiling − hybrid).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "scattercli"]

# name -> (kind, synth options beyond the mode's size and views). Nothing here is a sample's setting.
SCENES: dict[str, tuple[str, dict[str, object]]] = {
    "fog-light": ("fog", {"density": 0.03, "height-scale": 2.0, "sun-scatter": 2.0, "hg-g": 0.6}),
    "fog-homogeneous": ("fog", {"density": 0.1, "height-scale": 1000.0, "sun-scatter": 0.0,
                                "airlight": "0.8,0.8,0.82"}),
    "fog-low-strong-sun": ("fog", {"density": 0.08, "height-scale": 1.0, "sun-scatter": 4.0, "hg-g": 0.8}),
    "fog-high-weak-sun": ("fog", {"density": 0.1, "height-scale": 5.0, "sun-scatter": 1.0, "hg-g": 0.3,
                                  "airlight": "0.6,0.65,0.7"}),
    # like the hidden scene that failed: a sky of no radiance of its own, ground to about twice the distance
    "fog-dark-sky": ("fog", {"density": 0.12, "height-scale": 2.5, "sun-scatter": 2.0, "hg-g": 0.7,
                             "sky": "0,0,0", "ground-half": 14.0}),
    "fog-far-ground": ("fog", {"density": 0.06, "height-scale": 3.0, "orbit-radius": 9.0, "ground-half": 20.0,
                               "seed": 1}),
    "fog-near-dense": ("fog", {"density": 0.2, "height-scale": 3.0, "orbit-radius": 4.5, "noise-std": 0.01,
                               "noise-seed": 2}),
    "fog-noisy": ("fog", {"density": 0.08, "height-scale": 2.0, "noise-std": 0.02, "noise-seed": 3, "seed": 2,
                          "sky": "0.5,0.55,0.6"}),
    "water-clear": ("water", {"beta-d": "0.08,0.04,0.03", "beta-b": "0.1,0.05,0.04"}),
    "water-murky": ("water", {"beta-d": "0.5,0.2,0.15", "beta-b": "0.55,0.3,0.2", "veil": "0.1,0.3,0.35"}),
    "water-green": ("water", {"beta-d": "0.3,0.12,0.08", "beta-b": "0.25,0.11,0.07", "veil": "0.05,0.25,0.2",
                              "seed": 3}),
    "water-far-noisy": ("water", {"beta-d": "0.2,0.09,0.06", "beta-b": "0.22,0.12,0.09", "orbit-radius": 8.0,
                                  "ground-half": 16.0, "noise-std": 0.01, "noise-seed": 4}),
    "clear": ("clear", {}),
    "clear-far": ("clear", {"orbit-radius": 8.5, "ground-half": 16.0, "seed": 4}),
}
# Mitsuba 3 (synth --renderer mitsuba): the airlight, the veil and the sun's in-scatter come out of the
# albedo, the phase function and the lights. Fog: sky light from every direction and a sun; water: light
# from above only (a down-welling surface and a sun near the zenith), the sides of the water dark.
MITSUBA = {"renderer": "mitsuba", "spp": 256}
WATER_LIGHT = {"sun-dir": "0.15,0.2,0.97", "sun-color": "0.9,0.95,0.95", "sky": "1.2,1.3,1.3"}
SCENES.update({
    "mi-fog-light": ("fog", {**MITSUBA, "density": 0.03, "sun-color": "1.2,1.15,1.05", "sky": "0.7,0.8,0.95"}),
    "mi-fog-overcast": ("fog", {**MITSUBA, "density": 0.1, "sun-color": "0,0,0", "sky": "1.0,1.0,1.02"}),
    "mi-fog-dense": ("fog", {**MITSUBA, "density": 0.2, "sun-color": "0.8,0.78,0.75", "sky": "0.8,0.85,0.9"}),
    "mi-fog-graded": ("fog", {**MITSUBA, "density": 0.15, "height-scale": 2.5, "sun-color": "1.3,1.25,1.15",
                              "sky": "0.6,0.7,0.85"}),
    # like the hidden scene that failed: graded fog, a sun ahead of the cameras, a sky of no radiance
    "mi-fog-dark-sky": ("fog", {**MITSUBA, "density": 0.12, "height-scale": 2.5, "sun-dir": "0,0.8,0.6",
                                "sun-color": "2.2,2.1,2.0", "sky": "0,0,0", "ground-half": 14.0}),
    "mi-fog-low-sun": ("fog", {**MITSUBA, "density": 0.08, "hg-g": 0.85, "sun-dir": "0.2,0.9,0.4",
                               "sun-color": "2.0,1.85,1.6", "sky": "0.45,0.55,0.7", "albedo": "0.95,0.95,0.95"}),
    "mi-water-clear": ("water", {**MITSUBA, **WATER_LIGHT, "beta-d": "0.12,0.06,0.05", "albedo": "0.6,0.8,0.85"}),
    "mi-water-murky": ("water", {**MITSUBA, **WATER_LIGHT, "beta-d": "0.5,0.25,0.2", "albedo": "0.7,0.85,0.85"}),
    "mi-water-green": ("water", {**MITSUBA, **WATER_LIGHT, "beta-d": "0.3,0.12,0.1", "albedo": "0.5,0.85,0.7"}),
    "mi-water-far": ("water", {**MITSUBA, **WATER_LIGHT, "beta-d": "0.2,0.09,0.07", "albedo": "0.6,0.8,0.8",
                               "orbit-radius": 8.0, "ground-half": 16.0, "seed": 1}),
})
# Real photos under a known medium (synth --over): the capture, the medium, how many of its photos
REAL = {"capture": "beer", "views": 20}
SCENES.update({
    "real-fog": ("fog", {**REAL, "preset": "fog", "transmission": 0.35, "airlight": "0.8,0.8,0.84",
                         "noise-std": 0.005}),
    "real-fog-dense": ("fog", {**REAL, "preset": "fog", "transmission": 0.2, "airlight": "0.7,0.72,0.75",
                               "noise-std": 0.005, "noise-seed": 1}),
    "real-water": ("water", {**REAL, "preset": "underwater", "transmission": 0.35, "beta-d": "0.3,0.12,0.08",
                             "beta-b": "0.25,0.11,0.07", "veil": "0.05,0.35,0.45", "noise-std": 0.005}),
})
FAMILIES = ("synth", "mitsuba", "real")


def family(name: str) -> str:
    options = SCENES[name][1]
    return "real" if "capture" in options else "mitsuba" if options.get("renderer") == "mitsuba" else "synth"


# the captures the real family is made from: their photos, COLMAP model, and the depth run's settings
CAPTURES = {"beer": {"images": REPO.parent / "shared" / "data" / "beer" / "images",
                     "sparse": REPO.parent / "shared" / "data" / "beer" / "sparse" / "0",
                     "downscale": 4, "steps": 3000}}
MODES = {  # views, size, steps
    "sweep": (20, "160x120", 1000),
    "full": (30, "320x240", 3000),
}
PRESET = {"fog": "fog", "water": "underwater", "clear": "clear"}


def _cli(*args: str, quiet: bool = True) -> None:
    subprocess.run([*CLI, *(["-q"] if quiet else []), *args], cwd=REPO, check=True)


def make_capture(cache: Path, name: str) -> Path:
    """The workspace of a clear capture (its COLMAP model imported, seeded) with a 3dgs run "depth"
    trained on every photo: what synth --over lays a medium on. Made once."""
    spec = CAPTURES[name]
    if not Path(spec["images"]).is_dir():
        raise SystemExit(f"bench_generalize: the real family needs {spec['images']} (../shared/data)")
    work = cache / f"capture-{name}"
    _cli("calibrate", str(spec["images"]), "-o", str(work), "--colmap", str(spec["sparse"]))
    _cli("seed", str(work))
    _cli("train", str(work), "--model", "3dgs", "--run", "depth", "--max-steps", str(spec["steps"]), "--seed", "0",
         "--downscale", str(spec["downscale"]), "--eval-every", "0", "--checkpoint-every", str(spec["steps"]))
    return work


ENCODINGS = ("linear", "srgb")


def scene_encoding(scene: Path) -> str:
    """The encoding a scene's files hold its light in (`dataset.read_encoding` of its metadata.json)."""
    sys.path.insert(0, str(REPO))
    from pipelines.scene.dataset import read_encoding

    return read_encoding(scene)[0]


def make_scene(cache: Path, name: str, mode: str, more: dict[str, object] | None = None,
               encoding: str = "linear") -> tuple[Path, Path]:
    """(scene folder, its workspace with calibrate and seed done), made once per settings; ``more``: synth
    options on top of the scene's own (e.g. exposure-jitter); ``encoding``: how its files hold the light
    (linear scenes keep the cache folder they had before encodings existed)."""
    kind, options = SCENES[name]
    views, size, _ = MODES[mode]
    options = {**options, **(more or {})}
    if encoding != "linear" or "capture" in options:  # --over's default is the capture's encoding: say it
        options["encoding"] = encoding
    if "capture" in options:  # real photos: the capture's size and the views the scene names
        capture = make_capture(cache, str(options.pop("capture")))
        args = ["--over", str(capture), "--run", "depth", "--gt", "test", "--inscatter",
                *(part for key, value in options.items() for part in (f"--{key}", str(value)))]
    else:
        args = ["--preset", PRESET[kind], "--views", str(views), "--size", size, "--gt", "test", "--inscatter",
                *(part for key, value in options.items() for part in (f"--{key}", str(value)))]
    digest = hashlib.sha256(" ".join(args).encode()).hexdigest()[:10]
    scene, work = cache / f"{name}-{mode}-{digest}" / "scene", cache / f"{name}-{mode}-{digest}" / "work"
    if not (scene / "metadata.json").exists():
        _cli("synth", str(scene), *args, "--overwrite")
    _cli("calibrate", str(scene / "images"), "-o", str(work), "--colmap", str(scene / "sparse" / "0"))
    _cli("seed", str(work))
    return scene, work


def recoloured_model(sparse: Path, images: Path, out: Path) -> Path:
    """A copy of the COLMAP model ``sparse`` whose points take the colour of ``images`` as SfM on those photos
    would give it (`synthesize.photo_colours`: the mean over each point's observations)."""
    import cv2
    import numpy as np

    sys.path.insert(0, str(REPO))
    from pipelines.scene.colmap import read_model
    from pipelines.synth.colmap_text import TrackedPoint
    from pipelines.synthesize import photo_colours

    rec = read_model(sparse)
    ids = sorted(rec.images)
    photos = [cv2.imread(str(images / rec.images[i].name))[..., ::-1] for i in ids]
    view = {image_id: k for k, image_id in enumerate(ids)}
    point_ids = sorted(rec.points3D)
    points = []
    for pid in point_ids:
        track = []
        for element in rec.points3D[pid].track.elements:
            x, y = rec.images[element.image_id].points2D[element.point2D_idx].xy
            track.append((view[element.image_id], float(x), float(y)))
        points.append(TrackedPoint(xyz=rec.points3D[pid].xyz, color=(0, 0, 0), track=tuple(track)))
    for pid, point in zip(point_ids, photo_colours(points, photos)):
        rec.points3D[pid].color = np.asarray(point.color, np.uint8)
    out.mkdir(parents=True, exist_ok=True)
    rec.write_text(str(out))
    return out


def jittered_workspace(scene: Path, work: Path, sigma: float, seed: int = 0) -> Path:
    """A workspace whose photos are the scene's times a per-view RGB gain exp(N(0, sigma²)) (clipped, 8-bit;
    `synth --exposure-jitter`'s model, put on any family's photos after the fact), with the same poses and
    points, the points coloured by the jittered photos; the gains in ``jitter-S-SEED/exposure.json`` beside ``work``."""
    import cv2
    import numpy as np

    sys.path.insert(0, str(REPO))
    from pipelines.io.encoding import decode, encode

    base = work.parent / f"jitter-{sigma:g}-{seed}"
    images = base / "images"
    if not (base / "exposure.json").exists():
        images.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(seed)
        gains = {}
        for path in sorted((scene / "images").iterdir()):
            gain = np.exp(rng.normal(0.0, sigma, 3))
            photo = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64) / 255.0
            encoding = scene_encoding(scene)  # a camera's gain acts on linear light
            lifted = encode(np.clip(decode(photo, encoding) * gain, 0, 1), encoding)
            cv2.imwrite(str(images / path.name), np.round(lifted * 255).astype(np.uint8)[..., ::-1].copy())
            gains[path.name] = [float(g) for g in gain]
        (base / "exposure.json").write_text(json.dumps({"sigma": sigma, "seed": seed, "gains": gains}))
    sparse = recoloured_model(scene / "sparse" / "0", images, base / "sparse")
    jittered = base / "work"
    _cli("calibrate", str(images), "-o", str(jittered), "--colmap", str(sparse), "--encoding", scene_encoding(scene))
    _cli("seed", str(jittered))
    return jittered


def clean_workspace(scene: Path, work: Path) -> Path:
    """A workspace whose photos are the scene's clean images (gt/clean), with the same poses and points, the
    points coloured by the clean images (as SfM on them would colour them; the scene's own points carry the
    foggy photos' colours)."""
    clean = work.parent / "work-clean"
    sparse = recoloured_model(scene / "sparse" / "0", scene / "gt" / "clean", work.parent / "sparse-clean")
    _cli("calibrate", str(scene / "gt" / "clean"), "-o", str(clean), "--colmap", str(sparse),
         "--encoding", scene_encoding(scene))  # gt/clean is written as the photos are
    _cli("seed", str(clean))
    return clean


def medium_against_truth(learned: dict, scene: Path) -> dict[str, object]:
    """What the run's medium.json says against the scene's truth (gt/medium.json and the synth settings in
    metadata.json): the sun's direction (degrees off), the phase's g, the airlight, the mean extinction of the
    direct signal and the height falloff (per world unit; the truth's is 1 / the fog's scale height)."""
    import math

    truth = json.loads((scene / "gt" / "medium.json").read_text()) if (scene / "gt" / "medium.json").exists() else {}
    config = json.loads((scene / "metadata.json").read_text()).get("config", {})
    out: dict[str, object] = {}
    sun_true = (truth.get("lights") or {}).get("sun_dir") or truth.get("sun_dir") or config.get("sun_dir")
    sun_colour = (truth.get("lights") or {}).get("sun_color") or truth.get("sun_color") or config.get("sun_color")
    no_sun = truth.get("sun_scatter") == 0 or (sun_colour is not None and not any(sun_colour))
    sun = learned.get("sun_direction")
    if sun and sun_true and not no_sun:  # a scene without a sun has no direction to find
        dot = sum(a * b for a, b in zip(sun, sun_true)) / (math.dist(sun, [0, 0, 0]) * math.dist(sun_true, [0, 0, 0]))
        out["sun_dir_err_deg"] = round(math.degrees(math.acos(max(-1.0, min(1.0, dot)))), 1)
    phase = learned.get("phase") or {}
    out["phase"] = {"kind": phase.get("kind"), "weight": phase.get("weight"), "g": phase.get("g"),
                    "g_true": truth.get("hg_g")}
    out["airlight"] = learned.get("airlight")
    out["airlight_true"] = truth.get("airlight") or truth.get("veil")
    out["sigma"] = learned.get("mean_sigma_direct")
    out["sigma_true"] = next((truth[k] for k in ("beta_d", "sigma", "density") if truth.get(k) is not None), None)
    out["veil_ratio"] = learned.get("veil_ratio")
    out["height_rate"] = learned.get("height_rate")
    scale = truth.get("height_scale")
    out["height_rate_true"] = (0.0 if not scale or scale >= 1000 else round(1.0 / scale, 4)) if "density" in truth else None
    return out


def train_and_score(scene: Path, work: Path, kind: str, model: str, steps: int, seed: int, extra: list[str],
                    reuse: bool, run: str | None = None) -> dict[str, object]:
    medium = [] if model in ("3dgs", "nerf") else ["--medium", "water" if kind == "water" else "fog"]
    run = run or model
    t0 = time.perf_counter()
    _cli("train", str(work), "--model", model, "--run", run, "--max-steps", str(steps), "--seed", str(seed),
         "--eval-every", "0", "--checkpoint-every", str(steps), *medium, *extra, *([] if reuse else ["--force"]))
    wall = time.perf_counter() - t0
    _cli("eval", str(work), "--run", run, "--gt", str(scene / "gt"), "--no-lpips", "--force")
    metrics = json.loads((work / "eval" / run / "metrics.json").read_text())
    manifest = json.loads((work / "train" / run / "manifest.json").read_text())
    learned = work / "train" / run / "medium.json"
    medium = medium_against_truth(json.loads(learned.read_text()), scene) if learned.exists() else None
    return {"medium": medium, "test_psnr": metrics.get("psnr"), "clean_surfaces": metrics.get("gt_clean_psnr_surfaces"),
            "clean_seen": metrics.get("gt_clean_psnr_seen"), "clean": metrics.get("gt_clean_psnr"), "absrel": metrics.get("gt_depth_absrel"),
            "airlight_err": metrics.get("airlight_err"),
            "airlight_err_effective": metrics.get("airlight_err_effective"), "oracle_surfaces": metrics.get("gt_oracle_psnr_surfaces"),
            "color_var": metrics.get("color_var"), "depth_var": metrics.get("depth_var"),
            "delta_psnr": metrics.get("delta_psnr"), "run": run,
            "train_s": manifest["result"]["train_s"], "wall_s": round(wall, 1),
            "step_ms": round(1000 * manifest["result"]["train_s"] / max(manifest["result"]["steps"], 1), 2)}


def _round(value):
    """Four decimals, or four significant digits below 0.01 (the variances are of order 1e-4); lists and dicts
    element by element."""
    if isinstance(value, list):
        return [_round(v) for v in value]
    if isinstance(value, dict):
        return {k: _round(v) for k, v in value.items()}
    if not isinstance(value, float):
        return value
    return round(value, 4) if abs(value) >= 0.01 or value == 0 else float(f"{value:.4g}")


def scene_line(name: str, kind: str, rows: dict[str, dict], encoding: str = "linear") -> dict[str, object]:
    line: dict[str, object] = {"bench": "generalize", "scene": name, "family": family(name), "kind": kind,
                               "encoding": encoding,
                               "settings": SCENES[name][1], **{m: {k: _round(v) for k, v in r.items()}
                                                               for m, r in rows.items()}}
    base, hyb = rows.get("3dgs"), rows.get("hybrid")
    oracle = None if kind == "clear" else next(  # clear air: the photo is its own oracle (the PSNR cap)
        (r["oracle_surfaces"] for m, r in rows.items()  # the ceiling's photos are clean: no oracle there
         if m != "ceiling" and r.get("oracle_surfaces") is not None), None)
    line["oracle_surfaces"] = _round(oracle)
    if base and hyb:
        line["clean_gain"] = _round(hyb["clean_surfaces"] - base["clean_surfaces"])
        if hyb.get("clean_seen") is not None and base.get("clean_seen") is not None:
            line["clean_gain_seen"] = _round(hyb["clean_seen"] - base["clean_seen"])
        line["test_psnr_diff"] = _round(hyb["test_psnr"] - base["test_psnr"])
        line["absrel_better"] = hyb["absrel"] is not None and base["absrel"] is not None and \
            hyb["absrel"] < base["absrel"]
        line["step_time_ratio"] = _round(hyb["step_ms"] / base["step_ms"])
    if hyb and oracle is not None:
        line["oracle_gap"] = _round(oracle - hyb["clean_surfaces"])
    ceiling = rows.get("ceiling")
    if ceiling and ceiling.get("clean_surfaces") is not None:
        if oracle is not None:  # the part of the oracle gap that is the backbone's, not the medium's
            line["oracle_to_ceiling"] = _round(oracle - ceiling["clean_surfaces"])
        if hyb:
            line["ceiling_gap"] = _round(ceiling["clean_surfaces"] - hyb["clean_surfaces"])
            if hyb.get("clean_seen") is not None and ceiling.get("clean_seen") is not None:
                line["ceiling_gap_seen"] = _round(ceiling["clean_seen"] - hyb["clean_seen"])
    return line


GOALS = {"fog": 5.0, "water": 5.0}  # issue 33: median clean gain on the surfaces, hybrid against 3dgs (dB) ...
WORST_GAIN = 2.0  # ... at least this in every scene
CEILING_SEEN = 2.0  # the median scene within this of the ceiling where the true transmission exceeds 0.3


def summary(kind: str, lines: list[dict], family_name: str | None = None,
            encoding: str | None = None) -> dict[str, object]:
    """Median and worst of one kind of scene of one family (in one encoding), and the goals of issue 33 checked."""
    out: dict[str, object] = {"bench": "generalize_summary", "family": family_name, "kind": kind,
                              "encoding": encoding, "scenes": len(lines)}

    def stat(key: str, sub: str | None = None):
        values = [(l[sub][key] if sub else l[key]) for l in lines if (l.get(sub, {}) if sub else l).get(key) is not None]
        return values

    gains = stat("clean_gain")
    if gains:
        out.update(clean_gain_median=_round(statistics.median(gains)), clean_gain_worst=_round(min(gains)),
                   worst_scene=min(lines, key=lambda l: l.get("clean_gain", 1e9))["scene"])
    seen = stat("clean_gain_seen")
    if seen:
        out.update(clean_gain_seen_median=_round(statistics.median(seen)), clean_gain_seen_worst=_round(min(seen)))
    diffs = stat("test_psnr_diff")
    if diffs:
        out.update(test_psnr_diff_worst=_round(min(diffs)), test_psnr_diff_median=_round(statistics.median(diffs)))
    errors = stat("airlight_err", "hybrid") if kind != "clear" else []  # no medium: no airlight to find
    if errors:
        out["airlight_err_median"] = _round(statistics.median(errors))
    effective = stat("airlight_err_effective", "hybrid")
    if effective:  # fog: against the veil the photos show, the sun's share included
        out["airlight_err_effective_median"] = _round(statistics.median(effective))
        out["airlight_err_effective_worst"] = _round(max(effective))
    better = [l["absrel_better"] for l in lines if "absrel_better" in l]
    if better:
        out["absrel_better"] = f"{sum(better)}/{len(better)}"
    gaps = stat("oracle_gap")
    if gaps:
        out["oracle_gap_median"] = _round(statistics.median(gaps))
    for key in ("oracle_to_ceiling", "ceiling_gap", "ceiling_gap_seen"):
        values = stat(key)
        if values:
            out[f"{key}_median"], out[f"{key}_worst"] = _round(statistics.median(values)), _round(max(values))
    ratios = stat("step_time_ratio")
    if ratios:
        out["step_time_ratio_median"] = _round(statistics.median(ratios))
    goals: dict[str, bool] = {}
    if kind in GOALS and gains:
        goals["median_gain_5db"] = statistics.median(gains) >= GOALS[kind]
        goals["worst_gain_2db"] = min(gains) >= WORST_GAIN
    gaps_seen = stat("ceiling_gap_seen")
    if kind in GOALS and gaps_seen:
        goals["seen_within_2db_of_ceiling"] = statistics.median(gaps_seen) <= CEILING_SEEN
    if diffs:
        goals["test_psnr_within_0.3"] = min(diffs) >= -0.3
    if better and kind != "clear":
        goals["absrel_below_3dgs_everywhere"] = all(better)
    out["goals"] = goals
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=REPO / "work" / "generalize",
                        help="where the scenes and their workspaces are kept [work/generalize]")
    parser.add_argument("--families", default=",".join(FAMILIES), help=f"comma-separated families [{','.join(FAMILIES)}]")
    parser.add_argument("--scenes", default=None, help="comma-separated scene names [every scene of --families]")
    parser.add_argument("--models", default="3dgs,hybrid")
    parser.add_argument("--full", action="store_true", help="320×240, 30 views, 3000 steps (the record)")
    parser.add_argument("--steps", type=int, default=None, help="training steps [1000; --full: 3000]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-args", default="", help="more train options for the models with a medium")
    parser.add_argument("--reuse", default="", help="models whose finished runs are kept when up to date "
                                                    "(e.g. 3dgs,ceiling while changing only the medium)")
    parser.add_argument("--ceiling", action="store_true", help="also train 3dgs on the clean images (gt/clean): "
                                                                   "the backbone's own limit, beside the oracle")
    parser.add_argument("--out", type=Path, default=None, help="also append the JSON lines to this file")
    parser.add_argument("--tag", default="", help="name the runs of the models with a medium <model>-TAG, so that "
                                                  "runs of other --train-args on a scene are kept beside them")
    parser.add_argument("--encodings", default=",".join(ENCODINGS),
                        help="how the scenes' files hold their light: comma-separated linear, srgb [both]")
    parser.add_argument("--jitter", type=float, default=0.0, help="multiply every photo by a per-view RGB gain "
                                                                   "exp(N(0, S²)) (a camera whose exposure and "
                                                                   "white balance change), every model trained on them")
    args = parser.parse_args()
    mode = "full" if args.full else "sweep"
    steps = args.steps or MODES[mode][2]
    families = [f for f in args.families.split(",") if f]
    if any(f not in FAMILIES for f in families):
        parser.error(f"unknown family in {args.families!r}; choose from {', '.join(FAMILIES)}")
    names = ([n for n in args.scenes.split(",") if n] if args.scenes else
             [n for n in SCENES if family(n) in families])
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        parser.error(f"unknown scene(s) {', '.join(unknown)}; choose from {', '.join(SCENES)}")
    encodings = [e for e in args.encodings.split(",") if e]
    if any(e not in ENCODINGS for e in encodings) or not encodings:
        parser.error(f"unknown encoding in {args.encodings!r}; choose from {', '.join(ENCODINGS)}")
    models = [m for m in args.models.split(",") if m]
    extra, reuse = shlex.split(args.train_args), set(args.reuse.split(","))
    lines: list[dict] = []
    t0 = time.perf_counter()
    for name, encoding in ((n, e) for e in encodings for n in names):
        kind = SCENES[name][0]
        scene, work = make_scene(args.cache, name, mode, encoding=encoding)
        if args.jitter > 0:
            work = jittered_workspace(scene, work, args.jitter)
        medium_run = {m: f"{m}-{args.tag}" if args.tag and m not in ("3dgs", "nerf") else m for m in models}
        rows = {m: train_and_score(scene, work, kind, m, steps, args.seed, extra if m not in ("3dgs", "nerf") else [],
                                   m in reuse, medium_run[m]) for m in models}
        if args.ceiling:
            ceiling = train_and_score(scene, clean_workspace(scene, work), kind, "3dgs", steps, args.seed, [],
                                      "ceiling" in reuse)
            rows["ceiling"] = {k: v for k, v in ceiling.items()
                               if k not in ("oracle_surfaces", "airlight_err", "airlight_err_effective")}
        line = scene_line(name, kind, rows, encoding)
        lines.append(line)
        _emit(line, args.out)
    for encoding in encodings:
        for fam in FAMILIES:
            for kind in ("fog", "water", "clear"):
                chosen = [l for l in lines if l["kind"] == kind and l["family"] == fam and l["encoding"] == encoding]
                if chosen:
                    _emit(summary(kind, chosen, fam, encoding), args.out)
    _emit({"bench": "generalize_run", "mode": mode, "steps": steps, "scenes": len(lines), "models": models,
           "ceiling": args.ceiling, "train_args": args.train_args, "tag": args.tag, "jitter": args.jitter,
           "encodings": encodings, "wall_min": round((time.perf_counter() - t0) / 60, 1)}, args.out)


def _emit(line: dict, out: Path | None) -> None:
    text = json.dumps(line)
    print(text, flush=True)
    if out is not None:
        with open(out, "a", encoding="utf-8") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
