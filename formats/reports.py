"""Report documents: ``WS/enhanced/report.json`` (the enhance stage's comparison of every conversion
method) and ``WS/eval/`` (``metrics.json``, the generated ``WS/eval/metrics.md``, the per-frame CSV tables).

::

    {"frames": [first, last], "sheet": "report/contact_sheet.png",
     "methods": {name: {"entropy", "rms_local_contrast", "saturated_pct", "flicker", "ms_per_frame"}},
     "options": {the enhance options}, "run": {"method", "frames"}}
"""
from __future__ import annotations

import json
from pathlib import Path

from tomgs_formats.fileio import read_doc
from tomgs_formats.workspace import EvalFolder, Workspace, write_text_atomic


def write_enhance_report(path: str | Path, report: dict) -> None:
    write_text_atomic(path, json.dumps(report, indent=1))


def read_enhance_report(ws: Workspace) -> dict:
    """The report of ``tomgs enhance --report``; errors name the file when missing or malformed."""
    def parse(rep: dict) -> dict:
        if not isinstance(rep.get("methods"), dict):
            raise TypeError("no 'methods' object")
        return rep
    return read_doc(ws.enhance_report_json, "enhance report", parse, missing="run `tomgs enhance --report`")


def write_metrics(out: EvalFolder, figures: dict, table_md: str) -> None:
    """``eval/metrics.json`` (every figure) and ``eval/metrics.md`` (the summary table)."""
    write_text_atomic(out.metrics_json, json.dumps(figures, indent=2))
    write_text_atomic(out.metrics_md, table_md)


def write_csv(path: str | Path, header: list[str], rows: list[list[str]]) -> None:
    """A plain comma-separated table (no quoting: the cells are numbers and frame stems)."""
    write_text_atomic(path, "\n".join(",".join(r) for r in [header] + rows) + "\n")
