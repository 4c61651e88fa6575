"""`bench` (issue #10): on a small synthetic fog scene with ground truth, imported with its true poses,
the tables it writes (rows, headers, the values of each eval's metrics.json unchanged), the report page,
a second bench with one more model that trains only that one, the relative change of full against
hybrid, `--train-args` giving the runs `scatter-recon train` gives, and the one-line errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from click.testing import CliRunner

from .conftest import assert_clean_failure
from .test_train import BACKEND, REPO

W, H = 64, 48
STEPS = 30
TWO = ("3dgs", "hybrid")
TABLE_FILES = ("table1.md", "table2.md", "table3.md", "table_gt.md", "table_cost.md")


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Path:
    """A 10-view 64×48 fog scene from `synth`: images/, sparse/0 (true poses), gt/, metadata.json."""
    from pipelines.synthesize import SynthConfig
    from pipelines.synthesize import run as synth

    root = tmp_path_factory.mktemp("bench")
    return synth(SynthConfig(out=root / "scene", preset="fog", views=10, size=(W, H), num_points=300, gt="all"))


def _config(scene: Path, out: Path, models, **kw):
    from pipelines.bench import BenchConfig

    return BenchConfig(scene=scene, work=out, models=tuple(models), steps=STEPS, backend=BACKEND, lpips=False,
                       num_threads=1, **kw)


@pytest.fixture(scope="module")
def benched(scene, tmp_path_factory) -> Path:
    """bench 3dgs,hybrid for 30 steps (the Python entry point)."""
    from pipelines.bench import run

    out = tmp_path_factory.mktemp("bench_out") / "out"
    assert run(_config(scene, out, TWO)) == out
    return out


def _tables(out: Path) -> dict:
    return json.loads((out / "tables.json").read_text(encoding="utf-8"))


def _md_rows(path: Path) -> tuple[list[str], list[list[str]]]:
    """(header cells, body rows' cells) of the one markdown table in a file."""
    lines = [line for line in path.read_text(encoding="utf-8").splitlines() if line.startswith("|")]
    split = [[c.strip() for c in line.strip("|").split(" | ")] for line in lines]
    return split[0], split[2:]


# ---------------------------------------------------------------- the files


def test_every_table_has_its_rows_and_headers(scene, benched):
    from pipelines import __version__

    for name in (*TABLE_FILES, "tables.json", "report.html"):
        assert (benched / name).is_file(), name
    assert not list(benched.glob(".*.tmp")), "a temporary file was left behind"
    expected = {
        "table1.md": (["Model", "PSNR (dB) ↑", "SSIM ↑", "LPIPS ↓"], ["3DGS", "Hybrid (w/o consistency)"]),
        "table2.md": (["Model", "ΔPSNR (dB) ↓", "Colour variance ↓", "Depth variance ↓"],
                      ["3DGS", "Hybrid (w/o consistency)"]),
        # the ablation table lists only full and its variants, and hybrid as "without all terms"
        "table3.md": (["Model", "PSNR (dB) ↑", "ΔPSNR (dB) ↓", "Colour variance ↓", "Depth variance ↓"],
                      ["Hybrid (w/o consistency)"]),
        "table_gt.md": (["Model", "Clean PSNR (dB) ↑", "Depth AbsRel ↓", "Airlight error ↓"],
                        ["3DGS", "Hybrid (w/o consistency)"]),
        "table_cost.md": (["Model", "Training time (s)", "Steps", "Gaussians", "Render FPS"],
                          ["3DGS", "Hybrid (w/o consistency)"]),
    }
    for name, (headers, names) in expected.items():
        head, rows = _md_rows(benched / name)
        assert head == headers, name
        assert [r[0] for r in rows] == names, name  # no relative-change row: full was not run
        assert all(len(r) == len(headers) for r in rows), name
    head, rows = _md_rows(benched / "table_cost.md")
    assert [r[2] for r in rows] == [str(STEPS)] * 2
    _, rows = _md_rows(benched / "table1.md")
    assert [r[3] for r in rows] == ["—", "—"]  # --no-lpips
    _, rows = _md_rows(benched / "table_gt.md")
    assert rows[0][3] == "—" and rows[1][3] != "—"  # 3dgs has no airlight, hybrid has
    doc = _tables(benched)
    assert doc["models"] == list(TWO) and doc["names"] == {"3dgs": "3DGS", "hybrid": "Hybrid (w/o consistency)"}
    assert (doc["steps"], doc["seed"], doc["medium"], doc["poses"]) == (STEPS, 0, "fog", "imported")
    assert doc["device"] == "cpu" and doc["tool_version"] == __version__ and doc["scene"] == str(scene.resolve())
    assert set(doc["tables"]) == {Path(f).stem for f in TABLE_FILES}
    for table in doc["tables"].values():
        assert table["relative_change"] is None


def test_table_numbers_are_the_recorded_values(benched):
    from pipelines.common.stage import read_manifest

    doc = _tables(benched)
    checked = 0
    for table_id, table in doc["tables"].items():
        for key, row in table["rows"].items():
            sources = {"metrics": json.loads((benched / "eval" / key / "metrics.json").read_text()),
                       "train": read_manifest(benched / "train" / key)["result"],
                       "render": read_manifest(benched / "render" / key)["extra"]}
            for column in table["columns"]:
                value = row["values"][column["key"]]
                assert value == sources[column["source"]].get(column["key"]), (table_id, key, column["key"])
                checked += value is not None
    assert checked >= 25  # psnr, ssim, consistency, ground truth, cost: real numbers, not Nones
    metrics = json.loads((benched / "eval" / "hybrid" / "metrics.json").read_text())
    assert doc["tables"]["table_gt"]["rows"]["hybrid"]["values"]["gt_clean_psnr"] == metrics["gt_clean_psnr"]
    assert metrics["gt_clean_psnr"] is not None and metrics["delta_psnr"] > 0  # two test views


def test_report_page_links_each_eval_report_and_opens_offline(benched):
    from pipelines.io.report import referenced_files

    page = (benched / "report.html").read_text(encoding="utf-8")
    assert "http://" not in page and "https://" not in page
    files = referenced_files(benched / "report.html")
    assert files and all(f.is_file() for f in files), [f for f in files if not f.is_file()]
    for key in TWO:
        assert f'href="eval/{key}/report.html"' in page
        assert (benched / "eval" / key / "report.html").resolve() in files
    for title in ("Table I", "Table II", "Table III", "Against the ground truth", "Cost"):
        assert title in page


# ---------------------------------------------------------------- a second bench


def test_rerun_with_one_more_model_trains_only_that_one(scene, benched):
    from scattercli.main import cli

    def stamps():
        return {(stage, key): ((benched / stage / key / "manifest.json").stat().st_mtime_ns,
                               json.loads((benched / stage / key / "manifest.json").read_text())["started"])
                for stage in ("train", "render", "eval") for key in TWO}

    before = stamps()
    upstream = {s: (benched / s / "manifest.json").stat().st_mtime_ns for s in ("calibrate", "seed")}
    result = CliRunner().invoke(cli, ["bench", str(scene), "-o", str(benched), "--models", "3dgs,hybrid,full",
                                      "--steps", str(STEPS), "--backend", BACKEND, "--no-lpips", "--num-threads", "1"])
    assert result.exit_code == 0, result.output
    assert stamps() == before  # nothing of 3dgs or hybrid ran again
    assert {s: (benched / s / "manifest.json").stat().st_mtime_ns for s in upstream} == upstream
    assert "Ours (full)" in result.output and "report.html" in result.output  # the tables were printed
    doc = _tables(benched)
    assert doc["runs"]["3dgs"]["stages"] == {"train": "up to date", "render": "up to date", "eval": "up to date"}
    assert doc["runs"]["full"]["stages"] == {"train": "ran", "render": "ran", "eval": "ran"}
    assert json.loads((benched / "train" / "full" / "manifest.json").read_text())["result"]["steps"] == STEPS

    # now full and hybrid are both rows: the relative change, (full − hybrid) / |hybrid| in per cent
    full = json.loads((benched / "eval" / "full" / "metrics.json").read_text())
    hybrid = json.loads((benched / "eval" / "hybrid" / "metrics.json").read_text())
    table1 = doc["tables"]["table1"]
    assert list(table1["rows"]) == ["3dgs", "hybrid", "full"]
    for key in ("psnr", "ssim"):
        assert table1["relative_change"]["percent"][key] == pytest.approx(
            (full[key] - hybrid[key]) / abs(hybrid[key]) * 100, rel=1e-12)
    assert list(doc["tables"]["table3"]["rows"]) == ["full", "hybrid"]
    _, rows = _md_rows(benched / "table1.md")
    assert [r[0] for r in rows] == ["3DGS", "Hybrid (w/o consistency)", "Ours (full)",
                                    "Relative change, Ours (full) vs Hybrid"]
    psnr_change = (full["psnr"] - hybrid["psnr"]) / abs(hybrid["psnr"]) * 100
    assert rows[-1][1] == f"{psnr_change:+.2f} %"


# ---------------------------------------------------------------- the tables on their own


def test_relative_change_is_full_against_hybrid_in_percent():
    from pipelines.io.tables import build_tables, cells, relative_change

    assert relative_change(11.0, 10.0) == pytest.approx(10.0)
    assert relative_change(9.0, -10.0) == pytest.approx(190.0)  # |hybrid| in the denominator
    assert relative_change(2e-4, 4e-4) == pytest.approx(-50.0)
    for value, reference in ((1.0, 0.0), (None, 1.0), (1.0, None), (math.nan, 1.0), (1.0, math.inf), ("x", 1.0)):
        assert relative_change(value, reference) is None
    metrics = {"full": {"psnr": 26.5, "ssim": 0.9, "lpips": None, "delta_psnr": 1.5, "color_var": 3e-4,
                        "depth_var": 6e-4},
               "hybrid": {"psnr": 25.0, "ssim": 0.8, "lpips": 0.2, "delta_psnr": 2.0, "color_var": 4e-4,
                          "depth_var": 0.0},
               "full-no-mf": {"psnr": 26.0}}
    runs = {k: {"metrics": m, "train": {"train_s": 10.0 if k == "full" else 8.0}, "render": {}}
            for k, m in metrics.items()}
    doc = build_tables(runs, {"scene": "s"})
    assert "table_gt" not in doc["tables"]  # no ground truth anywhere
    assert list(doc["tables"]["table3"]["rows"]) == ["full", "full-no-mf", "hybrid"]
    for table in doc["tables"].values():
        change = table["relative_change"]
        assert change["model"] == "full" and change["reference"] == "hybrid"
        for column in table["columns"]:
            source = "train" if column["source"] == "train" else "metrics"
            new, ref = (runs[k][source].get(column["key"]) for k in ("full", "hybrid"))
            if new is None or ref in (None, 0.0):
                assert change["percent"][column["key"]] is None
            else:
                assert change["percent"][column["key"]] == (new - ref) / abs(ref) * 100
    assert doc["tables"]["table_cost"]["relative_change"]["percent"]["train_s"] == pytest.approx(25.0)
    headers, rows = cells(doc["tables"]["table1"])
    assert rows[-1] == ["Relative change, Ours (full) vs Hybrid", "+6.00 %", "+12.50 %", "—"]
    headers, rows = cells(doc["tables"]["table2"])
    assert rows[-1] == ["Relative change, Ours (full) vs Hybrid", "-25.00 %", "-25.00 %", "—"]


# ---------------------------------------------------------------- --train-args


def test_train_args_give_the_config_train_would_get(tmp_path):
    """--train-args: the train command parses the bench's options of a model plus the extra ones. With no
    extra options that is the bench's own TrainConfig (so either way the other's run is up to date); the
    extra options land on top; one a model cannot take stops the bench before anything runs."""
    from pipelines.bench import TRAIN_MODELS, BenchConfig, resolve, train_config
    from pipelines.common.errors import UserError
    from pipelines.model.registry import SPECS
    from pipelines.train import comparable_config
    from pipelines.train import resolve as train_resolve
    from scattercli.commands.bench import train_options

    cfg = BenchConfig(scene=tmp_path, work=tmp_path / "out", steps=40, seed=3, backend=BACKEND, num_threads=1)
    keys = [k for k, (model, _) in TRAIN_MODELS.items() if model in SPECS]
    assert {"3dgs", "hybrid", "full", "full-no-hl", "full-no-mf", "full-no-fr", "full-no-mv",
            "full-paper-hl"} <= set(keys)
    plain, extra = train_options(""), train_options("--eval-every 0 --medium-grid 8")
    for key in keys:
        own = train_config(cfg, key, "water")
        want = comparable_config(train_resolve(own))
        assert comparable_config(train_resolve(plain(own))) == want, key
        if SPECS[own.model].has_medium:
            assert want["model_options"]["kind"] == "water"
            got = comparable_config(train_resolve(extra(own)))
            assert (got["eval_every"], got["model_options"]["resolution"]) == (0, 8)
            assert (want["eval_every"], want["model_options"]["resolution"]) == (1000, 32)
            want["eval_every"], want["model_options"]["resolution"] = 0, 8
            assert got == want, key
    assert train_resolve(train_config(cfg, "full-no-mf", "water")).model_options.microflake is False
    assert train_resolve(train_config(cfg, "full-no-mf", "water")).model_options.haze_lines is True

    scene = tmp_path / "photos"
    scene.mkdir()
    (scene / "a.png").write_bytes(b"")  # listed, never read: the check comes first
    bad = BenchConfig(scene=scene, work=tmp_path / "out", models=("hybrid", "3dgs"), backend=BACKEND,
                      train_options=extra)
    with pytest.raises(UserError, match=r"bench model 3dgs: --model 3dgs does not take --medium-grid.*every model"):
        resolve(bad)
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------- errors


@pytest.mark.parametrize("args, fragments", [
    (["/nonexistent/scene"], ["/nonexistent/scene", "scene folder not found"]),
    (["SCENE", "--models", "3dgs,foo"], ["unknown bench model 'foo'", "3dgs, hybrid, full"]),
    (["SCENE", "--models", ","], ["--models is empty"]),
    (["SCENE", "--models", "3dgs", "--gt", "/nonexistent/gt"], ["/nonexistent/gt", "ground-truth folder not found"]),
    (["SCENE", "--models", "3dgs", "--train-args", "--run x"], ["--train-args cannot set --run"]),
])
def test_bad_input_is_one_line_and_writes_nothing(scene, tmp_path, args, fragments):
    from scattercli.main import cli

    out = tmp_path / "out"
    argv = ["bench", *(str(scene) if a == "SCENE" else a for a in args), "-o", str(out)]
    result = CliRunner().invoke(cli, argv)
    assert_clean_failure(result, *fragments)
    assert not out.exists()


def test_a_model_this_build_lacks_is_named(monkeypatch):
    from pipelines.bench import check_models
    from pipelines.common.errors import UserError
    from pipelines.model import registry

    monkeypatch.delitem(registry.SPECS, "nerf", raising=False)
    with pytest.raises(UserError) as exc:
        check_models(("3dgs", "nerf"))
    message = str(exc.value)
    assert "'nerf'" in message and "does not have" in message and "\n" not in message
    # the default (all nine) leaves it out instead, in the bench's order
    assert check_models(None) == ("3dgs", "hybrid", "full", "full-no-hl", "full-no-mf", "full-no-fr", "full-no-mv",
                                  "full-paper-hl")
    assert check_models(("full", "3dgs", "full")) == ("3dgs", "full")


def _bench_generalize():
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_generalize.py"
    spec = importlib.util.spec_from_file_location("bench_generalize", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_ceilings_points_take_the_colour_of_the_photos_they_are_given(tmp_path: Path):
    """bench_generalize's ceiling recolours the scene's points from the clean images as SfM would; given the
    foggy photos instead it must give back the points synth wrote (their mean over the foggy photos), and
    given the clean images, colours that differ from those (the fog is taken off the seed too)."""
    import pycolmap

    from pipelines.synthesize import SynthConfig, run as synth

    bench = _bench_generalize()
    scene = synth(SynthConfig(out=tmp_path / "scene", preset="fog", views=6, size=(64, 48), gt="test"))

    def colours(sparse: Path) -> dict[int, tuple[int, ...]]:
        rec = pycolmap.Reconstruction()
        rec.read_text(str(sparse))
        return {i: tuple(int(c) for c in p.color) for i, p in rec.points3D.items()}

    original = colours(scene / "sparse" / "0")
    foggy = colours(bench.recoloured_model(scene / "sparse" / "0", scene / "images", tmp_path / "foggy"))
    clean = colours(bench.recoloured_model(scene / "sparse" / "0", scene / "gt" / "clean", tmp_path / "clean"))
    assert len(original) > 50 and foggy == original
    assert sum(clean[i] != original[i] for i in original) > 0.9 * len(original)


def test_generalize_splits_the_oracle_gap_at_the_clean_photo_ceiling():
    """bench_generalize --ceiling: 3dgs trained on the clean photos splits the oracle gap into the backbone's
    part (oracle − ceiling) and the medium's (ceiling − hybrid); the ceiling's own eval, whose photos are
    clean, never stands in for the oracle; the summary reports the median and the worst of both."""
    bench = _bench_generalize()

    def row(clean, test=30.0, oracle=None):
        return {"test_psnr": test, "clean_surfaces": clean, "absrel": 0.1, "airlight_err": 0.02,
                "oracle_surfaces": oracle, "step_ms": 10.0}

    lines = []
    for name, (base, hyb, ceiling) in {"fog-light": (20.0, 26.0, 28.0), "fog-noisy": (15.0, 24.0, 25.0),
                                       "fog-dark-sky": (12.0, 18.0, 27.0)}.items():
        rows = {"ceiling": row(ceiling, oracle=99.0), "3dgs": row(base, oracle=50.0), "hybrid": row(hyb)}
        lines.append(bench.scene_line(name, "fog", rows))
    first = lines[0]
    assert first["oracle_surfaces"] == 50.0 and first["oracle_gap"] == 24.0
    assert first["oracle_to_ceiling"] == 22.0 and first["ceiling_gap"] == 2.0
    assert first["oracle_to_ceiling"] + first["ceiling_gap"] == first["oracle_gap"]
    out = bench.summary("fog", lines, "synth")
    assert out["family"] == "synth" and {l["family"] for l in lines} == {"synth"}
    assert out["ceiling_gap_median"] == 2.0 and out["ceiling_gap_worst"] == 9.0
    assert out["oracle_to_ceiling_median"] == 23.0 and out["oracle_to_ceiling_worst"] == 25.0
    # issue 33's goals: +5 dB in the median scene (gains 6, 9, 6), +2 dB in every one, test PSNR within 0.3
    assert out["clean_gain_median"] == 6.0 and out["goals"]["median_gain_5db"] is True
    assert out["goals"]["worst_gain_2db"] is True and out["goals"]["test_psnr_within_0.3"] is True


def test_generalize_judges_each_family_on_its_own_and_the_seen_surfaces_against_the_ceiling():
    """Every scene belongs to one family (synth, mitsuba, real), the sweep has at least 8 Mitsuba and 2
    real-photo scenes with fog and water in each, and a family's summary checks the surfaces the photos
    still show (true t > 0.3) against the ceiling: within 2 dB in the median scene."""
    bench = _bench_generalize()
    families = {name: bench.family(name) for name in bench.SCENES}
    assert set(families.values()) == {"synth", "mitsuba", "real"}
    for fam, least in (("mitsuba", 8), ("real", 2)):
        names = [n for n, f in families.items() if f == fam]
        assert len(names) >= least and {bench.SCENES[n][0] for n in names} == {"fog", "water"}

    def row(clean, seen, test=30.0):
        return {"test_psnr": test, "clean_surfaces": clean, "clean_seen": seen, "absrel": 0.1,
                "airlight_err": 0.02, "oracle_surfaces": None, "step_ms": 10.0}

    lines = [bench.scene_line("mi-fog-light", "fog", {"3dgs": row(20.0, 21.0, 30.0), "hybrid": row(23.0, 25.0, 29.5),
                                                       "ceiling": row(28.0, 26.0)}),
             bench.scene_line("mi-fog-dense", "fog", {"3dgs": row(12.0, 15.0), "hybrid": row(19.0, 23.0),
                                                       "ceiling": row(27.0, 27.5)})]
    assert lines[0]["family"] == "mitsuba" and lines[0]["clean_gain_seen"] == 4.0 and lines[0]["ceiling_gap_seen"] == 1.0
    out = bench.summary("fog", lines, "mitsuba")
    assert out["ceiling_gap_seen_median"] == 2.75 and out["goals"]["seen_within_2db_of_ceiling"] is False
    assert out["clean_gain_worst"] == 3.0 and out["goals"]["median_gain_5db"] is True
    assert out["goals"]["test_psnr_within_0.3"] is False  # mi-fog-light lost 0.5 dB on the photos


def test_generalize_reports_the_learned_medium_against_the_truth_per_encoding(tmp_path: Path):
    """Issue 41: each medium run's line says how far the learned sun is from the true one (degrees), its phase
    against the true g, the airlight, extinction and height falloff beside the truth; and the summaries are
    per family, kind and encoding."""
    bench = _bench_generalize()
    scene = REPO / "sample_data" / "fog"  # sun toward (0.3, 0.6, 0.75), HG g 0.6, scale height 2: falloff 0.5
    sideways = {"sun_direction": [0.6, -0.3, 0.0], "airlight": [0.7, 0.7, 0.7], "mean_sigma_direct": [0.05] * 3,
                "height_rate": 0.1, "phase": {"kind": "sggx", "weight": 0.0, "g": None}}
    got = bench.medium_against_truth(sideways, scene)
    assert got["sun_dir_err_deg"] == pytest.approx(90.0, abs=0.05)
    assert got["phase"]["g_true"] == 0.6 and got["height_rate_true"] == pytest.approx(0.5)
    assert got["sigma_true"] == 0.06 and got["airlight_true"] == [0.72, 0.75, 0.8]
    same = bench.medium_against_truth({**sideways, "sun_direction": [0.6, 1.2, 1.5]}, scene)
    assert same["sun_dir_err_deg"] == pytest.approx(0.0, abs=0.05)
    sunless = tmp_path / "sunless"  # the same scene without the sun's in-scatter: no direction to score
    (sunless / "gt").mkdir(parents=True)
    truth = json.loads((scene / "gt" / "medium.json").read_text())
    (sunless / "gt" / "medium.json").write_text(json.dumps({**truth, "sun_scatter": 0.0}))
    (sunless / "metadata.json").write_text((scene / "metadata.json").read_text())
    assert "sun_dir_err_deg" not in bench.medium_against_truth(sideways, sunless)

    def row(clean: float) -> dict:
        return {"test_psnr": 30.0, "clean_surfaces": clean, "absrel": 0.1, "step_ms": 10.0}

    lines = [bench.scene_line("fog-light", "fog", {"3dgs": row(15.0), "hybrid": row(15.0 + gain)}, encoding)
             for gain, encoding in ((6.0, "linear"), (2.0, "srgb"), (4.0, "srgb"))]
    assert [line["encoding"] for line in lines] == ["linear", "srgb", "srgb"]
    srgb = bench.summary("fog", [l for l in lines if l["encoding"] == "srgb"], "synth", "srgb")
    assert srgb["encoding"] == "srgb" and srgb["scenes"] == 2 and srgb["clean_gain_median"] == 3.0
