"""Quality on the sample scenes: 3dgs, hybrid and full, same poses, steps and seed (issues #7 and #8).

    .venv/bin/python benchmarks/bench_quality.py [--scenes fog,underwater] [--models 3dgs,hybrid,full]
                                                 [--steps 2000] [--threads 2]
    .venv/bin/python benchmarks/bench_quality.py --bench [--work DIR] [--scenes fog,underwater]
                                                 [--models KEY,...] [--steps N] [--threads 2] [--backend auto]

Each scene is imported with its true poses (calibrate --colmap, seed) into a temporary workspace; the
models train for --steps with the same seed; each is scored on the test views against the scene's ground
truth and with the cross-view consistency metrics of SPEC §6 (ΔPSNR, colour and depth variance at the SfM
anchors), both by `pipelines.evaluate.score_run`, what the eval stage reports. One JSON
line per model and scene, then summary lines per scene:

- ``quality_summary`` (hybrid against the 3dgs reference, issue #7): hybrid's clean PSNR ≥ 3dgs's + 8 dB,
  its depth AbsRel below 3dgs's, its airlight within 0.05 (max over channels) of the truth, its foggy test
  PSNR no more than 0.5 dB below 3dgs's;
- ``consistency_summary`` (full against the hybrid reference, issue #8): colour and depth variance at least
  10 % lower, ΔPSNR no worse, test PSNR and clean PSNR no more than 0.1 dB lower.

``--bench`` runs the `bench` stage (`pipelines.bench.run`, what `scatter-recon bench` runs) on each scene
instead, into ``--work``/<scene> (default: a temporary folder, removed at the end): every bench model of
``--models`` (default: all nine the build can train) for ``--steps`` (default: train's budget for the
device), the paper's tables printed and written there, then one JSON line per scene with the wall time.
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
                    threads: int, terms: dict | None = None) -> dict:
    from pipelines.evaluate import score_run
    from pipelines.train import TrainConfig, load_run, run, sh_degree_at
    from pipelines.train.config import model_spec

    options = model_spec(model).default_options("cpu")
    if options is not None:  # the medium, and full's term weights
        options = options.updated({"kind": medium, **((terms or {}) if model == "full" else {})})
    t0 = time.perf_counter()
    run_dir = run(TrainConfig(work=work, model=model, run_name=model, max_steps=steps, seed=seed, backend="cpu",
                              num_threads=threads, eval_every=0, checkpoint_every=steps, model_options=options))
    wall = time.perf_counter() - t0
    trained, dataset, cfg, step = load_run(run_dir)
    degree = sh_degree_at(step, cfg.sh_degree_interval, cfg.max_sh_degree)
    scores = score_run(trained, dataset, gt_dir=scene / "gt", sh_degree=degree, backend="cpu").metrics
    manifest = json.loads((run_dir / "manifest.json").read_text())
    return {"bench": "quality", "scene": scene.name, "model": model, "medium": medium, "steps": steps, "seed": seed,
            "threads": threads, "train_wall_s": round(wall, 1),
            "model_options": manifest["config"].get("model_options"), "num_gaussians": manifest["result"]["num_gaussians"],
            **{k: (float(f"{v:.5g}") if isinstance(v, float) else v) for k, v in scores.items()}}


def medium_bars(ref: dict, hyb: dict) -> dict:
    """Issue #7: hybrid against 3dgs."""
    return {
        "clean_psnr_gain_db": round(hyb["gt_clean_psnr"] - ref["gt_clean_psnr"], 3),
        "clean_psnr_gain_ok": hyb["gt_clean_psnr"] >= ref["gt_clean_psnr"] + 8.0,
        "depth_absrel_ok": (hyb["gt_depth_absrel"] is not None and ref["gt_depth_absrel"] is not None
                            and hyb["gt_depth_absrel"] < ref["gt_depth_absrel"]),
        "airlight_ok": hyb.get("airlight_err_max") is not None and hyb["airlight_err_max"] <= 0.05,
        "test_psnr_drop_db": round(ref["psnr"] - hyb["psnr"], 3),
        "test_psnr_ok": hyb["psnr"] >= ref["psnr"] - 0.5,
    }


def consistency_bars(hyb: dict, full: dict) -> dict:
    """Issue #8: full against hybrid (relative changes: negative is better for the variances)."""
    change = {k: round(full[k] / hyb[k] - 1, 4) for k in ("color_var", "depth_var", "delta_psnr")}
    return {
        "color_variance_change": change["color_var"], "color_variance_ok": change["color_var"] <= -0.10,
        "depth_variance_change": change["depth_var"], "depth_variance_ok": change["depth_var"] <= -0.10,
        "delta_psnr_change": change["delta_psnr"], "delta_psnr_ok": full["delta_psnr"] <= hyb["delta_psnr"],
        "test_psnr_diff_db": round(full["psnr"] - hyb["psnr"], 3),
        "test_psnr_ok": full["psnr"] >= hyb["psnr"] - 0.1,
        "clean_psnr_diff_db": round(full["gt_clean_psnr"] - hyb["gt_clean_psnr"], 3),
        "clean_psnr_ok": full["gt_clean_psnr"] >= hyb["gt_clean_psnr"] - 0.1,
        "clean_psnr_surfaces_diff_db": round(full["gt_clean_psnr_surfaces"] - hyb["gt_clean_psnr_surfaces"], 3),
        "depth_absrel_diff": round(full["gt_depth_absrel"] - hyb["gt_depth_absrel"], 4),
    }


def bench_tables(args) -> None:
    """--bench: pipelines.bench.run on each sample scene, one JSON line per scene."""
    from pipelines.bench import BenchConfig, run

    models = tuple(args.models.split(",")) if args.models else None
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.work) if args.work else Path(tmp)
        for name in args.scenes.split(","):
            out = root / name
            t0 = time.perf_counter()
            run(BenchConfig(scene=REPO / "sample_data" / name, work=out, models=models, steps=args.steps,
                            seed=args.seed, medium=MEDIUM[name], backend=args.backend, num_threads=args.threads))
            wall = time.perf_counter() - t0
            tables = json.loads((out / "tables.json").read_text(encoding="utf-8"))
            ran = sum(status == "ran" for r in tables["runs"].values() for status in r["stages"].values())
            print(json.dumps({"bench": "bench_tables", "scene": name, "medium": MEDIUM[name],
                              "models": tables["models"], "steps": tables["steps"], "seed": args.seed,
                              "device": tables["device"], "threads": args.threads, "wall_s": round(wall, 1),
                              "stages_ran": ran, "out": str(out) if args.work else None}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default="fog,underwater")
    parser.add_argument("--models", default=None, help="[3dgs,hybrid,full; with --bench: every bench model]")
    parser.add_argument("--steps", type=int, default=None, help="[2000; with --bench: train's default budget]")
    parser.add_argument("--bench", action="store_true", help="run the bench stage and print the paper's tables")
    parser.add_argument("--work", default=None, help="--bench: workspace root (default: a temporary folder)")
    parser.add_argument("--backend", default="auto", help="--bench: rasterizer (the quality mode uses cpu)")
    parser.add_argument("--lambda-hl", type=float, default=1.0, help="full's weights (SPEC §3 defaults)")
    parser.add_argument("--lambda-mf", type=float, default=0.5)
    parser.add_argument("--lambda-fr", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.bench:
        bench_tables(args)
        return
    args.models = args.models if args.models is not None else "3dgs,hybrid,full"
    args.steps = args.steps if args.steps is not None else 2000
    terms = {"lambda_hl": args.lambda_hl, "lambda_mf": args.lambda_mf, "lambda_fr": args.lambda_fr}
    for name in args.scenes.split(","):
        scene = REPO / "sample_data" / name
        with tempfile.TemporaryDirectory() as tmp:
            work = import_scene(scene, Path(tmp) / "work")
            rows = {}
            for model in args.models.split(","):
                medium = None if model == "3dgs" else MEDIUM[name]
                rows[model] = train_and_score(work, scene, model, medium, args.steps, args.seed, args.threads,
                                              terms)
                print(json.dumps(rows[model]), flush=True)
        for bench, (ref, new), bars in (("quality_summary", ("3dgs", "hybrid"), medium_bars),
                                        ("consistency_summary", ("hybrid", "full"), consistency_bars)):
            if ref in rows and new in rows:
                result = bars(rows[ref], rows[new])
                print(json.dumps({"bench": bench, "scene": name, "steps": args.steps, "reference": ref, **result,
                                  "passes": all(v for k, v in result.items() if k.endswith("_ok"))}), flush=True)


if __name__ == "__main__":
    main()
