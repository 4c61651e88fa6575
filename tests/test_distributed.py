"""Training on several processes with torch.distributed (gloo on the CPU), and --batch-size.

Each multi-process test starts real ranks: `scatter-recon train --devices 2` (torchrun's launcher) or the
command reference's torchrun line. The scenes are the tiny ones of test_train (no SfM tracks) and test_full (tracks,
so `full`'s haze-line anchors are live).
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from pipelines.common.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint
from pipelines.common.errors import UserError

from .test_train import BACKEND, CLI, REPO, _copy_scene, make_workspace

TORCHRUN = Path(sys.executable).parent / "torchrun"
SCHEDULE = ["--max-steps", "30", "--checkpoint-every", "10", "--eval-every", "0", "--log-every", "5",
            "--sh-degree-interval", "10", "--refine-start", "5", "--refine-stop", "40", "--refine-every", "10",
            "--reset-every", "25", "--backend", BACKEND, "--num-threads", "1"]
MEDIUM = ["--medium-grid", "8", "--medium-samples", "16", "--medium-init", "default"]
FULL = ["--model", "full", *MEDIUM, "--hl-batch", "64", "--mf-points", "64"]


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "LOCAL_RANK")}
    return {**env, "PYTHONPATH": str(REPO), "COLUMNS": "120", "OMP_NUM_THREADS": "1", **extra}


def _train(work: Path, *args: str, timeout: float = 300, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "train", str(work), *args], env=_env(**env), capture_output=True, text=True,
                          timeout=timeout)


def _model_tensors(state: dict, prefix: str = "") -> dict[str, torch.Tensor]:
    out = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(_model_tensors(value, f"{prefix}{key}/"))
        elif torch.is_tensor(value):
            out[prefix + key] = value
    return out


def _final_model(run_dir: Path) -> dict[str, torch.Tensor]:
    return _model_tensors(load_checkpoint(latest_checkpoint(run_dir / "ckpts"))["model"])


def _assert_close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], rel: float = 1e-5) -> None:
    assert a.keys() == b.keys()
    for name in a:
        x, y = a[name], b[name]
        assert x.shape == y.shape, (name, x.shape, y.shape)
        if not x.is_floating_point():
            assert torch.equal(x, y), name
            continue
        finite = torch.isfinite(x)
        assert torch.equal(finite, torch.isfinite(y)) and torch.equal(x[~finite], y[~finite]), name
        err = (x[finite] - y[finite]).abs() / x[finite].abs().clamp_min(1e-3)
        assert err.numel() == 0 or float(err.max()) <= rel, (name, float(err.max()))


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    return make_workspace(tmp_path_factory.mktemp("dist-scene"))


@pytest.fixture(scope="module")
def tracked(tmp_path_factory) -> Path:
    """A 10-view 64×48 fog scene from `synth` with exact SfM tracks, calibrated and seeded."""
    from pipelines.calibrate import CalibrateConfig
    from pipelines.calibrate import run as calibrate
    from pipelines.seed import SeedConfig
    from pipelines.seed import run as seed
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    root = tmp_path_factory.mktemp("dist-fog")
    out = synth(SynthConfig(out=root / "scene", preset="fog", views=10, size=(64, 48), num_points=300, gt="test"))
    work = root / "work"
    model_dir = out / "sparse" / "0" if (out / "sparse" / "0").is_dir() else out / "sparse"
    calibrate(CalibrateConfig(images=out / "images", work=work, colmap=model_dir))
    seed(SeedConfig(work=work))
    return work


# ---------------------------------------------------------------- 2 ranks × 1 view = 1 process × 2 views


@pytest.fixture(scope="module")
def two_ranks_full(tracked, tmp_path_factory) -> dict:
    """`full` on the tracked scene, once as 2 ranks of batch 1 (dumping each rank's final model), once as one
    process with --batch-size 2."""
    root = tmp_path_factory.mktemp("two-ranks")
    ranks_work, single_work = _copy_scene(tracked, root / "ranks"), _copy_scene(tracked, root / "single")
    dump = root / "rank-states"
    t0 = time.monotonic()
    ranks = _train(ranks_work, *FULL, *SCHEDULE, "--devices", "2", SCATTER_RECON_TEST_RANK_STATE=str(dump))
    ranks_s = time.monotonic() - t0
    assert ranks.returncode == 0, ranks.stderr
    single = _train(single_work, *FULL, *SCHEDULE, "--batch-size", "2")
    assert single.returncode == 0, single.stderr
    return {"ranks": ranks_work / "train" / "full", "single": single_work / "train" / "full", "dump": dump,
            "stderr": ranks.stderr, "seconds": ranks_s}


def test_two_ranks_of_one_view_equal_one_process_of_two(two_ranks_full):
    ranks, single = _final_model(two_ranks_full["ranks"]), _final_model(two_ranks_full["single"])
    init = load_checkpoint(list_checkpoints(two_ranks_full["single"] / "ckpts")[0][1])
    assert ranks["gaussians/means"].shape[0] == single["gaussians/means"].shape[0]
    _assert_close(ranks, single)  # Gaussians, medium, full's anchors and depth caches and its generator
    assert ranks["consistency/anchors/values"].shape[0] > 0  # the haze-line term had anchors to work on
    assert init["distributed"]["global_batch"] == 2
    manifest = json.loads((two_ranks_full["ranks"] / "manifest.json").read_text())
    assert manifest["status"] == "done"
    assert manifest["distributed"] == {"world_size": 2, "backend": "gloo", "batch_size": 1, "global_batch": 2}
    rows = [json.loads(line) for line in (two_ranks_full["ranks"] / "metrics.jsonl").read_text().splitlines()]
    single_rows = [json.loads(line) for line in (two_ranks_full["single"] / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [r["step"] for r in single_rows] == list(range(5, 31, 5))
    for a, b in zip(rows, single_rows):  # the logged loss is the mean over both views, on rank 0 as alone
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5) and a["loss_hl"] == pytest.approx(b["loss_hl"], rel=1e-5)
    assert "2 views per step (2 ranks × 1, gloo)" in two_ranks_full["stderr"]


def test_every_rank_holds_the_same_parameters_after_density_control(two_ranks_full):
    dump = two_ranks_full["dump"]
    states = [_model_tensors(torch.load(dump / f"rank-{r}.pt", weights_only=True)) for r in (0, 1)]
    n0 = load_checkpoint(list_checkpoints(two_ranks_full["ranks"] / "ckpts")[0][1])["model"]["gaussians"]["means"]
    assert states[0]["gaussians/means"].shape[0] != 300 and n0.shape[0] != 300  # density control changed N
    assert states[0].keys() == states[1].keys()
    for name in states[0]:
        assert torch.equal(states[0][name], states[1][name]), name
    # and what rank 0 checkpointed is what both hold
    final = _final_model(two_ranks_full["ranks"])
    for name in final:
        assert torch.equal(final[name], states[1][name]), name


def test_batch_size_two_is_the_mean_over_two_views_in_one_process(scene, tmp_path):
    """--batch-size 2 on one process, 3dgs: the same numbers as two ranks of one view (bitwise here: two
    gradients are added in the same order either way), and a different run from batch 1."""
    from pipelines.train import run

    from .test_train import _cfg

    two = run(_cfg(_copy_scene(scene, tmp_path / "b2"), batch_size=2, num_threads=1))
    one = run(_cfg(_copy_scene(scene, tmp_path / "b1"), num_threads=1))
    ranks_work = _copy_scene(scene, tmp_path / "ranks")
    ranks = _train(ranks_work, "--max-steps", "30", "--checkpoint-every", "10", "--eval-every", "15",
                   "--log-every", "5", "--sh-degree-interval", "10", "--refine-start", "5", "--refine-stop", "40",
                   "--refine-every", "10", "--reset-every", "25", "--backend", BACKEND, "--num-threads", "1",
                   "--devices", "2")
    assert ranks.returncode == 0, ranks.stderr
    a, b, c = _final_model(two), _final_model(one), _final_model(ranks_work / "train" / "3dgs")
    for name in a:
        assert torch.equal(a[name], c[name]), name
    assert not all(a[k].shape == b[k].shape and torch.equal(a[k], b[k]) for k in a)
    assert json.loads((two / "manifest.json").read_text())["config"]["batch_size"] == 2


# ---------------------------------------------------------------- resume with another number of ranks, kills


def test_killed_rank_stops_the_run_and_resume_works_with_any_number_of_ranks(tracked, tmp_path):
    """2 ranks, rank 1 SIGKILLed at step 15: one line names it, well inside the timeout; the step-10
    checkpoint is intact; 1 process resumes it. Then 1 process killed at step 15, resumed by 2 ranks."""
    work = _copy_scene(tracked, tmp_path / "w")
    run_dir = work / "train" / "hybrid"
    args = ["--model", "hybrid", *MEDIUM, *SCHEDULE, "--dist-timeout", "120"]
    t0 = time.monotonic()
    killed = _train(work, *args, "--devices", "2", SCATTER_RECON_TEST_KILL="1:15")
    assert killed.returncode != 0 and time.monotonic() - t0 < 100
    errors = [line for line in killed.stderr.splitlines() if line.startswith("error:")]
    assert errors[-1] == ("error: train with 2 processes stopped: rank 1 was killed by SIGKILL, and the other "
                          "ranks were stopped"), killed.stderr
    assert "Traceback" not in killed.stderr
    assert [s for s, _ in list_checkpoints(run_dir / "ckpts")] == [10]
    assert load_checkpoint(run_dir / "ckpts" / "step-000000010.pt")["distributed"]["world_size"] == 2
    assert json.loads((run_dir / "manifest.json").read_text())["status"] == "running"

    one = _train(work, *args, "--resume")
    assert one.returncode == 0, one.stderr
    assert "the checkpoint's run had 2 process(es) and 2 view(s) per step; from step 11 on it has 1 and 1" in one.stderr
    manifest = json.loads((run_dir / "manifest.json").read_text())
    assert manifest["status"] == "done" and manifest["result"]["steps"] == 30
    assert manifest["distributed"]["world_size"] == 1

    # and the other way round: one process killed, two ranks resume
    other = _copy_scene(tracked, tmp_path / "w2")
    killed = _train(other, *args, SCATTER_RECON_TEST_KILL="0:15")
    assert killed.returncode == -9
    two = _train(other, *args, "--resume", "--devices", "2")
    assert two.returncode == 0, two.stderr
    assert "the checkpoint's run had 1 process(es) and 1 view(s) per step; from step 11 on it has 2 and 2" in two.stderr
    manifest = json.loads((other / "train" / "hybrid" / "manifest.json").read_text())
    assert manifest["status"] == "done" and manifest["distributed"]["world_size"] == 2
    rows = [json.loads(line) for line in (other / "train" / "hybrid" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(5, 31, 5))


def test_a_hung_rank_stops_the_others_after_the_collective_timeout(tracked, tmp_path):
    """Rank 1 stops (SIGSTOP) at step 15: rank 0 gives up after --dist-timeout 5 s with a line that says so,
    torchrun's failure handling ends the hung rank, and the run exits instead of waiting forever."""
    work = _copy_scene(tracked, tmp_path)
    t0 = time.monotonic()
    hung = _train(work, "--model", "hybrid", *MEDIUM, *SCHEDULE, "--devices", "2", "--dist-timeout", "5",
                  timeout=240, SCATTER_RECON_TEST_KILL="1:15:stop")
    assert hung.returncode != 0 and time.monotonic() - t0 < 120, hung.stderr
    errors = [line for line in hung.stderr.splitlines() if line.startswith("error:")]
    assert errors[0].startswith("error: rank 0 of 2: the loss of step 15 failed, another rank died, hung for more "
                                "than --dist-timeout 5 s or left"), hung.stderr
    assert errors[-1].startswith("error: train with 2 processes stopped: rank 0 exited with status 1")
    assert [s for s, _ in list_checkpoints(work / "train" / "hybrid" / "ckpts")] == [10]


# ---------------------------------------------------------------- torchrun's command line


def _readme_torchrun_lines() -> list[str]:
    """The torchrun lines of the command reference (docs/commands.md, which the README links)."""
    text = (REPO / "docs" / "commands.md").read_text(encoding="utf-8")
    return [line.strip() for line in text.splitlines() if line.strip().startswith("torchrun ")]


def test_readme_torchrun_line_runs_as_typed(scene, tmp_path):
    """The command reference's one-machine torchrun line, word for word (its work/ is this scene), with a short schedule
    appended: torchrun passes every option on, and the run lands in WORK/train/<--run-name>."""
    single = [line for line in _readme_torchrun_lines() if "--nnodes" not in line]
    assert single, "docs/commands.md has no one-machine torchrun line"
    argv = shlex.split(single[0])
    assert argv[:3] == ["torchrun", "--nproc-per-node", "2"] and "work/" in argv
    work = _copy_scene(scene, tmp_path / "work")
    argv = [str(TORCHRUN), *[str(work) if a == "work/" else a for a in argv[1:]],
            "--max-steps", "20", "--eval-every", "0", "--backend", BACKEND]
    if "--model" in argv and argv[argv.index("--model") + 1] in ("hybrid", "full"):
        argv += MEDIUM
    done = subprocess.run(argv, env=_env(), capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    name = argv[argv.index("--run-name") + 1]
    manifest = json.loads((work / "train" / name / "manifest.json").read_text())
    assert manifest["status"] == "done" and manifest["distributed"]["world_size"] == 2

    # the trap the command reference warns of: torchrun itself refuses --run before the module starts
    trap = subprocess.run([str(TORCHRUN), "--nproc-per-node", "2", "-m", "scattercli", "train", str(work), "--run",
                           "x"], env=_env(), capture_output=True, text=True, timeout=120)
    assert trap.returncode == 2 and "ambiguous option: --run could match --run-path" in trap.stderr


def test_multi_node_example_parses_with_torchrun():
    from torch.distributed.run import get_args_parser

    multi = [line for line in _readme_torchrun_lines() if "--nnodes" in line]
    assert multi, "docs/commands.md has no multi-node torchrun example"
    args = get_args_parser().parse_args(shlex.split(multi[0])[1:])
    assert args.module and args.training_script == "scattercli" and args.rdzv_backend == "c10d"
    assert args.training_script_args[0] == "train" and "--run-name" in args.training_script_args


def test_no_option_of_train_is_an_ambiguous_torchrun_prefix():
    """Every option string of `scatter-recon` and `train`, after `-m scattercli`, reaches train unchanged —
    except --run, which torchrun's parser refuses as an abbreviation (hence --run-name)."""
    from torch.distributed.run import get_args_parser

    from scattercli.commands.train import command as train
    from scattercli.main import cli

    refused = []
    names = [o for p in [*cli.params, *train.params] for o in [*p.opts, *p.secondary_opts] if o.startswith("-")]
    assert "--batch-size" in names and "--run-name" in names and "--devices" in names
    for name in names:
        tail = ["train", "work", name, "1"]
        try:
            args = get_args_parser().parse_args(["--nproc-per-node", "2", "-m", "scattercli", *tail])
        except SystemExit:
            refused.append(name)
            continue
        assert args.training_script_args == tail, name
    assert refused == ["--run"]


# ---------------------------------------------------------------- checks


def test_bad_batch_options_are_refused_before_anything_is_written(scene, tmp_path):
    work = _copy_scene(scene, tmp_path)
    for args, fragment in ((["--batch-size", "0"], "--batch-size must be at least 1"),
                           (["--devices", "0"], "--devices must be at least 1"),
                           (["--dist-timeout", "0"], "--dist-timeout must be positive"),
                           (["--model", "nerf", "--batch-size", "2"], "--batch-size and several processes")):
        done = _train(work, *args, "--max-steps", "5", timeout=120)
        assert done.returncode == 2, done.stderr
        lines = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and fragment in lines[0], done.stderr
    assert not (work / "train").exists()
    missing = _train(tmp_path / "nothing", "--devices", "2", timeout=120)
    lines = [line for line in missing.stderr.splitlines() if line.strip()]
    assert missing.returncode == 2 and len(lines) == 1 and "no finished calibrate stage" in lines[0], missing.stderr
    under = _train(work, "--devices", "2", "--max-steps", "5", timeout=120, WORLD_SIZE="2", RANK="0",
                   LOCAL_RANK="0", MASTER_ADDR="127.0.0.1", MASTER_PORT="1")
    assert under.returncode == 2 and "under torchrun leave it out" in under.stderr


def test_a_world_without_torchrun_variables_is_refused(scene, tmp_path):
    from pipelines.train import run

    from .test_train import _cfg

    os.environ.update(WORLD_SIZE="2", RANK="0")
    try:
        with pytest.raises(UserError, match="MASTER_ADDR is not set: start the ranks with torchrun"):
            run(_cfg(_copy_scene(scene, tmp_path), max_steps=2))
    finally:
        for key in ("WORLD_SIZE", "RANK"):
            os.environ.pop(key, None)


def test_strip_option():
    from pipelines.common.distributed import strip_option

    assert strip_option(["train", "w", "--devices", "2", "--seed", "1"], "--devices") == ["train", "w", "--seed", "1"]
    assert strip_option(["-q", "train", "w", "--devices=4"], "--devices") == ["-q", "train", "w"]


def test_ctrl_c_checkpoints_on_every_rank_and_exits_130(scene, tmp_path):
    """Ctrl-C in the terminal (SIGINT to the whole process group: the launcher and both ranks): the ranks
    agree on the step, rank 0 checkpoints it, and the run says so and exits 130; --resume then finishes."""
    import signal

    work = _copy_scene(scene, tmp_path)
    run_dir = work / "train" / "3dgs"
    args = [*CLI, "train", str(work), "--max-steps", "100000", "--checkpoint-every", "100000", "--eval-every", "0",
            "--backend", BACKEND, "--devices", "2", "--max-gaussians", "400"]
    proc = subprocess.Popen(args, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)
    t0 = time.monotonic()
    while not (run_dir / "metrics.jsonl").exists() or not (run_dir / "metrics.jsonl").read_text().strip():
        assert proc.poll() is None and time.monotonic() - t0 < 120, proc.communicate()[1]
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 2 and "interrupted at step" in errors[0] and "interrupted by SIGINT" in errors[1], err
    step = int(errors[0].split("interrupted at step ")[1].split(";")[0])
    assert [s for s, _ in list_checkpoints(run_dir / "ckpts")] == [step]
    assert json.loads((run_dir / "manifest.json").read_text())["status"] == "interrupted"
    saved = load_checkpoint(run_dir / "ckpts" / f"step-{step:09d}.pt")
    assert saved["step"] == step and saved["distributed"]["world_size"] == 2
