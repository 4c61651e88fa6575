"""Is `full` more consistent than `hybrid` on scenes nobody tuned on (issue 23)? And does per-view appearance
take a camera's exposure changes off the scene?

    .venv/bin/python benchmarks/bench_consistency.py                                   # full vs hybrid, the sweep
    .venv/bin/python benchmarks/bench_consistency.py --variants hybrid,full,full-no-hl,full-no-mf,full-no-fr,full-no-mv,full-paper-hl
    .venv/bin/python benchmarks/bench_consistency.py --jitter 0.1 --variants full,full-affine
    .venv/bin/python benchmarks/bench_consistency.py --scenes fog-light,water-clear --steps 500

The scenes are `bench_generalize.py`'s sweep (`SCENES` there: none has a sample's settings), made once by
`synth` and cached with their true poses imported and seeded; ``--jitter S`` makes them again with
``--exposure-jitter S`` (a per-view RGB gain on the photos only). Every variant trains with the same
poses, steps and seed and is scored by `eval --gt`: test PSNR, ΔPSNR, and the colour and depth variances
at the held-out anchors (every 5th SfM track, which no loss reads: SPEC §6), clean PSNR on the surfaces,
depth AbsRel. One JSON line per scene with each variant's numbers and the changes of ``--compare`` against
``--reference`` (relative for the variances, differences for the rest), then one summary line: median
and worst scene of each change and issue 23's goals checked (``--jitter``: the appearance goals).
"""

from __future__ import annotations

import argparse
import json
import shlex
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_generalize import MODES, REPO, SCENES, _cli, _emit, make_scene  # noqa: E402

# variant -> (train --model, its flags)
VARIANTS: dict[str, tuple[str, list[str]]] = {
    "3dgs": ("3dgs", []),
    "hybrid": ("hybrid", []),
    "full": ("full", []),
    "full-no-hl": ("full", ["--no-hl"]),
    "full-no-mf": ("full", ["--no-mf"]),
    "full-no-fr": ("full", ["--no-fr"]),
    "full-no-mv": ("full", ["--no-mv"]),
    "full-paper-hl": ("full", ["--hl-form", "paper"]),
    "hybrid-affine": ("hybrid", ["--appearance", "affine"]),
    "full-affine": ("full", ["--appearance", "affine"]),
    "3dgs-affine": ("3dgs", ["--appearance", "affine"]),
}
KEYS = ("test_psnr", "delta_psnr", "color_var", "depth_var", "clean_surfaces", "absrel", "airlight_err", "step_ms")
RELATIVE = ("color_var", "depth_var")  # changes in per cent; the others as differences


def train_and_score(scene: Path, work: Path, kind: str, variant: str, steps: int, seed: int, extra: list[str]
                    ) -> dict[str, object]:
    model, flags = VARIANTS[variant]
    medium = [] if model == "3dgs" else ["--medium", "water" if kind == "water" else "fog"]
    t0 = time.perf_counter()
    _cli("train", str(work), "--model", model, "--run", variant, "--max-steps", str(steps), "--seed", str(seed),
         "--eval-every", "0", "--checkpoint-every", str(steps), *medium, *flags,
         *(extra if model != "3dgs" else []), "--force")
    wall = time.perf_counter() - t0
    _cli("eval", str(work), "--run", variant, "--gt", str(scene / "gt"), "--no-lpips", "--force")
    m = json.loads((work / "eval" / variant / "metrics.json").read_text())
    result = json.loads((work / "train" / variant / "manifest.json").read_text())["result"]
    return {"test_psnr": m.get("psnr"), "psnr_affine": m.get("psnr_affine"), "delta_psnr": m.get("delta_psnr"),
            "color_var": m.get("color_var"), "depth_var": m.get("depth_var"), "anchors": m.get("anchors"),
            "clean_surfaces": m.get("gt_clean_psnr_surfaces"), "absrel": m.get("gt_depth_absrel"),
            "airlight_err": m.get("airlight_err"), "train_s": result["train_s"], "wall_s": round(wall, 1),
            "step_ms": round(1000 * result["train_s"] / max(result["steps"], 1), 2)}


def change(key: str, new, old):
    if new is None or old is None:
        return None
    if key in RELATIVE:
        return round(100.0 * (new - old) / abs(old), 2) if old else None
    return round(new - old, 4)


def summary(lines: list[dict], compare: str, reference: str, jitter: float) -> dict[str, object]:
    out: dict[str, object] = {"bench": "consistency_summary", "compare": compare, "reference": reference,
                              "jitter": jitter, "scenes": len(lines)}
    for key in KEYS:
        values = [(l["change"][key], l["scene"]) for l in lines if l["change"].get(key) is not None]
        if not values:
            continue
        # "worst" is the scene where the change is least welcome: the largest rise of a lower-is-better key
        lower_better = key in ("delta_psnr", "color_var", "depth_var", "absrel", "airlight_err", "step_ms")
        worst = max(values) if lower_better else min(values)
        out[key] = {"median": round(statistics.median(v for v, _ in values), 4), "worst": worst[0],
                    "worst_scene": worst[1]}
    goals: dict[str, bool] = {}

    def med(key):
        return out[key]["median"] if key in out else None

    def worst(key):
        return out[key]["worst"] if key in out else None

    if jitter > 0:  # issue 23: --appearance affine against none on jittered photos
        if med("clean_surfaces") is not None:
            goals["clean_surfaces_median_+2db"] = med("clean_surfaces") >= 2.0
        if med("color_var") is not None:
            goals["color_var_median_-30pct"] = med("color_var") <= -30.0
    else:  # issue 23: full against hybrid
        if med("color_var") is not None:
            goals["color_var_median_-15pct"] = med("color_var") <= -15.0
            goals["color_var_no_scene_worse"] = worst("color_var") <= 0.0
        if med("depth_var") is not None:
            goals["depth_var_median_-15pct"] = med("depth_var") <= -15.0
            goals["depth_var_no_scene_worse"] = worst("depth_var") <= 0.0
        if worst("delta_psnr") is not None:
            goals["delta_psnr_no_scene_worse"] = worst("delta_psnr") <= 0.0
        if worst("test_psnr") is not None:
            goals["test_psnr_within_0.1_everywhere"] = worst("test_psnr") >= -0.1
        if med("clean_surfaces") is not None:
            goals["clean_surfaces_median_+0.3db"] = med("clean_surfaces") >= 0.3
            goals["clean_surfaces_no_scene_worse"] = worst("clean_surfaces") >= 0.0
        if worst("absrel") is not None:
            goals["absrel_no_scene_worse"] = worst("absrel") <= 0.0
    out["goals"] = goals
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", type=Path, default=REPO / "work" / "generalize",
                        help="where the scenes and their workspaces are kept [work/generalize]")
    parser.add_argument("--scenes", default=",".join(n for n, (kind, _) in SCENES.items() if kind != "clear"),
                        help="comma-separated scene names [every fog and water scene of the sweep]")
    parser.add_argument("--variants", default=None, help=f"from {', '.join(VARIANTS)} [hybrid,full; with "
                                                         "--jitter: full,full-affine]")
    parser.add_argument("--compare", default=None, help="the variant whose changes are reported [full; with "
                                                        "--jitter: full-affine]")
    parser.add_argument("--reference", default=None, help="against this variant [hybrid; with --jitter: full]")
    parser.add_argument("--jitter", type=float, default=0.0, help="make the scenes with synth --exposure-jitter S")
    parser.add_argument("--steps", type=int, default=None, help="training steps [the sweep's 1000]")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--train-args", default="", help="more train options for the models with a medium")
    parser.add_argument("--out", type=Path, default=None, help="also append the JSON lines to this file")
    args = parser.parse_args()
    jittered = args.jitter > 0
    variants = [v for v in (args.variants or ("full,full-affine" if jittered else "hybrid,full")).split(",") if v]
    compare = args.compare or ("full-affine" if jittered else "full")
    reference = args.reference or ("full" if jittered else "hybrid")
    names = [n for n in args.scenes.split(",") if n]
    bad = [v for v in variants if v not in VARIANTS] + [n for n in names if n not in SCENES]
    if bad:
        parser.error(f"unknown variant or scene {bad[0]!r}; variants: {', '.join(VARIANTS)}; scenes: "
                     f"{', '.join(SCENES)}")
    if compare not in variants or reference not in variants:
        parser.error(f"--compare {compare} and --reference {reference} must both be among --variants")
    steps = args.steps or MODES["sweep"][2]
    extra = shlex.split(args.train_args)
    lines = []
    t0 = time.perf_counter()
    for name in names:
        kind = SCENES[name][0]
        scene, work = make_scene(args.cache, name, "sweep", {"exposure-jitter": args.jitter} if jittered else None)
        rows = {v: train_and_score(scene, work, kind, v, steps, args.seed, extra) for v in variants}
        line = {"bench": "consistency", "scene": name, "kind": kind, "jitter": args.jitter, **rows,
                "change": {k: change(k, rows[compare].get(k), rows[reference].get(k)) for k in KEYS},
                "compare": compare, "reference": reference}
        lines.append(line)
        _emit(line, args.out)
    _emit(summary(lines, compare, reference, args.jitter), args.out)
    _emit({"bench": "consistency_run", "steps": steps, "seed": args.seed, "variants": variants,
           "train_args": args.train_args, "wall_min": round((time.perf_counter() - t0) / 60, 1)}, args.out)


if __name__ == "__main__":
    main()
