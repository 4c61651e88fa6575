"""Benchmark: pool-turn's frames taken sparsely (issue 42), evenly or by overlap, through `calibrate`.

Prints one JSON line. For each subset of ../shared/data/pool-turn/images (38 frames of a robot's video in
a pool, a 90-degree turn and the drive back, with its true path): registration, the models of the first
pass, the mapper used and why, and the path error of bench_calibrate.path_errors (cm, plain and with the
camera's offset fitted). Subsets: every 3rd and every 4th frame, and 13 and 10 frames chosen by
pipelines.scene.video_frames (the 38 frames as a 1 frame/s video, --frames 13 and 10); the chosen
indices are printed, and the originals (not the video's decoded copies) are calibrated.

    .venv/bin/python benchmarks/bench_sparse.py
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
POOL = REPO.parent / "shared" / "data" / "pool-turn"


def _subset(names: list[str], indices: list[int], out: Path) -> Path:
    out.mkdir(parents=True)
    for i in indices:
        shutil.copy(POOL / "images" / names[i], out / names[i])
    return out


def _chosen(names: list[str], target: int, tmp: Path) -> list[int]:
    import cv2

    from pipelines.scene import video_frames

    video = tmp / "pool.avi"
    if not video.exists():
        first = cv2.imread(str(POOL / "images" / names[0]))
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 1.0, (first.shape[1], first.shape[0]))
        for name in names:
            writer.write(cv2.imread(str(POOL / "images" / name)))
        writer.release()
    values, greys, size = video_frames.analyse(video, tmp / "analysis.u8", video_frames.ANALYSIS_WIDTH)
    selection = video_frames.select(greys, values, 1.0, size, video_frames.SelectOptions(target=target))
    return [k.index for k in selection.kept]


def _calibrate(images: Path, work: Path) -> dict:
    from click.testing import CliRunner

    from bench_calibrate import path_errors
    from scattercli.main import cli

    t0 = time.perf_counter()
    result = CliRunner().invoke(cli, ["-q", "calibrate", str(images), "-o", str(work)])
    seconds = round(time.perf_counter() - t0, 1)
    if result.exit_code != 0:
        return {"s": seconds, "error": result.output.strip().splitlines()[-1]}
    report = json.loads((work / "calibrate" / "report.json").read_text())
    return {"s": seconds, "registered": report["registered"], "total": report["total"],
            "models_first_pass": report["models"]["first_pass"], "mapper": report["mapper"]["used"],
            "mapper_reason": report["mapper"]["reason"], "unregistered": report["unregistered"],
            "path_error": path_errors(work, images, POOL / "gt_xz_cm.csv")}


def main() -> None:
    if not POOL.is_dir():
        sys.exit(f"bench_sparse: test data not found at {POOL}")
    sys.path.insert(0, str(REPO))
    sys.path.insert(0, str(REPO / "benchmarks"))
    names = sorted(p.name for p in (POOL / "images").iterdir())
    result: dict = {"benchmark": "calibrate_sparse", "frames": len(names)}
    with tempfile.TemporaryDirectory(prefix="bench_sparse_") as tmp:
        tmp = Path(tmp)
        cases = {"every_3rd": list(range(0, len(names), 3)), "every_4th": list(range(0, len(names), 4)),
                 "overlap_13": _chosen(names, 13, tmp), "overlap_10": _chosen(names, 10, tmp)}
        for key, indices in cases.items():
            images = _subset(names, indices, tmp / key / "images")
            result[key] = {"indices": indices, **_calibrate(images, tmp / key / "work")}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
