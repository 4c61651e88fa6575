"""Stage records: every stage writes ``manifest.json`` and is skipped when nothing changed.

Layout of a workspace::

    WORK/calibrate/  WORK/seed/  WORK/train/<run>/  WORK/render/<run>/  WORK/eval/<run>/

A stage runs in a staging folder beside its target (``WORK/.calibrate.staging-<pid>``); only when all of
its files and its manifest (status "done") are written is the folder swapped in. An interrupted stage
therefore never leaves a manifest marked done, and the previous finished outputs stay in place.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .. import __version__
from . import atomic
from .console import info
from .errors import UserError

MANIFEST = "manifest.json"
MANIFEST_FORMAT = 1


def config_to_dict(config: Any) -> dict[str, Any]:
    """Resolved config as plain JSON types (paths as absolute strings)."""
    raw = dataclasses.asdict(config) if dataclasses.is_dataclass(config) else dict(config)

    def convert(value: Any) -> Any:
        if isinstance(value, Path):
            return str(value.resolve())
        if isinstance(value, dict):
            return {k: convert(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [convert(v) for v in value]
        return value

    return convert(raw)


def hash_inputs(inputs: dict[str, Path | None]) -> dict[str, dict[str, str]]:
    out = {}
    for key, path in inputs.items():
        if path is None:
            continue
        path = Path(path)
        if not path.exists():
            raise UserError("input not found", path)
        out[key] = {"path": str(path.resolve()), "sha256": atomic.sha256_path(path)}
    return out


def read_manifest(stage_dir: Path) -> dict[str, Any] | None:
    path = Path(stage_dir) / MANIFEST
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None


def require_done(stage_dir: Path, what: str) -> dict[str, Any]:
    """The manifest of a finished upstream stage, or a one-line error saying which command to run."""
    manifest = read_manifest(stage_dir)
    if manifest is None or manifest.get("status") != "done":
        raise UserError(f"no finished {what} stage here (run `scatter-recon {what}` first)", stage_dir)
    return manifest


@dataclass
class StageContext:
    """Handed to a stage body: where to write, and a place to record outputs and timings."""

    name: str
    staging: Path
    outputs: dict[str, str] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def timed(self, step: str):
        ctx = self

        class _Timer:
            def __enter__(self):
                self.t0 = time.perf_counter()

            def __exit__(self, *exc):
                ctx.timings[step] = round(time.perf_counter() - self.t0, 4)
                return False

        return _Timer()


def run_stage(
    stage_dir: Path,
    name: str,
    inputs: dict[str, Path | None],
    config: Any,
    body: Callable[[StageContext], None],
    *,
    force: bool = False,
) -> Path:
    """Run ``body`` unless a finished stage with the same inputs and config is already there.

    Returns ``stage_dir``. The body writes only inside ``ctx.staging``.
    """
    stage_dir = Path(stage_dir)
    config_dict = comparable_config(config)
    input_hashes = hash_inputs(inputs)
    previous = read_manifest(stage_dir)
    if stage_dir.exists() and previous is None and any(stage_dir.iterdir()):
        raise UserError(
            f"exists but is not a scatter-recon {name} stage (no {MANIFEST}); move it away or pick another workspace",
            stage_dir,
        )
    if (
        not force
        and previous is not None
        and previous.get("status") == "done"
        and previous.get("inputs") == input_hashes
        and previous.get("config") == config_dict
    ):
        info(f"[green]{name}[/green]: up to date, skipped (inputs and config unchanged; --force re-runs) → {stage_dir}")
        return stage_dir
    if previous is not None and previous.get("status") == "done" and not force:
        info(f"[yellow]{name}[/yellow]: inputs or config changed, re-running")

    staging = atomic.new_staging_dir(stage_dir)
    ctx = StageContext(name=name, staging=staging)
    started = time.time()
    t0 = time.perf_counter()
    try:
        body(ctx)
        manifest = {
            "format_version": MANIFEST_FORMAT,
            "stage": name,
            "status": "done",
            "tool_version": __version__,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.localtime(started)),
            "wall_s": round(time.perf_counter() - t0, 3),
            "inputs": input_hashes,
            "config": config_dict,
            "outputs": ctx.outputs,
            "timings": ctx.timings,
            **({"extra": ctx.extra} if ctx.extra else {}),
        }
        atomic.write_json(staging / MANIFEST, manifest)
        atomic.replace_dir(staging, stage_dir)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return stage_dir


# Options that change how a stage talks, not what it computes, are left out of the comparison.
NOT_COMPARED = frozenset({"force", "overwrite", "debug", "verbose", "quiet", "work", "num_threads"})


def comparable_config(config: Any, also_ignore: frozenset[str] | set[str] = frozenset()) -> dict[str, Any]:
    """The resolved config as recorded and compared in manifests (see NOT_COMPARED)."""
    config_dict = config if isinstance(config, dict) else config_to_dict(config)
    return {k: v for k, v in config_dict.items() if k not in NOT_COMPARED and k not in also_ignore}
