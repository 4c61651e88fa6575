"""Stage records: every stage writes ``manifest.json`` and is skipped when nothing changed.

Layout of a workspace::

    WORK/calibrate/  WORK/seed/  WORK/train/<run>/  WORK/render/<run>/  WORK/eval/<run>/

A one-shot stage (`run_stage`) runs in a staging folder beside its target (``WORK/.calibrate.staging-<pid>``);
only when all of its files and its manifest (status "done") are written is the folder swapped in. An
interrupted stage therefore never leaves a manifest marked done, and the previous finished outputs stay in
place. A stage that resumes in place (train: its checkpoints must survive a kill) cannot work in a staging
folder; `plan_in_place` takes the same decisions for it (skip when up to date, re-run when changed) and adds
the ones of resuming, and the stage marks its manifest "running" until it is done.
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
    _check_is_stage(stage_dir, previous, f"{name} stage", "pick another workspace")
    if not force and previous is not None and previous.get("status") == "done" and \
            _same(previous, input_hashes, config_dict):
        _skipped(name, stage_dir)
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


def _check_is_stage(stage_dir: Path, previous: dict | None, what: str, elsewhere: str) -> None:
    if stage_dir.exists() and previous is None and any(stage_dir.iterdir()):
        raise UserError(f"exists but is not a scatter-recon {what} (no {MANIFEST}); move it away or {elsewhere}",
                        stage_dir)


def _same(previous: dict, inputs: dict, config: dict) -> bool:
    return previous.get("inputs") == inputs and previous.get("config") == config


def _skipped(name: str, stage_dir: Path) -> None:
    info(f"[green]{name}[/green]: up to date, skipped (inputs and config unchanged; --force re-runs) → {stage_dir}")


def changes(previous: dict, inputs: dict, config: dict) -> str:
    """What differs between a recorded stage and this one: the inputs by name, each config key old → new."""
    parts = [f"input {k}" for k in sorted(set(inputs) | set(previous.get("inputs", {})))
             if inputs.get(k) != previous.get("inputs", {}).get(k)]
    old = previous.get("config", {})
    for key in sorted(set(config) | set(old)):
        if config.get(key) != old.get(key):
            parts.append(f"{key}: {json.dumps(old.get(key))} → {json.dumps(config.get(key))}")
    return "; ".join(parts) or "nothing"


@dataclass(frozen=True)
class InPlacePlan:
    """What a stage that writes in place does with the folder it finds."""

    skip: bool = False  # finished with the same inputs and config: nothing to do
    clear: bool = False  # start over: whatever is in the folder goes first
    resume: bool = False  # continue the unfinished stage there (from its newest checkpoint)


def plan_in_place(stage_dir: Path, name: str, previous: dict | None, inputs: dict, config: dict, *, force: bool,
                  resume: bool, what: str, elsewhere: str) -> InPlacePlan:
    """The decision for a resumable stage folder whose manifest was ``previous`` (read by the caller, so that
    it can upgrade an older record first; ``inputs`` and ``config`` as recorded): up to date → skip (a
    line says so); finished but changed → start over (unless ``resume`` asks to continue it: an error);
    unfinished → ``resume`` continues it if nothing changed, else a one-line error saying what to pass.
    ``what`` names the stage's folder in messages ("train run"), ``elsewhere`` the way out of a foreign one."""
    stage_dir = Path(stage_dir)
    _check_is_stage(stage_dir, previous, what, elsewhere)
    if previous is None or force:
        return InPlacePlan(clear=force, resume=resume and not force)
    same = _same(previous, inputs, config)
    if previous.get("status") == "done":
        if same:
            _skipped(name, stage_dir)
            return InPlacePlan(skip=True)
        if resume:
            raise UserError(f"the finished run here has other inputs or config ({changes(previous, inputs, config)}); "
                            "--force starts it over", stage_dir)
        info(f"[yellow]{name}[/yellow]: inputs or config changed, re-running from scratch")
        return InPlacePlan(clear=True)
    if not resume:
        raise UserError(f"an unfinished {what} is here (status {previous.get('status')!r}); pass --resume to continue "
                        "it or --force to start over", stage_dir)
    if not same:
        raise UserError(f"cannot resume: inputs or config differ from the run here "
                        f"({changes(previous, inputs, config)}); --force starts over", stage_dir)
    return InPlacePlan(resume=True)


# Options that change how a stage talks, not what it computes, are left out of the comparison.
NOT_COMPARED = frozenset({"force", "overwrite", "debug", "verbose", "quiet", "work", "num_threads"})


def comparable_config(config: Any, also_ignore: frozenset[str] | set[str] = frozenset()) -> dict[str, Any]:
    """The resolved config as recorded and compared in manifests (see NOT_COMPARED)."""
    config_dict = config if isinstance(config, dict) else config_to_dict(config)
    return {k: v for k, v in config_dict.items() if k not in NOT_COMPARED and k not in also_ignore}
