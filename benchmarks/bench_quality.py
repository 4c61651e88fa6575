"""Medium separation on the sample scenes: `hybrid` against `3dgs`, same poses, steps and seed (issue #7).

    .venv/bin/python benchmarks/bench_quality.py [--scenes fog,underwater] [--steps 2000] [--threads 2]

Each scene is imported with its true poses (calibrate --colmap, seed) into a temporary workspace; both
models train for --steps with the same seed; each is scored on the test views against the scene's ground
truth (`pipelines.evaluate.ground_truth_scores`). One JSON line per model and scene, then one summary
line per scene with the issue's bars: hybrid's clean PSNR ≥ 3dgs's + 8 dB, its depth AbsRel below
3dgs's, its airlight within 0.05 (max over channels) of the truth, its foggy test PSNR no more than
0.5 dB below 3dgs's. The reference measured in the same run is the 3dgs row.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
MEDIUM = {"fog": "fog", "underwater": "water"}

from bench_train import import_scene  # noqa: E402  (calibrate --colmap + seed, as bench_train imports a scene)


def train_and_score(work: Path, scene: Path, model: str, medium: str | None, steps: int, seed: int,
                    threads: int) -> dict:
    from pipelines.evaluate import ground_truth_scores
    from pipelines.model.hybrid import MediumConfig
    from pipelines.train import TrainConfig, load_run, run, sh_degree_at

    medium_cfg = MediumConfig(kind=medium) if medium else None
    t0 = time.perf_counter()
    run_dir = run(TrainConfig(work=work, model=model, run_name=model, max_steps=steps, seed=seed, backend="cpu",
                              num_threads=threads, eval_every=0, checkpoint_every=steps, medium=medium_cfg))
    wall = time.perf_counter() - t0
    trained, dataset, cfg, step = load_run(run_dir)
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    scores = ground_truth_scores(trained, dataset, scene / "gt", dataset.split("test"), sh_degree=degree,
                                 backend="cpu")
    manifest = json.loads((run_dir / "manifest.json").read_text())
    return {"bench": "quality", "scene": scene.name, "model": model, "medium": medium, "steps": steps, "seed": seed,
            "threads": threads, "train_wall_s": round(wall, 1), "num_gaussians": manifest["result"]["num_gaussians"],
            **{k: (round(v, 4) if isinstance(v, float) else v) for k, v in scores.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="fog,underwater")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    for name in args.scenes.split(","):
        scene = REPO / "sample_data" / name
        with tempfile.TemporaryDirectory() as tmp:
            work = import_scene(scene, Path(tmp) / "work")
            rows = {}
            for model, medium in (("3dgs", None), ("hybrid", MEDIUM[name])):
                rows[model] = train_and_score(work, scene, model, medium, args.steps, args.seed, args.threads)
                print(json.dumps(rows[model]), flush=True)
        ref, hyb = rows["3dgs"], rows["hybrid"]
        bars = {
            "clean_psnr_gain_db": round(hyb["gt_clean_psnr"] - ref["gt_clean_psnr"], 3),
            "clean_psnr_gain_ok": hyb["gt_clean_psnr"] >= ref["gt_clean_psnr"] + 8.0,
            "depth_absrel_ok": (hyb["gt_depth_absrel"] is not None and ref["gt_depth_absrel"] is not None
                                and hyb["gt_depth_absrel"] < ref["gt_depth_absrel"]),
            "airlight_ok": hyb.get("airlight_err_max") is not None and hyb["airlight_err_max"] <= 0.05,
            "test_psnr_drop_db": round(ref["test_psnr"] - hyb["test_psnr"], 3),
            "test_psnr_ok": hyb["test_psnr"] >= ref["test_psnr"] - 0.5,
        }
        print(json.dumps({"bench": "quality_summary", "scene": name, "steps": args.steps, **bars,
                          "passes": all(v for k, v in bars.items() if k.endswith("_ok"))}), flush=True)


if __name__ == "__main__":
    main()
