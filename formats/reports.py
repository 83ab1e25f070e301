"""Report documents: ``WS/enhanced/report.json`` (the enhance stage's comparison of every conversion
method) and ``WS/eval/`` (``metrics.json``, ``metrics.md``, the per-frame CSV tables).

::

    {"frames": [first, last], "sheet": "report/contact_sheet.png",
     "methods": {name: {"entropy", "rms_local_contrast", "saturated_pct", "flicker", "ms_per_frame"}},
     "options": {the enhance options}, "run": {"method", "frames"}}
"""
from __future__ import annotations

import json
from pathlib import Path

from tomgs_formats.workspace import EvalFolder, Workspace, write_text_atomic
from tomgs_recon.errors import InputError, MissingArtifactError


def write_enhance_report(path: str | Path, report: dict) -> None:
    write_text_atomic(path, json.dumps(report, indent=1))


def read_enhance_report(ws: Workspace) -> dict:
    """The report of ``tomgs enhance --report``; errors name the file when missing or malformed."""
    p = ws.enhance_report_json
    if not p.exists():
        raise MissingArtifactError(f"{p}: missing (run `tomgs enhance --report`)")
    try:
        rep = json.loads(p.read_text())
        if not isinstance(rep.get("methods"), dict):
            raise TypeError("no 'methods' object")
        return rep
    except (TypeError, AttributeError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: malformed enhance report ({e})") from e


def write_metrics(out: EvalFolder, figures: dict, table_md: str) -> None:
    """``eval/metrics.json`` (every figure) and ``eval/metrics.md`` (the summary table)."""
    write_text_atomic(out.metrics_json, json.dumps(figures, indent=2))
    write_text_atomic(out.metrics_md, table_md)


def read_metrics(ws: Workspace) -> dict:
    """``WS/eval/metrics.json``; errors name the file when missing or malformed."""
    p = ws.metrics_json
    if not p.exists():
        raise MissingArtifactError(f"{p}: missing (run `tomgs eval` first)")
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"{p}: malformed metrics ({e})") from e
    if not isinstance(d, dict):
        raise InputError(f"{p}: metrics must be a JSON object")
    return d


def write_csv(path: str | Path, header: list[str], rows: list[list[str]]) -> None:
    """A plain comma-separated table (no quoting: the cells are numbers and frame stems)."""
    write_text_atomic(path, "\n".join(",".join(r) for r in [header] + rows) + "\n")
