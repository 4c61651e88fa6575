"""The eval report page (pipelines/io/report.py): a self-contained HTML file with its plots."""

from __future__ import annotations

import math
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from pipelines.io.report import compare_table, format_value, referenced_files, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
VIEWS = ("frame_0003.png", "frame_0011.png", "frame_0019.png")
LABELS = ("input", "render", "clean", "depth", "gt clean", "gt depth")


def _metrics() -> dict:
    return {
        "psnr": 27.4182, "ssim": 0.86311, "lpips": None,
        "lpips_note": "LPIPS weights not installed <offline>",
        "delta_psnr": 2.5137, "psnr_std": 0.9921,
        "color_var": 3.1872e-4, "depth_var": 1.2245e-3, "anchors": 1841,
        "gt_clean_psnr": 24.052, "gt_clean_ssim": 0.7712,
        "gt_depth_absrel": 0.0831, "gt_depth_fraction": 0.9634,
        "airlight": [0.7012, 0.7321, 0.7705], "airlight_err": 0.0213,
        "mystery_score": 12.5,
    }


def _per_view() -> list[dict]:
    rng = np.random.default_rng(3)
    return [{"name": name, "psnr": float(26 + rng.uniform(0, 3)), "ssim": float(rng.uniform(0.8, 0.9)),
             "lpips": None, "gt_clean_psnr": float(23 + rng.uniform(0, 2)),
             "gt_depth_absrel": float(rng.uniform(0.05, 0.12))} for name in VIEWS]


def _curves() -> list[dict]:
    rows = []
    for i in range(50):
        step = (i + 1) * 20
        row = {"step": step, "loss": 0.25 * math.exp(-step / 400) + 0.01,
               "train_psnr": 14 + 12 * (1 - math.exp(-step / 300)),
               "num_gaussians": 4000 + 60 * i, "loss_photo": 0.2 * math.exp(-step / 350) + 0.008,
               "loss_hl": 0.02 * math.exp(-step / 500) + 0.001, "mean_transmission": 0.6 + 0.002 * i}
        if i % 10 == 9:
            row["test_psnr"] = row["train_psnr"] - 1.5
        if i % 7 == 3:
            del row["loss_hl"]  # rows may lack keys
        rows.append(row)
    return rows


def _grids(out_dir: Path) -> list[dict]:
    import cv2

    rng = np.random.default_rng(0)
    grids = []
    for v, name in enumerate(VIEWS):
        images = []
        for k, label in enumerate(LABELS):
            rel = Path("images") / f"{Path(name).stem}_{label.replace(' ', '_')}.png"
            yy, xx = np.mgrid[0:48, 0:64]
            picture = np.stack([(xx * 4 + 40 * k) % 256, (yy * 5 + 30 * v) % 256,
                                rng.integers(0, 256, (48, 64))], axis=-1).astype(np.uint8)
            (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            assert cv2.imwrite(str(out_dir / rel), picture)
            images.append((label, rel.as_posix()))
        grids.append({"name": name, "images": images})
    return grids


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("eval")
    notes = ["LPIPS skipped: <script>alert('x')</script> & friends", "Scene: synthetic fog, β = 0.35"]
    return write_report(out, title="Eval <fog> run", metrics=_metrics(), per_view=_per_view(),
                        curves=_curves(), grids=_grids(out), notes=notes)


class _Collect(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.tags: list[str] = []

    def handle_starttag(self, tag, attrs) -> None:
        self.tags.append(tag)


def test_page_parses_and_has_content(report: Path) -> None:
    assert report.name == "report.html" and report.is_file()
    text = report.read_text(encoding="utf-8")
    assert text.startswith("<!DOCTYPE html>")
    assert '<html lang="en">' in text and '<meta charset="utf-8">' in text
    parser = _Collect()
    parser.feed(text)
    parser.close()
    assert {"table", "img", "style", "title"} <= set(parser.tags)
    assert parser.tags.count("img") == 3 + len(VIEWS) * len(LABELS)  # three plots and the grid
    assert "<script" not in text and "<link" not in text  # nothing to load


def test_every_reference_is_a_local_file(report: Path) -> None:
    files = referenced_files(report)
    assert len(files) == 3 + len(VIEWS) * len(LABELS)
    for path in files:
        assert path.is_file(), path
        assert report.parent.resolve() in path.parents
    text = report.read_text(encoding="utf-8")
    assert "http://" not in text and "https://" not in text and "//" not in text.replace("://", "")


def test_plots_are_png(report: Path) -> None:
    for name in ("per_view_psnr.png", "consistency.png", "training.png"):
        path = report.parent / "plots" / name
        data = path.read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 2000, name
    assert not list((report.parent / "plots").glob(".*.tmp"))  # atomic writes leave no temp files


def test_values_notes_and_escaping(report: Path) -> None:
    text = report.read_text(encoding="utf-8")
    assert "27.42" in text and "0.8631" in text and "3.19e-04" in text and "1841" in text
    assert "— <span" in text  # lpips is None, shown with its reason
    assert "LPIPS weights not installed &lt;offline&gt;" in text
    assert "mystery_score" in text and "12.5" in text  # unknown keys as they are
    assert "<script>" not in text
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt; &amp; friends" in text
    assert "<title>Eval &lt;fog&gt; run</title>" in text
    assert "↑ better" in text and "↓ better" in text


def test_sparse_inputs(tmp_path: Path) -> None:
    """Nothing to plot: no plot files, no broken images, and a stale plot from an earlier run is removed."""
    (tmp_path / "plots").mkdir()
    (tmp_path / "plots" / "training.png").write_bytes(PNG_MAGIC)
    page = write_report(tmp_path, title="empty", metrics={"psnr": None, "color_var": None}, per_view=[],
                        curves=[{"step": 1}], grids=[{"name": "v", "images": [("render", "nope.png")]}])
    assert referenced_files(page) == []
    assert not list((tmp_path / "plots").iterdir())
    text = page.read_text(encoding="utf-8")
    assert "missing: nope.png" in text and "—" in text


def test_format_value() -> None:
    assert format_value("psnr", 27.41823) == "27.42"
    assert format_value("ssim", 0.863114) == "0.8631"
    assert format_value("lpips", None) == "—"
    assert format_value("color_var", 0.000318722) == "3.19e-04"
    assert format_value("depth_variance", 0.0012245) == "1.22e-03"  # the name pipelines/evaluate.py uses
    assert format_value("anchors", 1841) == "1841"
    assert format_value("airlight", [0.70123, 0.7321, 0.77054]) == "[0.7012, 0.7321, 0.7705]"
    assert format_value("psnr", np.float32(30.0)) == "30.00"
    assert format_value("color_var", float("nan")) == "NaN"
    assert format_value("whatever", 1234.5678) == "1235"


def test_compare_table() -> None:
    runs = {"baseline": {"psnr": 25.1234, "ssim": 0.81, "color_variance": 5.5e-4},
            "medium": {"psnr": 27.4182, "ssim": 0.86311, "color_var": 3.19e-4, "gt_clean_psnr": 24.05,
                       "lpips": None, "lpips_note": "no weights"}}
    markdown, columns, rows = compare_table(runs)
    assert columns == ["metric", "baseline", "medium"]
    lines = markdown.strip().splitlines()
    assert lines[0] == "| metric | baseline | medium |"
    assert set(lines[1]) <= set("|-: ")
    assert "| psnr | 25.12 | 27.42 |" in lines
    assert [r[0] for r in rows] == ["psnr", "ssim", "lpips", "color_var", "gt_clean_psnr"]
    by_key = {r[0]: r[1:] for r in rows}
    assert by_key["gt_clean_psnr"] == ["—", "24.05"]
    assert by_key["lpips"] == ["—", "—"]
    assert by_key["color_var"] == ["5.50e-04", "3.19e-04"]
    assert len(lines) == 2 + len(rows)


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="no chromium or chromium-browser on PATH")
def test_renders_in_headless_chromium(report: Path, tmp_path: Path) -> None:
    import cv2

    shot = tmp_path / "report.png"
    command = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
               "--hide-scrollbars", f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}",
               "--window-size=1200,1600", report.resolve().as_uri()]
    result = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert shot.is_file(), f"no screenshot (rc {result.returncode}): {result.stderr[-2000:]}"
    picture = cv2.imread(str(shot))
    assert picture is not None and picture.shape[:2] == (1600, 1200)
    assert float(picture.std()) > 20.0
    colours = np.unique(picture.reshape(-1, 3), axis=0)
    assert len(colours) > 50
