"""The report page of the `eval` stage: one self-contained HTML file plus its PNG plots.

A formats module: it knows no model, only plain dicts (metrics, per-view scores, the rows of a training
run's ``metrics.jsonl``) and image paths. The page references everything relatively (``plots/…`` and
the grid images as given), loads nothing from the network and carries its style inline, so the folder
can be copied or zipped and opened anywhere.

- ``write_report``: ``out_dir/report.html`` and ``out_dir/plots/*.png``;
- ``compare_table``: several runs' metrics side by side, as markdown and as rows;
- ``format_value``: how one metric value is written, shared by both;
- ``referenced_files``: every local file a written page points at.
"""

from __future__ import annotations

import html
import math
import os
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from html.parser import HTMLParser
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote, urlsplit

from ..common.atomic import atomic_path, write_text

DASH = "—"  # a value that is missing or could not be computed
UP, DOWN = "↑ better", "↓ better"

PLOTS_DIR = "plots"
PER_VIEW_PLOT = "per_view_psnr.png"
CONSISTENCY_PLOT = "consistency.png"
TRAINING_PLOT = "training.png"
DPI = 100
IMAGE_HEIGHT_PX = 120  # grid images are scaled by CSS to this height

# How each known metric is written: label, unit, direction and number style.
#   db: 2 decimals; ratio: 4 decimals; sci: 3 significant digits, scientific; int: whole number.
_KNOWN: dict[str, tuple[str, str, str, str]] = {
    "psnr": ("PSNR", "dB", UP, "db"),
    "test_psnr": ("Test PSNR", "dB", UP, "db"),
    "ssim": ("SSIM", "", UP, "ratio"),
    "lpips": ("LPIPS", "", DOWN, "ratio"),
    "delta_psnr": ("ΔPSNR (max − min over test views)", "dB", DOWN, "db"),
    "psnr_std": ("PSNR std over test views", "dB", DOWN, "db"),
    "color_var": ("Colour variance at SfM anchors", "", DOWN, "sci"),
    "depth_var": ("Depth variance at SfM anchors (÷ scene radius²)", "", DOWN, "sci"),
    "anchors": ("SfM anchors used for consistency", "count", "", "int"),
    "gt_clean_psnr": ("Clean render vs ground truth, PSNR", "dB", UP, "db"),
    "gt_clean_psnr_surfaces": ("Clean render vs ground truth, PSNR on surfaces", "dB", UP, "db"),
    "gt_clean_psnr_seen": ("Clean render vs ground truth, PSNR on surfaces with t > 0.3", "dB", UP, "db"),
    "gt_oracle_psnr_surfaces": ("The photos inverted with the true medium, PSNR on surfaces (the oracle)", "dB", UP,
                                "db"),
    "gt_clean_ssim": ("Clean render vs ground truth, SSIM", "", UP, "ratio"),
    "gt_depth_absrel": ("Depth vs ground truth, AbsRel", "", DOWN, "ratio"),
    "gt_depth_fraction": ("Fraction of true-depth pixels the render hits", "", UP, "ratio"),
    "airlight": ("Learned airlight Â (RGB)", "", "", "ratio"),
    "airlight_true": ("True airlight A (RGB)", "", "", "ratio"),
    "airlight_err": ("Airlight error ‖Â − A‖₂", "", DOWN, "ratio"),
    "airlight_err_max": ("Airlight error, largest channel", "", DOWN, "ratio"),
    "views": ("Test views", "count", "", "int"),
}

# Names the scoring code uses for the same quantities (pipelines/evaluate.py); folded onto the short ones.
_ALIASES = {
    "color_variance": "color_var",
    "depth_variance": "depth_var",
    "consistency_anchors": "anchors",
}

# compare_table's row order; any other metrics follow in the order they are first met.
COMPARE_ORDER = ("psnr", "ssim", "lpips", "delta_psnr", "psnr_std", "color_var", "depth_var",
                 "gt_clean_psnr", "gt_clean_ssim", "gt_depth_absrel", "airlight_err")
# The metrics table of the page: the same order, then the rest of the known keys, then unknown ones.
_PAGE_ORDER = COMPARE_ORDER + tuple(k for k in _KNOWN if k not in COMPARE_ORDER)

_CONSISTENCY_KEYS = ("delta_psnr", "color_var", "depth_var")
_NOTE = "_note"


# ---------------------------------------------------------------------------------------------------
# values


def _canonical(key: str) -> str:
    if key.endswith(_NOTE):
        return _canonical(key[: -len(_NOTE)]) + _NOTE
    return _ALIASES.get(key, key)


def _normalise(metrics: Mapping[str, Any]) -> dict[str, Any]:
    """Keys folded onto their canonical names; where both spellings are present the canonical one wins."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        name = _canonical(str(key))
        if name not in out or name == key:
            out[name] = value
    return out


def _plain(value: Any) -> Any:
    """numpy / torch scalars and arrays as Python numbers and lists."""
    if hasattr(value, "tolist") and not isinstance(value, (str, bytes)):
        return value.tolist()
    return value


def _number(value: Any) -> float | None:
    """A finite float, or None for anything else (missing, NaN, text, lists)."""
    value = _plain(value)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def format_value(key: str, value: Any) -> str:
    """One metric value as text: PSNR-like values with 2 decimals, SSIM/LPIPS/AbsRel with 4, variances
    with 3 significant digits in scientific notation, counts as integers; None as "—"; short lists
    (an RGB airlight) element by element in brackets; unknown keys with 4 significant digits."""
    value = _plain(value)
    style = _KNOWN.get(_canonical(key), ("", "", "", "general"))[3]
    if value is None:
        return DASH
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(key, v) for v in value) + "]"
    if isinstance(value, int):
        return f"{value:.2e}" if style == "sci" and value != 0 else str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "∞" if value > 0 else "−∞"
        if style == "db":
            return f"{value:.2f}"
        if style == "ratio":
            return f"{value:.4f}"
        if style == "sci":
            return f"{value:.2e}"
        if style == "int" and value.is_integer():
            return str(int(value))
        return f"{value:.4g}"
    return str(value)


def _describe(key: str) -> tuple[str, str, str]:
    """(label, unit, direction) of a metric; an unknown key is its own label."""
    label, unit, direction, _ = _KNOWN.get(_canonical(key), (key, "", "", "general"))
    return label, unit, direction


def _ordered_keys(keys: Iterable[str], order: Sequence[str]) -> list[str]:
    seen = list(dict.fromkeys(keys))
    return [k for k in order if k in seen] + [k for k in seen if k not in order]


# ---------------------------------------------------------------------------------------------------
# compare_table


def _markdown_cell(text: str) -> str:
    return text.replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def compare_table(runs: Mapping[str, Mapping[str, Any]]) -> tuple[str, list[str], list[list[str]]]:
    """Several runs' metrics side by side, one column per run (in the order given).

    Returns (markdown table, column names, rows): the columns are ``["metric", *run names]``; each row
    is ``[metric key, formatted value per run]``, "—" where a run lacks the metric or it is None. Rows
    follow ``COMPARE_ORDER``, then any other metric in the order first met. ``*_note`` entries are
    explanations, not metrics, and are left out.
    """
    runs = {str(name): _normalise(metrics) for name, metrics in runs.items()}
    keys = _ordered_keys((k for m in runs.values() for k in m if not k.endswith(_NOTE)), COMPARE_ORDER)
    columns = ["metric", *runs]
    rows = [[key, *(format_value(key, m.get(key)) for m in runs.values())] for key in keys]
    lines = ["| " + " | ".join(_markdown_cell(c) for c in columns) + " |",
             "|" + "|".join([" --- "] + [" ---: "] * len(runs)) + "|"]
    lines += ["| " + " | ".join(_markdown_cell(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n", columns, rows


# ---------------------------------------------------------------------------------------------------
# plots


def _save(fig: Any, target: Path) -> Path:
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    return target


def _new_figure(width: float, height: float) -> Any:
    # A bare Figure draws with Agg when saved to PNG and is never registered with pyplot: no global
    # backend switch, no display needed, and nothing left open once it goes out of scope.
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=DPI, layout="constrained")


def _plot_per_view(per_view: Sequence[Mapping[str, Any]], target: Path) -> Path | None:
    names = [str(v.get("name", f"view {i}")) for i, v in enumerate(per_view)]
    psnr = [_number(v.get("psnr")) for v in per_view]
    clean = [_number(v.get("gt_clean_psnr")) for v in per_view]
    has_clean = any(c is not None for c in clean)
    if not names or (all(p is None for p in psnr) and not has_clean):
        return None
    fig = _new_figure(max(6.0, 0.45 * len(names) + 2.0), 3.6)
    ax = fig.add_subplot()
    x = list(range(len(names)))
    width = 0.4 if has_clean else 0.7
    shift = width / 2 if has_clean else 0.0
    ax.bar([i - shift for i in x], [math.nan if p is None else p for p in psnr], width,
           label="render vs input (PSNR)", color="#3b6ea8")
    if has_clean:
        ax.bar([i + shift for i in x], [math.nan if c is None else c for c in clean], width,
               label="clean render vs ground truth", color="#d08a2e")
        ax.legend(loc="upper left", fontsize=8, ncols=2, frameon=False)
    known = [p for p in psnr + clean if p is not None]
    ax.set_ylim(max(0.0, min(known) - 3.0), max(known) + (3.0 if has_clean else 1.5))  # room for the legend
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=45 if len(names) > 6 else 0, ha="right" if len(names) > 6 else "center",
                       fontsize=8)
    ax.set_ylabel("PSNR (dB)")
    ax.set_title("Per-view PSNR (↑ better)")
    ax.grid(axis="y", alpha=0.3)
    return _save(fig, target)


def _plot_consistency(metrics: Mapping[str, Any], target: Path) -> Path | None:
    panels = [(k, _number(metrics.get(k))) for k in _CONSISTENCY_KEYS]
    panels = [(k, v) for k, v in panels if v is not None]
    if not panels:
        return None
    from matplotlib.ticker import FormatStrFormatter

    fig = _new_figure(2.8 * len(panels) + 0.4, 3.2)
    for i, (key, value) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        label, unit, direction = _describe(key)
        ax.bar([0], [value], 0.5, color="#5a8f5a")
        ax.set_xlim(-0.75, 0.75)
        ax.set_xticks([])
        top = value if value > 0 else 1.0
        ax.set_ylim(min(0.0, value) * 1.25, top * 1.3)
        ax.text(0, value, format_value(key, value), ha="center", va="bottom", fontsize=9)
        ax.set_title(key + (f" ({_arrow(key).strip()})" if direction else ""), fontsize=10)
        ax.set_xlabel(textwrap.fill(label, 28), fontsize=7)
        if unit:
            ax.set_ylabel(unit, fontsize=8)
        tiny = 0 < abs(value) < 0.01 or abs(value) >= 1e4
        ax.yaxis.set_major_formatter(FormatStrFormatter("%.1e" if tiny else "%g"))
        ax.tick_params(labelsize=7)
    return _save(fig, target)


def _series(curves: Sequence[Mapping[str, Any]], key: str) -> tuple[list[float], list[float]]:
    steps, values = [], []
    for row in curves:
        step, value = _number(row.get("step")), _number(row.get(key))
        if step is not None and value is not None:
            steps.append(step)
            values.append(value)
    return steps, values


def _plot_training(curves: Sequence[Mapping[str, Any]], target: Path) -> Path | None:
    loss_terms = sorted({k for row in curves for k in row if str(k).startswith("loss_")})
    panels: list[tuple[str, list[tuple[str, list[float], list[float], str]], str, bool]] = []

    def add(title: str, keys: Sequence[tuple[str, str]], ylabel: str, log: bool) -> None:
        lines = [(label, *_series(curves, key), key) for key, label in keys]
        lines = [line for line in lines if line[1]]
        if lines:
            positive = all(v > 0 for _, _, vs, _ in lines for v in vs)
            panels.append((title, lines, ylabel, log and positive))

    add("Loss", [("loss", "loss"), ("val_loss", "val_loss")], "loss (log)", True)
    add("PSNR", [("train_psnr", "train"), ("test_psnr", "test")], "PSNR (dB)", False)
    add("Gaussians", [("num_gaussians", "num_gaussians")], "count", False)
    add("Loss terms", [(k, k) for k in loss_terms], "value (log)", True)
    add("Mean transmission", [("mean_transmission", "mean_transmission")], "T", False)
    if not panels:
        return None
    cols = 2 if len(panels) > 1 else 1
    rows = math.ceil(len(panels) / cols)
    fig = _new_figure(5.2 * cols, 3.0 * rows)
    for i, (title, lines, ylabel, log) in enumerate(panels):
        ax = fig.add_subplot(rows, cols, i + 1)
        for label, steps, values, key in lines:
            sparse = len(steps) < 0.5 * len(curves) or len(steps) <= 3
            if key == "test_psnr" or sparse:
                ax.plot(steps, values, "o-", markersize=4, linewidth=1, label=label)
            else:
                ax.plot(steps, values, linewidth=1.2, label=label)
        if log:
            ax.set_yscale("log")
        if len(lines) > 1:
            ax.legend(fontsize=7)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.set_ylabel(ylabel.replace(" (log)", "") if not log else ylabel, fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
    return _save(fig, target)


# ---------------------------------------------------------------------------------------------------
# HTML

_STYLE = f"""
:root {{ color-scheme: light; }}
body {{ font-family: system-ui, -apple-system, "Segoe UI", Roboto, "DejaVu Sans", sans-serif;
  margin: 1.5rem auto; max-width: 1150px; padding: 0 1rem; color: #1d232b; background: #fff;
  line-height: 1.4; }}
h1 {{ font-size: 1.6rem; margin: 0 0 .3rem; }}
h2 {{ font-size: 1.2rem; margin: 1.8rem 0 .6rem; border-bottom: 1px solid #d5dae0; padding-bottom: .2rem; }}
nav a {{ margin-right: 1rem; color: #2a5d9a; }}
table {{ border-collapse: collapse; font-size: .92rem; }}
th, td {{ border: 1px solid #d5dae0; padding: .3rem .6rem; text-align: left; vertical-align: top; }}
th {{ background: #eef1f5; }}
td.num {{ text-align: right; font-variant-numeric: tabular-nums; white-space: nowrap; }}
td.dir {{ white-space: nowrap; color: #4a5562; }}
code {{ font-size: .8rem; color: #6b7480; margin-left: .3rem; }}
.why {{ color: #7a5a1a; font-size: .85rem; }}
ul.notes {{ margin: .8rem 0; padding-left: 1.2rem; color: #333c47; }}
ul.notes li {{ white-space: pre-wrap; }}
figure.plot {{ margin: .8rem 0; }}
figure.plot img {{ max-width: 100%; height: auto; border: 1px solid #e3e7ec; }}
figcaption {{ font-size: .82rem; color: #4a5562; }}
.scroll {{ overflow-x: auto; }}
table.grid td {{ text-align: center; padding: .3rem; }}
table.grid figure {{ margin: 0; }}
table.grid th.view {{ max-width: 7rem; overflow-wrap: anywhere; }}
table.grid img {{ height: {IMAGE_HEIGHT_PX}px; width: auto; display: block; margin: 0 auto; }}
.missing {{ height: {IMAGE_HEIGHT_PX}px; min-width: {IMAGE_HEIGHT_PX}px; display: flex; align-items: center;
  justify-content: center; background: #f6f2ea; color: #7a5a1a; font-size: .8rem; padding: 0 .4rem; }}
p.empty {{ color: #6b7480; font-style: italic; }}
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def html_document(title: str, style: str, body: str) -> str:
    """A whole offline page: UTF-8, the viewport set, ``style`` inline, nothing loaded from elsewhere."""
    return f"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{_e(title)}</title>
<style>{style}</style>
</head>
<body>
{body}
</body>
</html>
"""


def _src(path: str | os.PathLike, out_dir: Path) -> str:
    """A relative URL for a file given relative to ``out_dir`` (an absolute one is made relative)."""
    path = Path(path)
    if path.is_absolute():
        path = Path(os.path.relpath(path, out_dir))
    return quote(path.as_posix(), safe="/._-~")


def _metrics_table(metrics: Mapping[str, Any]) -> str:
    notes = {k[: -len(_NOTE)]: v for k, v in metrics.items() if k.endswith(_NOTE)}
    keys = [k for k in metrics if not k.endswith(_NOTE)]
    keys += [k for k in notes if k not in metrics]  # a note whose metric is absent altogether
    rows = []
    for key in _ordered_keys(keys, _PAGE_ORDER):
        label, unit, direction = _describe(key)
        value = format_value(key, metrics.get(key))
        note = notes.get(key)
        why = f' <span class="why">({_e(note)})</span>' if note not in (None, "") else ""
        rows.append(f"<tr><td>{_e(label)} <code>{_e(key)}</code></td><td class=\"num\">{_e(value)}{why}</td>"
                    f"<td>{_e(unit)}</td><td class=\"dir\">{_e(direction)}</td></tr>")
    if not rows:
        return '<p class="empty">No metrics.</p>'
    head = "<tr><th>Metric</th><th>Value</th><th>Unit</th><th>Direction</th></tr>"
    return f'<table class="metrics">\n<thead>{head}</thead>\n<tbody>\n' + "\n".join(rows) + "\n</tbody>\n</table>"


def _arrow(key: str) -> str:
    direction = _describe(key)[2]
    return " " + direction.split()[0] if direction else ""


def _per_view_table(per_view: Sequence[Mapping[str, Any]]) -> str:
    if not per_view:
        return '<p class="empty">No per-view scores.</p>'
    keys = [k for k in dict.fromkeys(k for v in per_view for k in v) if k != "name"]
    head = "<tr><th>View</th>" + "".join(f"<th>{_e(k)}{_arrow(k)}</th>" for k in keys) + "</tr>"
    body = []
    for i, view in enumerate(per_view):
        cells = "".join(f'<td class="num">{_e(format_value(k, view.get(k)))}</td>' for k in keys)
        name = view.get("name", f"view {i}")
        body.append(f"<tr><td>{_e(name)}</td>{cells}</tr>")
    return ('<div class="scroll"><table class="per-view">\n<thead>' + head + "</thead>\n<tbody>\n"
            + "\n".join(body) + "\n</tbody>\n</table></div>")


def _plot_figure(rel: str | None, alt: str, caption: str) -> str:
    if rel is None:
        return f'<p class="empty">{_e(caption)}: nothing to plot.</p>'
    return (f'<figure class="plot"><img src="{_e(rel)}" alt="{_e(alt)}">'
            f"<figcaption>{_e(caption)}</figcaption></figure>")


def _grids_table(grids: Sequence[Mapping[str, Any]], out_dir: Path) -> str:
    if not grids:
        return '<p class="empty">No test-view images.</p>'
    labels = list(dict.fromkeys(str(label) for g in grids for label, _ in g.get("images", ())))
    head = "<tr><th>View</th>" + "".join(f"<th>{_e(label)}</th>" for label in labels) + "</tr>"
    body = []
    for i, grid in enumerate(grids):
        name = str(grid.get("name", f"view {i}"))
        images = {str(label): path for label, path in grid.get("images", ())}
        cells = []
        for label in labels:
            if label not in images:
                cells.append("<td></td>")
                continue
            path = images[label]
            file = Path(path) if Path(path).is_absolute() else out_dir / path
            if not file.is_file():
                cells.append(f'<td><div class="missing">missing: {_e(Path(path).as_posix())}</div></td>')
                continue
            src = _e(_src(path, out_dir))
            alt = _e(f"{name}: {label}")
            cells.append(f'<td><figure><a href="{src}"><img src="{src}" alt="{alt}" loading="lazy"></a>'
                         f"<figcaption>{_e(label)}</figcaption></figure></td>")
        body.append(f'<tr><th class="view">{_e(name)}</th>{"".join(cells)}</tr>')
    return ('<div class="scroll"><table class="grid">\n<thead>' + head + "</thead>\n<tbody>\n"
            + "\n".join(body) + "\n</tbody>\n</table></div>")


def write_report(out_dir: Path, *, title: str, metrics: Mapping[str, Any],
                 per_view: Sequence[Mapping[str, Any]], curves: Sequence[Mapping[str, Any]],
                 grids: Sequence[Mapping[str, Any]], notes: Iterable[str] = ()) -> Path:
    """Write ``out_dir/report.html`` and its plots under ``out_dir/plots/``; returns the page's path.

    ``metrics``: flat scalars (None for "could not be computed", with the reason in ``<key>_note``);
    ``per_view``: one dict per test view (``name``, ``psnr``, ``ssim``, ``lpips``, optional
    ``gt_clean_psnr``, ``gt_depth_absrel``); ``curves``: the rows of ``metrics.jsonl``; ``grids``: one
    ``{"name", "images": [(label, path relative to out_dir), ...]}`` per test view; ``notes``: text
    lines shown under the metrics table. A plot with nothing to show is left out (and a stale copy
    from an earlier report removed). Every file is written to a temporary name and then renamed.
    """
    out_dir = Path(out_dir)
    plots = out_dir / PLOTS_DIR
    plots.mkdir(parents=True, exist_ok=True)
    metrics = _normalise(metrics)
    per_view, curves, grids = list(per_view), list(curves), list(grids)

    made: dict[str, str | None] = {}
    for name, draw, data in ((PER_VIEW_PLOT, _plot_per_view, per_view),
                             (CONSISTENCY_PLOT, _plot_consistency, metrics),
                             (TRAINING_PLOT, _plot_training, curves)):
        target = plots / name
        if draw(data, target) is None:
            target.unlink(missing_ok=True)
            made[name] = None
        else:
            made[name] = f"{PLOTS_DIR}/{name}"

    note_items = "".join(f"<li>{_e(line)}</li>" for line in notes)
    notes_html = f'<ul class="notes">{note_items}</ul>' if note_items else ""
    per_view_plot = _plot_figure(made[PER_VIEW_PLOT], "bar chart of the PSNR of each test view",
                                 "PSNR of each test view")
    consistency_plot = _plot_figure(
        made[CONSISTENCY_PLOT], "bar panels of delta PSNR, colour variance and depth variance",
        "ΔPSNR, colour variance and depth variance (each on its own scale; lower is better)")
    training_plot = _plot_figure(made[TRAINING_PLOT], "training curves", "Training curves from metrics.jsonl")
    nav = "".join(f'<a href="#{anchor}">{text}</a>' for anchor, text in (
        ("metrics", "Metrics"), ("per-view", "Per view"), ("consistency", "Consistency"),
        ("training", "Training"), ("views", "Test views")))
    body = f"""<header>
<h1>{_e(title)}</h1>
<nav>{nav}</nav>
</header>
<main>
<section id="metrics">
<h2>Metrics</h2>
{_metrics_table(metrics)}
{notes_html}
</section>
<section id="per-view">
<h2>Per-view scores</h2>
{_per_view_table(per_view)}
{per_view_plot}
</section>
<section id="consistency">
<h2>Cross-view consistency</h2>
{consistency_plot}
</section>
<section id="training">
<h2>Training</h2>
{training_plot}
</section>
<section id="views">
<h2>Test views</h2>
{_grids_table(grids, out_dir)}
</section>
</main>"""
    return write_text(out_dir / "report.html", html_document(title, _STYLE, body))


# ---------------------------------------------------------------------------------------------------
# referenced_files


class _References(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.urls: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.urls += [value for name, value in attrs if name in ("src", "href") and value]

    handle_startendtag = handle_starttag


def referenced_files(html_path: Path) -> list[Path]:
    """Every file a page's ``src`` and ``href`` attributes point at, resolved against the page's folder,
    in order of first appearance. Links within the page (``#…``) and URLs with a scheme (``http:``,
    ``data:``, …) name no local file and are left out."""
    html_path = Path(html_path)
    parser = _References()
    parser.feed(html_path.read_text(encoding="utf-8"))
    parser.close()
    files: list[Path] = []
    for url in parser.urls:
        parts = urlsplit(url)
        if parts.scheme or parts.netloc or not parts.path:
            continue
        files.append((html_path.parent / unquote(parts.path)).resolve())
    return list(dict.fromkeys(files))
