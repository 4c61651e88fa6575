#!/usr/bin/env bash
# The GPU machine's one check: install, build, test and time the CUDA path against the CPU path.
#
#   benchmarks/device_check.sh prepare   here, with network: the wheels of benchmarks/device_wheels.txt for
#                                        Python 3.12 / x86_64 into .device/wheels, and the fog sample
#                                        calibrated and seeded into .device/work-fog (seed needs open3d)
#   benchmarks/device_check.sh           there (the device tool: carry [".device"]): every step below, each with
#                                        its own time limit, the whole inside DEVICE_CHECK_BUDGET_S (570 s)
#
# Steps: env (python, torch, CUDA) → install (the wheels into a private target, PYTHONPATH) → native (the CPU
# rasterizer's build) → gsplat (its CUDA extension, built for this GPU's architecture only) → tests (pytest -m
# cuda) → bench_cuda (raster CPU vs CUDA, and 1 vs N GPUs) → train (3dgs and hybrid on the fog sample, short).
# Without CUDA the GPU steps are recorded as skipped and train runs a few CPU steps instead, so that every
# other part of the script is exercised anywhere (tests/test_device_check.py does that on the CPU).
# Results: $OUT/device_check.json (OUT is set by the device tool; else .device/results), with each step's
# status, seconds and note, the test summary, bench_cuda's JSON lines and the training runs' numbers.
set -uo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
DEVICE_DIR=${DEVICE_DIR:-$REPO/.device}
PY=${PYTHON:-python3}

if [ "${1:-run}" = "prepare" ]; then
    set -e
    mkdir -p "$DEVICE_DIR/wheels"
    specs=$(grep -v '^#' benchmarks/device_wheels.txt | grep -v '^ *$')
    # shellcheck disable=SC2086
    "$PY" -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
        --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
        --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d "$DEVICE_DIR/wheels" $specs
    rm -rf "$DEVICE_DIR/work-fog"
    "$PY" -m scattercli -q calibrate sample_data/fog/images -o "$DEVICE_DIR/work-fog" --colmap sample_data/fog/sparse/0
    "$PY" -m scattercli -q seed "$DEVICE_DIR/work-fog"
    du -sh "$DEVICE_DIR"
    echo "prepared $DEVICE_DIR: carry it to the GPU machine (device tool: carry [\".device\"])"
    exit 0
fi

BUDGET=${DEVICE_CHECK_BUDGET_S:-570}
RESULTS=${OUT:-$DEVICE_DIR/results}
mkdir -p "$RESULTS"
STEPS="$RESULTS/steps.tsv"
: > "$STEPS"
START=$(date +%s)
SITE=$(mktemp -d /tmp/scatter-site.XXXXXX)
export PYTHONPATH="$SITE:$REPO${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONUNBUFFERED=1

left() { echo $(( BUDGET - ($(date +%s) - START) )); }

# step NAME LIMIT_S COMMAND...: runs COMMAND with at most LIMIT_S (or what is left of the budget), logs to
# RESULTS/NAME.log and records "NAME<TAB>status<TAB>seconds<TAB>note" (note: the log's last line)
step() {
    local name=$1 limit=$2; shift 2
    local rest; rest=$(left)
    if [ "$rest" -lt 15 ]; then
        printf '%s\tskipped\t0\tout of time (budget %ss)\n' "$name" "$BUDGET" >> "$STEPS"; return 1
    fi
    [ "$limit" -gt "$rest" ] && limit=$rest
    local t0 rc; t0=$(date +%s)
    timeout --kill-after=10 "$limit" "$@" > "$RESULTS/$name.log" 2>&1; rc=$?
    local secs=$(( $(date +%s) - t0 )) status=ok
    [ $rc -ne 0 ] && status="failed($rc)"
    [ $rc -eq 124 ] && status="timeout(${limit}s)"
    local note; note=$(grep -v '^\s*$' "$RESULTS/$name.log" | tail -n 1 | tr '\t' ' ' | cut -c1-300)
    printf '%s\t%s\t%s\t%s\n' "$name" "$status" "$secs" "$note" >> "$STEPS"
    return $rc
}
skip() { printf '%s\tskipped\t0\t%s\n' "$1" "$2" >> "$STEPS"; }

# --- env
step env 60 "$PY" -c "
import platform, sys, torch
print('python', platform.python_version(), '| torch', torch.__version__, '| cuda', torch.cuda.is_available(),
      '|', torch.cuda.get_device_name() if torch.cuda.is_available() else 'no GPU', '| devices', torch.cuda.device_count())"
CUDA=$("$PY" -c "import torch; print(int(torch.cuda.is_available()))" 2>/dev/null || echo 0)

# --- install: the wheels this interpreter can take (pip refuses the whole set if one does not fit)
install_wheels() {
    shopt -s nullglob
    local all=("$DEVICE_DIR"/wheels/*.whl) fit=() other=()
    if [ ${#all[@]} -eq 0 ]; then echo "no wheels in $DEVICE_DIR/wheels (run: benchmarks/device_check.sh prepare)"; return 3; fi
    for w in "${all[@]}"; do
        if "$PY" -c "import sys; from packaging.tags import sys_tags; from packaging.utils import parse_wheel_filename
sys.exit(0 if set(parse_wheel_filename(sys.argv[1].rsplit('/', 1)[-1])[3]) & set(sys_tags()) else 1)" "$w"
        then fit+=("$w"); else other+=("$(basename "$w")"); fi
    done
    if [ ${#fit[@]} -gt 0 ]; then
        "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$SITE" "${fit[@]}" || return 1
    fi
    echo "installed ${#fit[@]} wheel(s) into $SITE${other:+; not for this interpreter: ${other[*]}}"
}
export -f install_wheels
export DEVICE_DIR PY SITE
step install 180 bash -c install_wheels

# --- the native CPU rasterizer (the reference the CUDA path is compared with)
step native 240 "$PY" -c "
from pipelines.raster import available_backends
print('backends:', ', '.join(available_backends()))
assert 'cpu' in available_backends(), 'the native CPU rasterizer did not build'"

# --- gsplat's CUDA extension, for this GPU's architecture only (a fraction of a build for every arch)
if [ "$CUDA" = "1" ]; then
    ARCH=$("$PY" -c "import torch; print('%d.%d' % torch.cuda.get_device_capability())")
    export TORCH_CUDA_ARCH_LIST=$ARCH MAX_JOBS=${MAX_JOBS:-$(nproc)}
    step gsplat 420 "$PY" -c "
import time; t = time.time()
from gsplat.cuda._backend import _C
assert _C is not None, 'gsplat CUDA extension unavailable'
print('gsplat extension for sm_$ARCH built/loaded in %.0f s' % (time.time() - t))"
else
    skip gsplat "no CUDA device"
fi

# --- the CUDA tests (they skip themselves without CUDA and gsplat)
if [ "$CUDA" = "1" ]; then
    # only the files that hold CUDA tests: the others import what the GPU machine lacks (open3d)
    step tests 240 "$PY" -m pytest -q -p no:cacheprovider -m cuda -rs $(grep -l "mark.cuda" tests/test_*.py)
else
    skip tests "no CUDA device"
fi

# --- bench_cuda: raster CPU vs CUDA, and training on 1 vs N GPUs
if [ "$CUDA" = "1" ]; then
    step bench_cuda 240 "$PY" benchmarks/bench_cuda.py --train-work "$DEVICE_DIR/work-fog"
else
    skip bench_cuda "no CUDA device"
fi

# --- a short training run of 3dgs and hybrid on the prepared fog sample (CPU: a few steps, as a smoke test)
WORK=$(mktemp -d /tmp/scatter-work.XXXXXX)/work-fog  # a copy: the carried folder stays as prepared
trap 'rm -rf "$(dirname "$WORK")"' EXIT
[ -d "$DEVICE_DIR/work-fog/seed" ] && cp -r "$DEVICE_DIR/work-fog" "$WORK"
if [ ! -d "$WORK/seed" ]; then
    skip train_3dgs "no prepared work folder $DEVICE_DIR/work-fog (run: benchmarks/device_check.sh prepare)"
    skip train_hybrid "no prepared work folder $DEVICE_DIR/work-fog"
else
    if [ "$CUDA" = "1" ]; then TRAIN=(--backend cuda --max-steps 2000 --eval-every 1000); else TRAIN=(--backend auto --max-steps 20 --eval-every 0); fi
    for model in 3dgs hybrid; do
        step "train_$model" 200 "$PY" -m scattercli train "$WORK" --model "$model" --run-name "check-$model" --force \
            --checkpoint-every 100000 "${TRAIN[@]}"
    done
fi

# --- the summary
"$PY" - "$RESULTS" "$CUDA" "$START" "$WORK" <<'PYEOF'
import json, os, sys, time
from pathlib import Path
results, cuda, start, work = Path(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3]), Path(sys.argv[4])
steps = {}
for line in (results / "steps.tsv").read_text().splitlines():
    name, status, secs, note = (line.split("\t") + [""])[:4]
    steps[name] = {"status": status, "seconds": int(secs), "note": note}
summary = {"cuda": cuda, "total_s": int(time.time()) - start, "steps": steps}
bench = results / "bench_cuda.log"
if bench.exists():
    summary["bench_cuda"] = [json.loads(l) for l in bench.read_text().splitlines() if l.startswith("{")]
for model in ("3dgs", "hybrid"):
    manifest = work / "train" / f"check-{model}" / "manifest.json"
    if manifest.exists():
        m = json.loads(manifest.read_text())
        summary[f"train_{model}"] = {"status": m.get("status"), **{k: m.get("result", {}).get(k) for k in
                                     ("steps", "train_s", "num_gaussians", "test_psnr")}}
failed = [n for n, s in steps.items() if s["status"] not in ("ok", "skipped")]
summary["ok"] = not failed
summary["out_of_time"] = [n for n, s in steps.items() if s["note"].startswith("out of time")]
(results / "device_check.json").write_text(json.dumps(summary, indent=1) + "\n")
print(json.dumps({"ok": summary["ok"], "cuda": cuda, "total_s": summary["total_s"],
                  "steps": {n: s["status"] for n, s in steps.items()}}))
sys.exit(1 if failed else 0)
PYEOF
