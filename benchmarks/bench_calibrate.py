"""Benchmark: `scatter-recon calibrate` against the COLMAP command-line tool on the same images.

Prints one JSON line: wall time and peak memory of both, their ratio, and both registration counts.
Goal: the same images registered, and no slower than the COLMAP CLI.

``--sequence``: instead, real and synthetic sequences with the defaults, each beside what it must not be
worse than (registration, models, time):

- the 71 beer frames (540x960, a hand-held walk-around video): the defaults against the first pass alone
  (``--no-second-pass --no-overlay-mask``, which is what the defaults did before when every frame
  registered at once); the same frames with a burnt-in timestamp, with and without the overlay mask;
- the six reef frames of ../shared/data/reef6 (real underwater video frames, no poses): the defaults
  against the first pass alone;
- a synthetic underwater sequence rendered by ``synth`` (41 frames at 1280x720 along a 140-degree path):
  auto (sequential) against exhaustive matching, with the camera-centre error after similarity alignment;
- a murky synthetic scene (30 views, mean transmission 0.085): registration and the worst camera;
- pool-turn (../shared/data/pool-turn: 38 frames of a real underwater video from a robot, a 90-degree turn
  and the drive back, with the robot's true path), all frames and every 2nd: registration, time and the
  path error in cm (RMS after a similarity alignment of the camera centres onto the path; and with one
  more fitted term, the camera's fixed offset from the robot's reference point, see ``path_errors``).

Images: 25 consecutive frames of ../shared/data/beer (0053-0070, 0000-0006), resized to 540x960, the same
subset the tests use. Both tools run with one shared SIMPLE_RADIAL camera, SIFT on the CPU with
max_image_size 1600, exhaustive matching, incremental mapping, and undistortion.
The COLMAP CLI comes from Debian's `colmap` package; this script installs it with apt-get when it runs
as root and the package is missing (otherwise it says what to install).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BEER = Path(os.environ.get("SCATTER_RECON_SHARED", REPO.parent / "shared")) / "data" / "beer" / "images"


def ensure_colmap() -> str:
    exe = shutil.which("colmap")
    if exe:
        return exe
    if os.geteuid() == 0 and shutil.which("apt-get"):
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        subprocess.run(["apt-get", "update", "-qq"], check=True, env=env)
        subprocess.run(["apt-get", "install", "-y", "-qq", "colmap"], check=True, env=env, stdout=subprocess.DEVNULL)
        exe = shutil.which("colmap")
    if not exe:
        sys.exit("bench_calibrate: the COLMAP CLI is missing; install it with: sudo apt-get install colmap")
    return exe


def prepare_images(out: Path) -> list[str]:
    import cv2

    names = sorted(p.name for p in BEER.iterdir())
    chosen = names[53:] + names[:7]
    out.mkdir(parents=True)
    for name in chosen:
        image = cv2.imread(str(BEER / name), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        image = cv2.resize(image, (540, 960), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(out / name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
    return chosen


def timed(commands: list[list[str]]) -> tuple[float, float]:
    """Wall seconds and peak RSS (MB, the largest of the processes) of running ``commands`` in turn."""
    peak_kb = 0
    t0 = time.perf_counter()
    for cmd in commands:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        _, status, usage = os.wait4(proc.pid, 0)
        stderr = proc.stderr.read().decode(errors="replace")
        proc.stderr.close()
        code = os.waitstatus_to_exitcode(status)
        if code != 0:
            lines = stderr.strip().splitlines()
            # glog's fatal lines start with "F" and a date, or say "Check failed"; else the last line
            fatal = [line for line in lines if line[:1] == "F" and line[1:5].isdigit() or "Check failed" in line]
            sys.exit(f"bench_calibrate: {' '.join(cmd[:4])} failed ({code}): {(fatal or lines[-1:] or [''])[-1]}")
        peak_kb = max(peak_kb, usage.ru_maxrss)
    return time.perf_counter() - t0, peak_kb / 1024


def _calibrate(images: Path, work: Path, *flags: str) -> tuple[float, dict]:
    seconds, _ = timed([[str(Path(sys.executable).parent / "scatter-recon"), "-q", "calibrate", str(images),
                         "-o", str(work), *flags]])
    return seconds, json.loads((work / "calibrate" / "report.json").read_text())


def _centre_errors(work: Path, truth_model: Path) -> dict:
    import numpy as np

    sys.path.insert(0, str(REPO))
    from pipelines.scene import colmap as colmap_io

    truth = colmap_io.camera_centers(colmap_io.read_model(truth_model))
    got = colmap_io.camera_centers(colmap_io.read_model(work / "calibrate" / "sparse"))
    radius = colmap_io.scene_normalization(np.array(list(truth.values())))["radius"]
    err = colmap_io.centre_alignment_errors(got, truth, radius)
    return {"max_pct": round(100 * float(err.max()), 4), "rms_pct": round(100 * float(np.sqrt((err**2).mean())), 4)}


def path_errors(work: Path, images: Path, truth_csv: Path) -> dict:
    """Camera centres against a robot's path (x, z in cm, one row per frame in name order), in cm.

    ``plain``: RMS after a similarity alignment of the centres onto the path (y = 0). ``lever``: the same
    with the camera's offset from the robot's reference point as three more unknowns (a constant vector in
    the camera's frame, fitted with the similarity by alternation). A camera mounted ahead of the point the
    path follows moves on an arc while the robot turns in place, so even true centres are off the path by
    up to the offset times the turn's chord: on pool-turn the fitted offset is 23 cm behind and 7 cm below
    the camera, the same (within 1 cm) from every reconstruction measured.
    """
    import csv

    import numpy as np

    sys.path.insert(0, str(REPO))
    from pipelines.scene import colmap as colmap_io

    names = sorted(p.name for p in images.iterdir())
    with open(truth_csv, newline="") as f:
        rows = list(csv.reader(f))[1:]
    all_names = sorted(p.name for p in (truth_csv.parent / "images").iterdir())
    path = {n: np.array([float(r[0]), 0.0, float(r[1])]) for n, r in zip(all_names, rows)}
    rec = colmap_io.read_model(work / "calibrate" / "sparse")
    posed = {im.name: im for im in rec.images.values() if colmap_io.is_registered(im)}
    common = [n for n in names if n in posed and n in path]
    centres = np.array([posed[n].projection_center() for n in common])
    to_world = np.array([posed[n].cam_from_world().rotation.matrix().T for n in common])
    target = np.array([path[n] for n in common])

    def residual(offset):
        points = centres + to_world @ offset
        s, R, t = colmap_io.umeyama_similarity(points, target)
        return s, R, t, (s * (R @ points.T)).T + t - target

    s, R, t, plain = residual(np.zeros(3))
    offset = np.zeros(3)
    for _ in range(20):  # alternate: the similarity for the offset, the offset (linear) for the similarity
        s, R, t, _ = residual(offset)
        A = np.concatenate([s * R @ m for m in to_world])
        b = (target - (s * (R @ centres.T)).T - t).reshape(-1)
        offset = np.linalg.lstsq(A, b, rcond=None)[0]
    s, R, t, lever = residual(offset)
    rms = lambda e: round(float(np.sqrt((np.linalg.norm(e, axis=1) ** 2).mean())), 2)  # noqa: E731
    return {"frames": len(common), "plain_rms_cm": rms(plain), "lever_rms_cm": rms(lever),
            "lever_max_cm": round(float(np.linalg.norm(lever, axis=1).max()), 2),
            "offset_cm": [round(float(v), 1) for v in s * offset]}


FIRST_PASS_ONLY = ("--no-second-pass", "--no-overlay-mask")  # the defaults before issue 22 when all registered
REEF = BEER.parents[1] / "reef6"
POOL = BEER.parents[1] / "pool-turn"


def _one_model(report: dict) -> bool:
    """Every image registered, in the one model kept."""
    return report["registered"] == report["total"]


def _stamp_copy(source: Path, out: Path) -> None:
    """The frames with a dive-camera timestamp burnt into the top-left corner (seconds advance 3 a frame)."""
    import cv2

    out.mkdir()
    for i, path in enumerate(sorted(source.iterdir())):
        image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        text = f"2026-08-14  10:{21 + (37 + 3 * i) // 60:02d}:{(37 + 3 * i) % 60:02d}"
        scale = image.shape[0] / 720
        for colour, thickness in (((0, 0, 0), max(2, round(3 * scale))), ((255, 255, 255), max(1, round(scale)))):
            cv2.putText(image, text, (round(16 * scale), round(36 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.9 * scale,
                        colour, thickness, cv2.LINE_AA)
        cv2.imwrite(str(out / path.name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])


def _case(images: Path, work: Path, *flags: str) -> dict:
    seconds, report = _calibrate(images, work, *flags)
    return {"s": round(seconds, 2), "registered": report["registered"], "total": report["total"],
            "models_first_pass": report["models"]["first_pass"],
            "models_second_pass": report["models"].get("second_pass"),
            "joined": report["models"].get("joined", 0), "second_pass": report["second_pass"],
            "overlay": report["overlay"]["reason"], "matcher": report["matcher"]["used"],
            "pairs": report["matcher"]["pairs"], "timings_s": report["timings_s"],
            "mapper": report.get("mapper", {}).get("used"),
            "reproducible": report["determinism"]["reproducible"]}


def sequence_main() -> None:
    """Real and synthetic sequences with the defaults, each beside the run it must not be worse than."""
    if not BEER.is_dir():
        sys.exit(f"bench_calibrate: test data not found at {BEER}")
    import cv2

    with tempfile.TemporaryDirectory(prefix="bench_calibrate_seq_") as tmp:
        tmp = Path(tmp)
        frames = tmp / "beer"
        frames.mkdir()
        for path in sorted(BEER.iterdir()):
            image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
            image = cv2.resize(image, (540, 960), interpolation=cv2.INTER_AREA)
            cv2.imwrite(str(frames / path.name), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        result: dict = {"benchmark": "calibrate_sequence", "cpu_count": os.cpu_count()}
        # The 71 beer frames: the defaults against the first pass alone (what the defaults did before the
        # second pass and the overlay mask, when every frame registered in the first pass).
        result["beer"] = _case(frames, tmp / "beer_ours")
        result["beer_first_pass_only"] = _case(frames, tmp / "beer_first", *FIRST_PASS_ONLY)
        # The same frames with a burnt-in timestamp: the defaults (mask found) against no mask.
        stamped = tmp / "beer_stamped"
        _stamp_copy(frames, stamped)
        result["beer_timestamp"] = _case(stamped, tmp / "stamped_ours")
        result["beer_timestamp_unmasked"] = _case(stamped, tmp / "stamped_plain", "--no-overlay-mask")
        if REEF.is_dir():  # six real reef frames, no poses: the defaults against the first pass alone
            result["reef6"] = _case(REEF, tmp / "reef_ours")
            result["reef6_first_pass_only"] = _case(REEF, tmp / "reef_first", *FIRST_PASS_ONLY)

        scene = tmp / "synthetic"
        subprocess.run([str(Path(sys.executable).parent / "scatter-recon"), "-q", "synth", str(scene), "--preset",
                        "underwater", "--views", "41", "--size", "1280x720", "--arc", "140", "--gt", "test"],
                       check=True, stdout=subprocess.DEVNULL)
        result["synthetic_1280x720"] = _case(scene / "images", tmp / "seq_auto")
        result["synthetic_1280x720"]["centre_error"] = _centre_errors(tmp / "seq_auto", scene / "sparse" / "0")
        result["synthetic_1280x720_exhaustive"] = _case(scene / "images", tmp / "seq_exhaustive", "--matcher",
                                                        "exhaustive")
        result["synthetic_1280x720_exhaustive"]["centre_error"] = _centre_errors(tmp / "seq_exhaustive",
                                                                                 scene / "sparse" / "0")
        murky = tmp / "murky"
        subprocess.run([str(Path(sys.executable).parent / "scatter-recon"), "-q", "synth", str(murky), "--preset",
                        "underwater", "--views", "30", "--size", "320x240", "--beta-d", "0.7,0.35,0.29", "--beta-b",
                        "0.7,0.35,0.29", "--noise-std", "0.01", "--gt", "test"], check=True, stdout=subprocess.DEVNULL)
        result["murky_30"] = _case(murky / "images", tmp / "murky_ours")
        result["murky_30"]["centre_error"] = _centre_errors(tmp / "murky_ours", murky / "sparse" / "0")

        if POOL.is_dir():  # a real robot video under water with its true path: all frames, every 2nd
            every_2nd = tmp / "pool_every_2nd"
            every_2nd.mkdir()
            for path in sorted((POOL / "images").iterdir())[::2]:
                shutil.copy(path, every_2nd / path.name)
            for key, folder in (("pool_turn", POOL / "images"), ("pool_turn_every_2nd", every_2nd)):
                result[key] = _case(folder, tmp / key)
                result[key]["path_error"] = path_errors(tmp / key, folder, POOL / "gt_xz_cm.csv")
            result["pool_turn_incremental_only"] = _case(POOL / "images", tmp / "pool_inc", "--mapper", "incremental")
            result["pool_turn_global"] = _case(POOL / "images", tmp / "pool_glo", "--mapper", "global")
            result["pool_turn_global"]["path_error"] = path_errors(tmp / "pool_glo", POOL / "images",
                                                                   POOL / "gt_xz_cm.csv")

        beer, first = result["beer"], result["beer_first_pass_only"]
        result["ratio"] = round(beer["s"] / first["s"], 3)  # goal: <= 1 (within run-to-run noise, ~10 %)
        synthetic, exhaustive = result["synthetic_1280x720"], result["synthetic_1280x720_exhaustive"]
        result["goal"] = ("every case all registered in one model; beer no slower than the first pass alone; "
                          "synthetic <= 120 s and no less accurate than exhaustive; murky worst camera < 2 %; "
                          "pool-turn and every 2nd path error <= 5 cm (lever_rms_cm), pool-turn <= 90 s")
        result["meets_goal"] = bool(
            all(_one_model(result[k]) for k in ("beer", "beer_timestamp", "synthetic_1280x720", "murky_30")
                + (("reef6",) if "reef6" in result else ()))
            and result["ratio"] <= 1.1
            and synthetic["s"] <= 120
            and synthetic["centre_error"]["max_pct"] <= max(exhaustive["centre_error"]["max_pct"] * 1.1,
                                                            exhaustive["centre_error"]["max_pct"] + 0.05)
            and result["murky_30"]["centre_error"]["max_pct"] < 2.0
            and all(_one_model(result[k]) and result[k]["path_error"]["lever_rms_cm"] <= 5.0
                    for k in ("pool_turn", "pool_turn_every_2nd") if k in result)
            and result.get("pool_turn", {"s": 0})["s"] <= 90
        )
        print(json.dumps(result))


def main() -> None:
    if "--sequence" in sys.argv[1:]:
        sequence_main()
        return
    os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # the COLMAP CLI links Qt; no display here
    if not BEER.is_dir():
        sys.exit(f"bench_calibrate: test data not found at {BEER}")
    colmap = ensure_colmap()
    import pycolmap

    with tempfile.TemporaryDirectory(prefix="bench_calibrate_") as tmp:
        tmp = Path(tmp)
        names = prepare_images(tmp / "images")

        ours_s, ours_mb = timed([[str(Path(sys.executable).parent / "scatter-recon"), "-q", "calibrate",
                                  str(tmp / "images"), "-o", str(tmp / "ours"), "--matcher", "exhaustive"]])
        ours = json.loads((tmp / "ours" / "calibrate" / "report.json").read_text())

        db, sparse, dense = tmp / "colmap.db", tmp / "colmap_sparse", tmp / "colmap_dense"
        sparse.mkdir()
        cli_s, cli_mb = timed([
            [colmap, "feature_extractor", "--database_path", str(db), "--image_path", str(tmp / "images"),
             "--ImageReader.single_camera", "1", "--ImageReader.camera_model", "SIMPLE_RADIAL",
             "--SiftExtraction.use_gpu", "0", "--SiftExtraction.max_image_size", "1600"],
            [colmap, "exhaustive_matcher", "--database_path", str(db), "--SiftMatching.use_gpu", "0"],
            [colmap, "mapper", "--database_path", str(db), "--image_path", str(tmp / "images"),
             "--output_path", str(sparse)],
        ])
        models = sorted(p for p in sparse.iterdir() if p.is_dir())
        recs = [pycolmap.Reconstruction(str(m)) for m in models]
        best = max(recs, key=lambda r: r.num_reg_images()) if recs else None
        best_dir = models[recs.index(best)] if best else None
        und_s, und_mb = (0.0, 0.0)
        if best_dir is not None:
            und_s, und_mb = timed([[colmap, "image_undistorter", "--image_path", str(tmp / "images"),
                                    "--input_path", str(best_dir), "--output_path", str(dense)]])
        cli_s += und_s
        cli_mb = max(cli_mb, und_mb)
        result = {
            "benchmark": "calibrate",
            "images": len(names),
            "size": "540x960",
            "cpu_count": os.cpu_count(),
            "scatter_recon_s": round(ours_s, 2),
            "scatter_recon_peak_mb": round(ours_mb, 1),
            "scatter_recon_registered": ours["registered"],
            "colmap_cli_s": round(cli_s, 2),
            "colmap_cli_peak_mb": round(cli_mb, 1),
            "colmap_cli_registered": best.num_reg_images() if best else 0,
            "colmap_cli_version": subprocess.run([colmap, "help"], capture_output=True, text=True).stdout.splitlines()[0][:60],
            "pycolmap_version": pycolmap.__version__,
            "ratio": round(ours_s / cli_s, 3),  # < 1: scatter-recon is faster
            "goal": "same registered count, ratio <= 1",
        }
        result["meets_goal"] = result["scatter_recon_registered"] >= result["colmap_cli_registered"] and result["ratio"] <= 1.0
        print(json.dumps(result))


if __name__ == "__main__":
    main()
