"""`bench`: every model of the paper's tables on one scene, same poses, seed and steps, and the tables.

Writes a normal workspace ``OUT/`` (calibrate and seed once, then ``train/<key>``, ``render/<key>`` and
``eval/<key>`` for each bench model ``key``) and beside it::

    table1.md      Table I, rendering quality: PSNR, SSIM, LPIPS
    table2.md      Table II, cross-view consistency: ΔPSNR, colour variance, depth variance
    table3.md      Table III, ablations: full without each consistency term (and hybrid: without all)
    table_gt.md    clean PSNR, depth AbsRel, airlight error (only with ground truth)
    table_cost.md  training time, steps, Gaussians, render FPS
    tables.json    every table as data (the values of eval/<key>/metrics.json and the manifests, unrounded)
    report.html    the tables on one page, each model linked to its eval/<key>/report.html

Bench keys and what they train: ``nerf``, ``3dgs``, ``hybrid``, ``full`` (that model), ``full-no-hl``,
``full-no-mf``, ``full-no-fr``, ``full-no-mv`` (full with one consistency term off, as train
--no-hl/--no-mf/--no-fr/--no-mv) and ``full-paper-hl`` (full with --hl-form paper).
Models with a medium get ``medium`` (fog or water). Every stage skips itself when it is up to date, so a
second bench on the same OUT with one more model trains only that one, and an interrupted training run
resumes from its last checkpoint.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from . import __version__
from .common import atomic
from .common.console import console, info, warn
from .common.errors import UserError
from .common.media import MEDIA
from .common.stage import MANIFEST, read_manifest
from .io.tables import BENCH_KEYS, build_tables, cells, display_name, html_page, markdown, ordered_keys
from .render import PATHS

# bench key → (train --model, the model options it sets: full with one consistency term off, or the
# paper's literal L_HL)
TRAIN_MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "nerf": ("nerf", {}),
    "3dgs": ("3dgs", {}),
    "hybrid": ("hybrid", {}),
    "full": ("full", {}),
    "full-no-hl": ("full", {"haze_lines": False}),
    "full-no-mf": ("full", {"microflake": False}),
    "full-no-fr": ("full", {"frequency": False}),
    "full-no-mv": ("full", {"multiview": False}),
    "full-paper-hl": ("full", {"hl_form": "paper"}),
}
TABLES_JSON = "tables.json"
REPORT = "report.html"


@dataclass
class BenchConfig:
    scene: Path  # a scene folder (images/, optional sparse/0 and gt/) or a folder of photos
    work: Path  # OUT: the workspace, and where the tables go
    models: tuple[str, ...] | None = None  # None: every bench model whose train model this build has
    steps: int | None = None  # None: train's default budget for the device
    seed: int = 0
    medium: str | None = None  # None: water for a synth underwater scene (its metadata.json), else fog
    backend: str = "auto"
    downscale: int = 1
    gt: Path | None = None  # None: eval's rule (SCENE/gt when the poses were imported)
    lpips: bool = True
    path: str = "none"  # render's video path ("none": no video)
    frames: int = 120
    num_threads: int | None = None
    # More train options for every model: the bench's TrainConfig of a model → the one to train. The
    # command line's applies --train-args (the text is recorded in tables.json as ``train_args``).
    train_options: Callable[[Any], Any] | None = None
    train_args: str = ""


@dataclass(frozen=True)
class Resolved:
    images: Path
    colmap: Path | None
    models: tuple[str, ...]
    medium: str
    device: Any  # torch.device
    train: dict[str, Any]  # bench key → its TrainConfig (checked)
    steps: int  # the models' step budget, resolved (the device's default when --steps is not given)


def scene_inputs(scene: Path) -> tuple[Path, Path | None]:
    """(image folder, COLMAP model to import or None) of SCENE: ``SCENE/images`` with ``SCENE/sparse/0``
    (or ``SCENE/sparse``) when it holds a model, else SCENE itself as the photos."""
    scene = Path(scene)
    if not scene.exists():
        raise UserError("scene folder not found", scene)
    if not scene.is_dir():
        raise UserError("not a folder (SCENE is a folder of photos, or a scene folder with images/)", scene)
    if not (scene / "images").is_dir():
        return scene, None
    for model in (scene / "sparse" / "0", scene / "sparse"):
        if any((model / f"cameras.{ext}").is_file() for ext in ("bin", "txt")):
            return scene / "images", model
    return scene / "images", None


def check_models(models) -> tuple[str, ...]:
    """The bench keys asked for, in the bench's order; a one-line UserError for an empty list, a key the
    bench does not know, or one whose train model this build lacks (looked up now, not at import).
    ``None``: all nine, less (with a warning) those whose train model this build lacks."""
    from .model.registry import SPECS

    if models is None:
        lacking = [k for k in BENCH_KEYS if TRAIN_MODELS[k][0] not in SPECS]
        if lacking:
            warn(f"bench: leaving out {', '.join(lacking)}: this build has no such train model")
        models = [k for k in BENCH_KEYS if k not in lacking]
    keys = [str(m).strip() for m in models if str(m).strip()]
    if not keys:
        raise UserError(f"--models is empty; name at least one of {', '.join(BENCH_KEYS)}")
    unknown = [k for k in keys if k not in TRAIN_MODELS]
    if unknown:
        raise UserError(f"unknown bench model {unknown[0]!r}; choose from {', '.join(BENCH_KEYS)}")
    missing = [k for k in keys if TRAIN_MODELS[k][0] not in SPECS]
    if missing:
        raise UserError(f"bench model {missing[0]!r} needs train model {TRAIN_MODELS[missing[0]][0]!r}, which this "
                        f"build does not have (it has {', '.join(sorted(SPECS))}); leave it out of --models")
    return tuple(ordered_keys(keys))


def _default_medium(scene: Path) -> str:
    meta = Path(scene) / "metadata.json"
    try:
        preset = json.loads(meta.read_text(encoding="utf-8")).get("config", {}).get("preset")
    except (OSError, ValueError, AttributeError):
        preset = None
    return "water" if preset == "underwater" else "fog"


def resolve(cfg: BenchConfig) -> Resolved:
    """Everything checked before any stage runs (so that bad input leaves nothing behind)."""
    from .io.images import list_images
    from .train.config import resolve as train_resolve
    from .train.config import training_device

    models = check_models(cfg.models)
    images, colmap = scene_inputs(cfg.scene)
    list_images(images)
    medium = cfg.medium if cfg.medium is not None else _default_medium(cfg.scene)
    if medium not in MEDIA:
        raise UserError(f"--medium must be fog or water, got {medium!r}")
    if cfg.steps is not None and cfg.steps < 1:
        raise UserError(f"--steps must be at least 1, got {cfg.steps}")
    if cfg.downscale < 1:
        raise UserError(f"--downscale must be at least 1, got {cfg.downscale}")
    if cfg.path not in PATHS or cfg.frames < 1:
        raise UserError(f"--path must be one of {', '.join(PATHS)} and --frames ≥ 1, got {cfg.path!r} and "
                        f"{cfg.frames}")
    if cfg.gt is not None and not Path(cfg.gt).is_dir():
        raise UserError("ground-truth folder not found", cfg.gt)
    if Path(cfg.work).exists() and not Path(cfg.work).is_dir():
        raise UserError("exists and is not a folder", cfg.work)
    device = training_device(cfg.backend)
    train, steps = {}, []
    for key in models:
        tcfg = train_config(cfg, key, medium, device.type)
        try:
            if cfg.train_options is not None:
                tcfg = cfg.train_options(tcfg)
            steps.append(train_resolve(tcfg).max_steps)
        except UserError as exc:
            extra = " (--train-args go to every model)" if cfg.train_options is not None else ""
            raise UserError(f"bench model {key}: {exc}{extra}") from None
        train[key] = tcfg
    return Resolved(images=images, colmap=colmap, models=models, medium=medium, device=device, train=train,
                    steps=steps[0])


def train_config(cfg: BenchConfig, key: str, medium: str, device_type: str = "cpu"):
    """The TrainConfig of bench model ``key`` (what `scatter-recon train` gets from the same options): the
    model's default options for the device, its medium, and what the key turns off."""
    from .train.config import TrainConfig, model_spec

    model, overrides = TRAIN_MODELS[key]
    spec = model_spec(model)
    options = spec.default_options(device_type)
    if options is not None:
        options = options.updated({**({"kind": medium} if spec.has_medium else {}), **overrides})
    previous = read_manifest(Path(cfg.work) / "train" / key) or {}
    return TrainConfig(
        work=Path(cfg.work), model=model, run_name=key, max_steps=cfg.steps, seed=cfg.seed, backend=cfg.backend,
        downscale=cfg.downscale, num_threads=cfg.num_threads, model_options=options,
        resume=previous.get("status") in ("running", "interrupted"),  # as `run` does: pick up where it stopped
    )


def _stamp(stage_dir: Path) -> tuple[Any, ...] | None:
    path = Path(stage_dir) / MANIFEST
    if not path.exists():
        return None
    manifest = read_manifest(stage_dir) or {}
    return path.stat().st_mtime_ns, manifest.get("started")


def run(cfg: BenchConfig) -> Path:
    import torch

    threads = torch.get_num_threads()
    try:
        return _run(cfg)
    finally:
        torch.set_num_threads(threads)


def _run(cfg: BenchConfig) -> Path:
    import torch

    from .calibrate import CalibrateConfig
    from .calibrate import run as calibrate
    from .evaluate import EvalConfig
    from .evaluate import run as evaluate
    from .render import RenderConfig
    from .render import run as render
    from .seed import SeedConfig
    from .seed import run as seed
    from .train.loop import run as train

    res = resolve(cfg)
    work = Path(cfg.work)
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    info(f"bench: {', '.join(res.models)} on {cfg.scene} ({'imported poses' if res.colmap else 'SfM'}, medium "
         f"{res.medium}, {res.steps} steps, seed {cfg.seed}) → {work}")
    t0 = time.perf_counter()
    statuses: list[tuple[str, str, str, float]] = []  # (model or "-", stage, ran / up to date, seconds)

    def stage(model: str, name: str, out: Path, call: Callable[[], Path]) -> Path:
        before, start = _stamp(out), time.perf_counter()
        result = call()
        statuses.append((model, name, "ran" if _stamp(result) != before else "up to date",
                         time.perf_counter() - start))
        return result

    stage("-", "calibrate", work / "calibrate", lambda: calibrate(CalibrateConfig(
        images=res.images, work=work, colmap=res.colmap, seed=cfg.seed, num_threads=cfg.num_threads or -1)))
    stage("-", "seed", work / "seed", lambda: seed(SeedConfig(work=work)))
    runs: dict[str, dict[str, Any]] = {}
    for key in res.models:
        info(f"bench: [bold]{key}[/bold] ({display_name(key)})")
        train_dir = stage(key, "train", work / "train" / key, lambda: train(res.train[key]))
        render_dir = stage(key, "render", work / "render" / key, lambda: render(RenderConfig(
            work=work, run_name=key, path=cfg.path, frames=cfg.frames, backend=cfg.backend)))
        eval_dir = stage(key, "eval", work / "eval" / key, lambda: evaluate(EvalConfig(
            work=work, run_name=key, gt=cfg.gt, lpips=cfg.lpips, backend=cfg.backend)))
        runs[key] = {"metrics": atomic.read_json(eval_dir / "metrics.json"),
                     "train": (read_manifest(train_dir) or {}).get("result", {}),
                     "render": (read_manifest(render_dir) or {}).get("extra", {})}

    device = res.device
    doc = build_tables(runs, {
        "tool_version": __version__, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "scene": str(Path(cfg.scene).resolve()), "scene_name": Path(cfg.scene).resolve().name,
        "poses": "imported" if res.colmap else "sfm", "medium": res.medium,
        "steps": res.steps,
        "steps_requested": cfg.steps, "seed": cfg.seed, "device": device.type,
        "device_name": torch.cuda.get_device_name(device) if device.type == "cuda" else
        (platform.processor() or platform.machine()),
        "backend": cfg.backend, "downscale": cfg.downscale, "lpips": cfg.lpips, "train_args": cfg.train_args,
    })
    doc["runs"] = {key: {"name": display_name(key), "train": f"train/{key}", "render": f"render/{key}",
                         "eval": f"eval/{key}", "report": f"eval/{key}/report.html",
                         "stages": {s: status for m, s, status, _ in statuses if m == key}}
                   for key in res.models}
    written = write_tables(work, doc)
    print_tables(doc)
    _print_stages(statuses, time.perf_counter() - t0)
    info("bench: " + ", ".join(p.name for p in written) + f" → {work}")
    info(f"bench: report {work / REPORT}")
    return work


def write_tables(work: Path, doc: dict[str, Any]) -> list[Path]:
    """Every table's markdown, tables.json and report.html into ``work`` (each written atomically);
    returns the paths written."""
    work = Path(work)
    context = {"scene": doc.get("scene_name"), **{k: doc.get(k) for k in ("medium", "steps", "seed", "device")}}
    written = [atomic.write_text(work / table["file"], markdown(table, context)) for table in doc["tables"].values()]
    if "table_gt" not in doc["tables"]:  # no ground truth now: a table_gt.md of an earlier bench is stale
        (work / "table_gt.md").unlink(missing_ok=True)
    written.append(atomic.write_json(work / TABLES_JSON, doc))
    links = {key: run["report"] for key, run in doc.get("runs", {}).items()}
    files = [p.name for p in written]
    written.append(atomic.write_text(work / REPORT, html_page(doc, links, files)))
    return written


def print_tables(doc: dict[str, Any]) -> None:
    from rich.table import Table

    for table in doc["tables"].values():
        headers, rows = cells(table)
        shown = Table(title=table["title"])
        for i, header in enumerate(headers):
            shown.add_column(header, justify="left" if i == 0 else "right", no_wrap=i == 0)
        for row in rows:
            shown.add_row(*row)
        console.print(shown)


def _print_stages(statuses: list[tuple[str, str, str, float]], total_s: float) -> None:
    from rich.table import Table

    shown = Table(title=f"bench stages ({total_s:.1f} s)")
    for column in ("model", "stage", "status", "seconds"):
        shown.add_column(column)
    for model, name, status, seconds in statuses:
        shown.add_row(model, name, status, f"{seconds:.1f}")
    console.print(shown)
