"""Whether two revisions compute the same numbers: a fixed short chain on sample_data/fog with each, compared
file by file.

    .venv/bin/python benchmarks/same_outputs.py fd15711 HEAD

Each revision is checked out into a temporary git worktree and runs, with this checkout's virtualenv and
its own native-kernel build: calibrate (the sample's poses imported), seed, 60 steps of 3dgs, hybrid (fog
and water), full and full without L_MF (density control included), 20 steps of nerf, then render and eval
of each. Compared: every tensor of every checkpoint (``torch.equal``), every metrics.jsonl row, every
rendered PNG (pixels), NPY/NPZ array, PLY and JSON number, leaving out timings. The checkpoints' and
manifests' ``config`` records are compared after `pipelines.train.config.upgrade_record` of the first
revision's, so a change of the record's layout alone is not a difference (and is reported as such).

Prints one JSON line: counts of what was compared and the number of differences (0: the same numbers);
the differences themselves go to stderr. A refactor that claims "behaviour unchanged" runs this.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TIMING = {"elapsed_s", "wall_s", "train_s", "trained_s", "started", "finished", "tool_version", "seconds", "time_s",
          "render_fps", "timings_s", "timings", "fps", "ms_per_image", "eval_s"}
SCHEDULE = ["--max-steps", "60", "--eval-every", "30", "--checkpoint-every", "30", "--log-every", "5",
            "--refine-start", "10", "--refine-every", "10", "--reset-every", "40"]
RUNS = {
    "3dgs": ["--model", "3dgs", *SCHEDULE],
    "hybrid": ["--model", "hybrid", "--medium", "fog", *SCHEDULE],
    "full": ["--model", "full", "--medium", "fog", *SCHEDULE],
    "water": ["--model", "hybrid", "--medium", "water", "--run", "water", "--medium-grid", "16", *SCHEDULE],
    "full-nomf": ["--model", "full", "--run", "full-nomf", "--no-mf", "--lambda-hl", "0.5", *SCHEDULE],
    "nerf": ["--model", "nerf", "--max-steps", "20", "--eval-every", "10", "--checkpoint-every", "10",
             "--log-every", "5", "--ray-batch", "256", "--nerf-samples", "16", "--nerf-fine-samples", "8"],
}


def produce(src: Path, out: Path) -> Path:
    """The chain with the code at ``src``; returns the workspace."""
    env = {**os.environ, "PYTHONPATH": str(src), "TORCH_EXTENSIONS_DIR": str(out / "ext")}
    work, scene = out / "work", REPO / "sample_data" / "fog"

    def cli(*args: str) -> None:
        subprocess.run([sys.executable, "-m", "scattercli", "-q", *args], cwd=src, env=env, check=True)

    cli("calibrate", str(scene / "images"), "-o", str(work), "--colmap", str(scene / "sparse" / "0"))
    cli("seed", str(work))
    for args in RUNS.values():
        cli("train", str(work), *args)
    for name in RUNS:
        cli("render", str(work), "--run", name, "--frames", "4", "--medium-resolution", "8")
        cli("eval", str(work), "--run", name, "--no-lpips")
    return work


class Comparison:
    def __init__(self):
        self.counts = {"tensors": 0, "rows": 0, "images": 0, "arrays": 0, "files": 0, "numbers": 0}
        self.differences: list[str] = []
        self.layout_only: list[str] = []

    def value(self, a, b, where: str) -> None:
        import torch

        if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
            self.counts["tensors"] += 1
            same = (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dtype == b.dtype
                    and a.shape == b.shape and torch.equal(a, b))
            if not same:
                self.differences.append(f"tensor {where}")
        elif isinstance(a, dict) and isinstance(b, dict):
            for key in sorted(set(a) | set(b), key=str):
                if key in TIMING:
                    continue
                if key not in a or key not in b:
                    self.differences.append(f"key {key!r} only in one: {where}")
                else:
                    self.value(a[key], b[key], f"{where}.{key}")
        elif isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
            if len(a) != len(b):
                self.differences.append(f"length {where}")
            for i, (x, y) in enumerate(zip(a, b)):
                self.value(x, y, f"{where}[{i}]")
        else:
            self.counts["numbers"] += 1
            if a != b and not (isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b)):
                self.differences.append(f"{where}: {a!r} vs {b!r}")

    def config(self, a, b, where: str, upgrade) -> None:
        """A config record, the first one upgraded to today's layout (a change of layout alone is noted)."""
        if a != b:
            self.layout_only.append(where)
        self.value(upgrade(a), b, f"{where}.config")


def compare(work_a: Path, work_b: Path, upgrade) -> Comparison:
    import cv2
    import torch

    c = Comparison()
    files_a = {p.relative_to(work_a) for p in work_a.rglob("*") if p.is_file()}
    files_b = {p.relative_to(work_b) for p in work_b.rglob("*") if p.is_file()}
    c.differences += [f"file only in one: {p}" for p in sorted(files_a ^ files_b)]
    for rel in sorted(files_a & files_b):
        a, b, name = work_a / rel, work_b / rel, str(rel)
        if a.suffix == ".pt":
            ta, tb = torch.load(a, weights_only=True), torch.load(b, weights_only=True)
            c.config(ta.pop("config", None), tb.pop("config", None), name, upgrade)
            c.value(ta, tb, name)
        elif a.suffix == ".jsonl":
            rows_a = [json.loads(line) for line in a.read_text().splitlines()]
            c.counts["rows"] += len(rows_a)
            c.value(rows_a, [json.loads(line) for line in b.read_text().splitlines()], name)
        elif a.name == "manifest.json":
            ma, mb = json.loads(a.read_text()), json.loads(b.read_text())
            if ma.get("stage") == "train":
                c.config(ma.pop("config"), mb.pop("config"), name, upgrade)
            else:  # paths differ by workspace
                ma.pop("config", None), mb.pop("config", None)
            for key in ("inputs", "outputs"):  # absolute paths of each workspace
                ma.pop(key, None), mb.pop(key, None)
            c.value(ma, mb, name)
        elif a.suffix == ".json":
            c.value(json.loads(a.read_text()), json.loads(b.read_text()), name)
        elif a.suffix == ".png":
            c.counts["images"] += 1
            ia, ib = cv2.imread(str(a), cv2.IMREAD_UNCHANGED), cv2.imread(str(b), cv2.IMREAD_UNCHANGED)
            if ia is None or ib is None or ia.shape != ib.shape or not np.array_equal(ia, ib):
                c.differences.append(f"pixels {name}")
        elif a.suffix in (".npy", ".npz"):
            c.counts["arrays"] += 1
            xa, xb = np.load(a), np.load(b)
            if a.suffix == ".npz":
                same = set(xa.files) == set(xb.files) and all(np.array_equal(xa[k], xb[k]) for k in xa.files)
            else:
                same = np.array_equal(xa, xb)
            if not same:
                c.differences.append(f"arrays {name}")
        elif a.suffix in (".html", ".mp4", ".md"):
            continue  # pages and videos embed their own dates and encoders; their numbers are compared above
        else:
            c.counts["files"] += 1
            if a.read_bytes() != b.read_bytes():
                c.differences.append(f"bytes {name}")
    return c


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", help="git revision (the reference)")
    parser.add_argument("after", nargs="?", default="HEAD", help="git revision [HEAD]")
    parser.add_argument("--keep", type=Path, default=None, help="keep the outputs in this folder")
    args = parser.parse_args()
    sys.path.insert(0, str(REPO))
    from pipelines.train.config import upgrade_record

    with tempfile.TemporaryDirectory() as tmp:
        root = args.keep or Path(tmp)
        works = []
        for label, rev in (("before", args.before), ("after", args.after)):
            src = root / f"src-{label}"
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(src), rev], check=True,
                           capture_output=True)
            try:
                works.append(produce(src, root / f"out-{label}"))
            finally:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(src)], check=False)
        result = compare(*works, upgrade_record)
    for line in result.differences[:100]:
        print("difference:", line, file=sys.stderr)
    print(json.dumps({"bench": "same_outputs", "before": args.before, "after": args.after, **result.counts,
                      "config_layout_changed": len(result.layout_only), "differences": len(result.differences)}))


if __name__ == "__main__":
    main()
