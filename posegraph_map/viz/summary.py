"""The run summary: a rich table on the terminal and the same content as markdown.

Both read one ``report`` dict (the pipeline adapts its report.json to it). Every key is
optional; what is missing is shown as "-" or left out::

    {
      "session": "wrs-curved-wall",                       # name shown in the title
      "captures": {"total": 25, "used": 24},
      "codes": {"found": 12, "observations": 87, "bearing_only": 3},
      "hand_eye": {                                       # refined minus nominal T_hand_camera
        "change_translation_mm": 4.1, "change_rotation_deg": 0.31,
        "sigma_translation_mm": 1.2, "sigma_rotation_deg": 0.08,   # 1-sigma (marginal)
      },
      "residuals": {                                      # per factor type, whitened (unitless)
        "qr": {"count": 87, "rms_whitened": 0.93, "max_whitened": 3.1, "outliers": 1},
        "icp": {...}, "arm": {...},
      },
      "timings_s": {"load": 0.4, "qr": 1.2, "icp": 3.0, "solve": 0.9, "fuse": 2.1},
      "warnings": ["capture 7: no depth"],
      "truth": {                                          # only when the session has truth/
        "qr_error_mm": {"median": 1.1, "p95": 3.0, "max": 4.2},
        "paper_method_qr_error_mm": {"median": 12.0, "p95": 30.5, "max": 41.0},
        "camera_translation_error_mm": {...}, "paper_method_camera_translation_error_mm": {...},
        "hand_eye_translation_error_mm": 0.9, "paper_method_hand_eye_translation_error_mm": 5.4,
      },
    }

In ``truth`` each metric ``X`` (a number, or a dict of statistics such as median / p95 /
max / rms) is shown against ``paper_method_X``, the same metric for the paper's method
(reported arm poses, nominal hand-eye), when present. The unit is the name's suffix
(``_mm``, ``_deg``, ``_m``).
"""

from __future__ import annotations

import math
from typing import Any, Iterable

from rich.console import Console
from rich.table import Table

from posegraph_map.stages.report import PAPER_PREFIX

STAT_ORDER = ("median", "mean", "rms", "p95", "max")
UNITS = {"_mm": "mm", "_deg": "deg", "_m": "m", "_s": "s", "_rad": "rad"}


def print_run_summary(report: dict, console: Console | None = None) -> None:
    """Print the run summary tables (see the module docstring for ``report``)."""
    console = console or Console()
    for table in summary_tables(report):
        console.print(table)


def summary_tables(report: dict) -> list[Table]:
    """The summary as rich tables: run, residuals, timings, accuracy (when truth exists)."""
    tables = [_run_table(report)]
    residuals = report.get("residuals") or {}
    if residuals:
        tables.append(_residual_table(residuals))
    timings = report.get("timings_s") or {}
    if timings:
        tables.append(_timing_table(timings))
    truth = report.get("truth") or {}
    if truth:
        tables.append(_truth_table(truth))
    return tables


def summary_markdown(report: dict) -> str:
    """The same content as markdown (for the recording's text panel)."""
    lines = [f"# posegraph-map run: {report.get('session', '')}".rstrip(), ""]
    for row in _run_rows(report):
        lines.append(f"- **{row[0]}**: {row[1]}")
    residuals = report.get("residuals") or {}
    if residuals:
        lines += ["", "## Residuals (whitened)", "", "| type | count | rms | max | outliers |", "|---|---|---|---|---|"]
        for kind, r in residuals.items():
            lines.append(
                f"| {kind} | {_fmt(r.get('count'))} | {_fmt(r.get('rms_whitened'))} | "
                f"{_fmt(r.get('max_whitened'))} | {_fmt(r.get('outliers'))} |"
            )
    timings = report.get("timings_s") or {}
    if timings:
        lines += ["", "## Time per stage", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {_stage_name(stage)} | {_fmt(seconds, 2)} |" for stage, seconds in timings.items()]
        lines.append(f"| **total** | {_fmt(sum(float(s) for s in timings.values()), 2)} |")
    truth = report.get("truth") or {}
    if truth:
        lines += ["", "## Accuracy against truth", "", "| metric | this method | paper method | paper / this |",
                  "|---|---|---|---|"]
        for name, ours, paper, ratio in _truth_rows(truth):
            lines.append(f"| {name} | {ours} | {paper} | {ratio} |")
    warnings = report.get("warnings") or []
    if warnings:
        lines += ["", "## Warnings", ""] + [f"- {w}" for w in warnings]
    return "\n".join(lines) + "\n"


# -- tables -----------------------------------------------------------------------------


def _run_rows(report: dict) -> list[tuple[str, str]]:
    captures = report.get("captures") or {}
    codes = report.get("codes") or {}
    he = report.get("hand_eye") or {}
    rows = [
        ("captures used", f"{_fmt(captures.get('used'))} of {_fmt(captures.get('total'))}"),
        ("QR codes found", _fmt(codes.get("found"))),
        ("QR observations", f"{_fmt(codes.get('observations'))} ({_fmt(codes.get('bearing_only'))} bearing-only)"),
    ]
    if he:
        rows.append((
            "hand-eye change from nominal",
            f"{_fmt(he.get('change_translation_mm'), 2)} mm ± {_fmt(he.get('sigma_translation_mm'), 2)} mm, "
            f"{_fmt(he.get('change_rotation_deg'), 3)}° ± {_fmt(he.get('sigma_rotation_deg'), 3)}°",
        ))
    links = report.get("station_links") or {}
    if links.get("pairs"):
        free = [p for p in links["pairs"] if p.get("undetermined")]
        rows.append(("station pairs", f"{len(links.get('factors') or [])} registered, {len(links['pairs'])} checked, "
                                      f"{len(free)} with undetermined directions (see advice)"))
    for line in report.get("advice") or []:
        rows.append(("advice", line))
    warnings = report.get("warnings") or []
    rows.append(("warnings", str(len(warnings))))
    return rows


def _run_table(report: dict) -> Table:
    table = Table(title=f"posegraph-map run {report.get('session', '')}".rstrip(), show_header=False)
    table.add_column("item", style="bold")
    table.add_column("value")
    for name, value in _run_rows(report):
        table.add_row(name, value)
    for warning in report.get("warnings") or []:
        table.add_row("[yellow]warning[/yellow]", f"[yellow]{_escape(warning)}[/yellow]")
    return table


def _residual_table(residuals: dict[str, dict]) -> Table:
    table = Table(title="Residuals (whitened: 1.0 = as expected from the noise model)")
    for column in ("factor type", "count", "rms", "max", "outliers"):
        table.add_column(column, justify="left" if column == "factor type" else "right")
    for kind, r in residuals.items():
        rms = r.get("rms_whitened")
        style = "red" if isinstance(rms, (int, float)) and rms > 3 else ""
        table.add_row(
            kind, _fmt(r.get("count")), _fmt(rms), _fmt(r.get("max_whitened")), _fmt(r.get("outliers")), style=style
        )
    return table


def _timing_table(timings: dict[str, float]) -> Table:
    table = Table(title="Time per stage")
    table.add_column("stage")
    table.add_column("seconds", justify="right")
    table.add_column("share", justify="right")
    total = sum(float(s) for s in timings.values())
    for stage, seconds in timings.items():
        share = 100.0 * float(seconds) / total if total > 0 else 0.0
        table.add_row(_stage_name(stage), _fmt(seconds, 2), f"{share:.0f}%")
    table.add_row("[bold]total[/bold]", f"[bold]{_fmt(total, 2)}[/bold]", "")
    return table


def _truth_table(truth: dict[str, Any]) -> Table:
    table = Table(title="Accuracy against truth (simulator)")
    table.add_column("metric")
    table.add_column("this method", justify="right")
    table.add_column("paper method", justify="right")
    table.add_column("paper / this", justify="right")
    for name, ours, paper, ratio in _truth_rows(truth):
        table.add_row(name, ours, paper, ratio)
    return table


def _truth_rows(truth: dict[str, Any]) -> Iterable[tuple[str, str, str, str]]:
    """(metric label with unit, this method, paper method, paper / this on the median or value)."""
    for key, value in truth.items():
        if key.startswith(PAPER_PREFIX):
            if key[len(PAPER_PREFIX) :] in truth:
                continue  # shown beside its own metric
            name, ours, paper = key[len(PAPER_PREFIX) :], None, value
        else:
            name, ours, paper = key, value, truth.get(PAPER_PREFIX + key)
        unit = next((u for suffix, u in UNITS.items() if name.endswith(suffix)), "")
        label = name
        for suffix in UNITS:
            if label.endswith(suffix):
                label = label[: -len(suffix)]
                break
        label = f"{label.replace('_', ' ')} ({unit})" if unit else label.replace("_", " ")
        ratio = _ratio(paper, ours) if "error" in name else "-"  # a ratio of counts would read backwards
        yield label, _stats(ours), _stats(paper), ratio


def _stage_name(key: str) -> str:
    return (key[: -len("_s")] if key.endswith("_s") else key).replace("_", " ")


def _headline(value: Any) -> float | None:
    if isinstance(value, dict):
        value = next((value[k] for k in STAT_ORDER if k in value), None)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _ratio(paper: Any, ours: Any) -> str:
    a, b = _headline(paper), _headline(ours)
    if a is None or b is None or b <= 0 or not math.isfinite(a / b):
        return "-"
    return f"{a / b:.1f}x"


def _stats(value: Any) -> str:
    if value is None:
        return "-"
    if isinstance(value, dict):
        keys = [k for k in STAT_ORDER if k in value] + [k for k in value if k not in STAT_ORDER]
        return ", ".join(f"{k} {_fmt(value[k], 2)}" for k in keys)
    return _fmt(value)


def _fmt(value: Any, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            return "-"
        if value != 0 and (abs(value) >= 1e5 or abs(value) < 1e-3):
            return f"{value:.{digits}g}"
        return f"{value:.{digits}f}"
    return str(value)


def _escape(text: str) -> str:
    return str(text).replace("[", r"\[")
