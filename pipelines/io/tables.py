"""The tables of `bench`: the paper's Tables I-III and two more, as data, markdown, text cells and HTML.

A formats module like ``report``: it knows no model code, only bench keys (``3dgs``, ``full-no-hl``, ...),
the names the paper gives them, and plain dicts. ``build_tables`` turns what the stages recorded for each
bench model into one JSON-ready document; the other functions only lay that document out.

Input of ``build_tables``, per bench key::

    {"metrics": <eval/<key>/metrics.json>, "train": <train manifest "result">, "render": <render manifest "extra">}

Every number in a table is the recorded value itself (never rounded, never converted); formatting happens
only in the markdown, console and HTML layouts. When both ``full`` and ``hybrid`` are rows of a table it
also carries the relative change of full against hybrid, ``(full − hybrid) / |hybrid|`` in per cent.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from .report import DASH, format_value, html_document

FORMAT_VERSION = 1

# Bench keys in the order they are run and listed, with the names the paper's tables give them.
DISPLAY_NAMES: dict[str, str] = {
    "nerf": "NeRF",
    "3dgs": "3DGS",
    "hybrid": "Hybrid (w/o consistency)",
    "full": "Ours (full)",
    "full-no-hl": "w/o haze-lines (L_HL)",
    "full-no-mf": "w/o microflake (L_MF)",
    "full-no-fr": "w/o frequency (L_FR)",
    "full-no-mv": "w/o multi-view depth (L_MV)",
    "full-paper-hl": "paper HL (literal L_HL)",
}
BENCH_KEYS = tuple(DISPLAY_NAMES)
MAIN_KEYS = ("nerf", "3dgs", "hybrid", "full")  # Tables I and II: the methods compared
# Table III (hybrid: w/o all terms)
ABLATION_KEYS = ("full", "full-no-hl", "full-no-mf", "full-no-fr", "full-no-mv", "full-paper-hl", "hybrid")
ALL_KEYS = BENCH_KEYS  # the ground-truth and cost tables list every model that was run

RELATIVE_MODEL, RELATIVE_REFERENCE = "full", "hybrid"
HIGHER, LOWER = "higher", "lower"
_ARROWS = {HIGHER: "↑", LOWER: "↓", "": ""}


@dataclass(frozen=True)
class Column:
    key: str  # the field in its source dict
    label: str  # the header, without the arrow
    better: str  # HIGHER, LOWER or "" (no direction)
    source: str = "metrics"  # "metrics", "train" or "render"


@dataclass(frozen=True)
class TableSpec:
    id: str  # key in tables.json, and the markdown file's stem
    title: str
    models: tuple[str, ...]  # which bench keys are rows, in this order
    columns: tuple[Column, ...]
    needs: str | None = None  # the table is written only when some model's metrics have this key set
    note: str = ""


_PSNR = Column("psnr", "PSNR (dB)", HIGHER)
_CONSISTENCY = (Column("delta_psnr", "ΔPSNR (dB)", LOWER), Column("color_var", "Colour variance", LOWER),
                Column("depth_var", "Depth variance", LOWER))

TABLES: tuple[TableSpec, ...] = (
    TableSpec("table1", "Table I: rendering quality", MAIN_KEYS,
              (_PSNR, Column("ssim", "SSIM", HIGHER), Column("lpips", "LPIPS", LOWER)),
              note="test views, foggy photo against the render"),
    TableSpec("table2", "Table II: cross-view consistency", MAIN_KEYS, _CONSISTENCY,
              note="ΔPSNR: max − min of the test views' PSNR; colour variance of the clean render and depth "
                   "variance (÷ scene radius²) at the held-out SfM anchors (every 5th track, read by no loss) "
                   "across the views that see them"),
    TableSpec("table3", "Table III: ablation of the consistency terms", ABLATION_KEYS,
              (_PSNR, *_CONSISTENCY),
              note="Hybrid (w/o consistency) is the full model without all four terms; paper HL is the full "
                   "model with the paper's literal L_HL (--hl-form paper)"),
    TableSpec("table_gt", "Against the ground truth", ALL_KEYS,
              (Column("gt_clean_psnr", "Clean PSNR (dB)", HIGHER), Column("gt_depth_absrel", "Depth AbsRel", LOWER),
               Column("airlight_err", "Airlight error", LOWER)),
              needs="gt_clean_psnr",
              note="clean render Ĵ against gt/clean, depth AbsRel where the truth is finite, ‖Â − A‖₂ "
                   "(models without a medium have no airlight)"),
    TableSpec("table_cost", "Cost", ALL_KEYS,
              (Column("train_s", "Training time (s)", "", "train"), Column("steps", "Steps", "", "train"),
               Column("num_gaussians", "Gaussians", "", "train"), Column("render_fps", "Render FPS", "", "render")),
              note="training time without evaluation and start-up; render FPS of the test views alone"),
)


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def relative_change(value: Any, reference: Any) -> float | None:
    """``(value − reference) / |reference|`` in per cent; None when either is missing or not finite, or the
    reference is 0."""
    value, reference = _number(value), _number(reference)
    if value is None or reference is None or reference == 0:
        return None
    return (value - reference) / abs(reference) * 100.0


def ordered_keys(keys: Sequence[str]) -> list[str]:
    """Bench keys in the bench's order (keys it does not know last, as given), without repeats."""
    keys = list(dict.fromkeys(keys))
    return [k for k in BENCH_KEYS if k in keys] + [k for k in keys if k not in BENCH_KEYS]


def build_tables(runs: Mapping[str, Mapping[str, Any]], info: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The whole tables.json document: ``info`` (scene, steps, seed, device, ...) and one entry per table,
    ``{"title", "file", "columns": [...], "rows": {key: {"name", "values": {column: value}}},
    "relative_change": {"model", "reference", "percent": {column: value}} or None}``. A table lists the
    models of its spec that are in ``runs``; a table with a ``needs`` key nobody has is left out."""
    known = ordered_keys(list(runs))
    doc: dict[str, Any] = {"format_version": FORMAT_VERSION, **dict(info or {}), "models": known,
                           "names": {k: display_name(k) for k in known}, "tables": {}}
    for spec in TABLES:
        if spec.needs and not any((runs[k].get("metrics") or {}).get(spec.needs) is not None for k in known):
            continue
        members = [k for k in spec.models if k in runs]
        rows = {}
        for key in members:
            values = {c.key: (runs[key].get(c.source) or {}).get(c.key) for c in spec.columns}
            rows[key] = {"name": display_name(key), "values": values}
        relative = None
        if RELATIVE_MODEL in rows and RELATIVE_REFERENCE in rows:
            new, ref = rows[RELATIVE_MODEL]["values"], rows[RELATIVE_REFERENCE]["values"]
            relative = {"model": RELATIVE_MODEL, "reference": RELATIVE_REFERENCE,
                        "formula": "(full - hybrid) / |hybrid| * 100",
                        "percent": {c.key: relative_change(new[c.key], ref[c.key]) for c in spec.columns}}
        doc["tables"][spec.id] = {
            "title": spec.title, "file": f"{spec.id}.md", "note": spec.note,
            "columns": [{"key": c.key, "label": c.label, "better": c.better, "source": c.source}
                        for c in spec.columns],
            "rows": rows, "relative_change": relative,
        }
    return doc


def display_name(key: str) -> str:
    return DISPLAY_NAMES.get(key, key)


def relative_label() -> str:
    return f"Relative change, {display_name(RELATIVE_MODEL)} vs {display_name(RELATIVE_REFERENCE).split(' (')[0]}"


def format_percent(value: float | None) -> str:
    return DASH if value is None else f"{value:+.2f} %"


def _header(column: Mapping[str, Any]) -> str:
    arrow = _ARROWS.get(column.get("better", ""), "")
    return f"{column['label']} {arrow}" if arrow else column["label"]


def cells(table: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    """(headers, rows of text) of one table of the document: the model's name, then each column formatted
    as the eval report formats that metric; the relative-change row last when there is one."""
    columns = table["columns"]
    headers = ["Model", *(_header(c) for c in columns)]
    rows = [[row["name"], *(format_value(c["key"], row["values"].get(c["key"])) for c in columns)]
            for row in table["rows"].values()]
    relative = table.get("relative_change")
    if relative:
        rows.append([relative_label(), *(format_percent(relative["percent"].get(c["key"])) for c in columns)])
    return headers, rows


def _md_cell(text: str) -> str:
    return str(text).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def markdown(table: Mapping[str, Any], info: Mapping[str, Any] | None = None) -> str:
    """One table as a markdown file: its title, the table, and what it measured."""
    headers, rows = cells(table)
    lines = [f"# {table['title']}", ""]
    if info:
        context = ", ".join(f"{k} {info[k]}" for k in ("scene", "medium", "steps", "seed", "device")
                            if info.get(k) is not None)
        if context:
            lines += [context, ""]
    lines.append("| " + " | ".join(_md_cell(h) for h in headers) + " |")
    lines.append("|" + "|".join([" --- "] + [" ---: "] * (len(headers) - 1)) + "|")
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in rows]
    if not table["rows"]:
        lines.append("")
        lines.append("(none of this table's models was run)")
    notes = ["↑ higher is better, ↓ lower is better; — not available."]
    if table.get("note"):
        notes.append(table["note"][0].upper() + table["note"][1:] + ".")
    if table.get("relative_change"):
        notes.append("Relative change: (Ours (full) − Hybrid) / |Hybrid|; for ↓ columns a negative change is an "
                     "improvement.")
    return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"


# ---------------------------------------------------------------------------------------------------- HTML

_STYLE = """
body { font-family: system-ui, sans-serif; margin: 1.5rem auto; max-width: 70rem; padding: 0 1rem; color: #222; }
h1 { font-size: 1.4rem; } h2 { font-size: 1.1rem; margin-top: 2rem; }
table { border-collapse: collapse; margin: 0.5rem 0; }
th, td { border: 1px solid #ccc; padding: 0.25rem 0.6rem; }
th { background: #f2f2f2; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
tr.relative td { font-style: italic; background: #fafafa; }
p.note, ul.info { color: #555; font-size: 0.9rem; }
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def html_page(doc: Mapping[str, Any], links: Mapping[str, str], files: Sequence[str] = ()) -> str:
    """The bench's report page: every table of ``doc``, each model's name linked to ``links[key]`` (a
    relative URL: its eval report), and links to ``files`` (the markdown and JSON beside the page). Style
    inline, nothing loaded from elsewhere: the page opens offline."""
    info_items = "".join(f"<li>{_e(k)}: {_e(doc[k])}</li>" for k in
                         ("scene", "medium", "steps", "seed", "device", "device_name", "backend", "tool_version",
                          "created") if doc.get(k) is not None)
    sections = []
    for table_id, table in doc["tables"].items():
        headers, rows = cells(table)
        head = "".join(f"<th>{_e(h)}</th>" for h in headers)
        body = []
        keys = list(table["rows"])
        for i, row in enumerate(rows):
            if i < len(keys):
                key = keys[i]
                name = (f'<a href="{_e(links[key])}">{_e(row[0])}</a>' if key in links else _e(row[0]))
                body.append(f"<tr><td>{name}</td>" + "".join(f'<td class="num">{_e(c)}</td>' for c in row[1:])
                            + "</tr>")
            else:
                body.append('<tr class="relative"><td>' + _e(row[0]) + "</td>"
                            + "".join(f'<td class="num">{_e(c)}</td>' for c in row[1:]) + "</tr>")
        empty = "" if keys else '<p class="note">None of this table\'s models was run.</p>'
        note = f'<p class="note">{_e(table["note"])}</p>' if table.get("note") else ""
        sections.append(f'<section id="{_e(table_id)}">\n<h2>{_e(table["title"])}</h2>\n'
                        f"<table>\n<thead><tr>{head}</tr></thead>\n<tbody>\n" + "\n".join(body)
                        + f"\n</tbody>\n</table>\n{empty}{note}\n</section>")
    file_links = " · ".join(f'<a href="{_e(f)}">{_e(f)}</a>' for f in files)
    title = f"scatter-recon bench: {doc.get('scene_name') or doc.get('scene') or ''}".strip()
    return html_document(title, _STYLE, f"""<h1>{_e(title)}</h1>
<ul class="info">{info_items}</ul>
<p class="note">↑ higher is better, ↓ lower is better; — not available. Each model's name links to its
evaluation report. {file_links}</p>
{chr(10).join(sections)}""")
