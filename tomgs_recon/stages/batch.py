"""``tomgs batch LIST``: the whole pipeline over many recordings, one task per recording.

Each recording is one call of :func:`run_recording` (``run_pipeline``, the runners ``tomgs run``
uses, in the recording's own workspace) through :func:`tomgs_recon.stages.distributed.run_tasks`:
a Ray task when Ray is installed (local, or the cluster of ``--ray-address`` / ``RAY_ADDRESS``),
else one after another in this process. A rerun resumes: every stage already up to date in a
workspace's manifest is skipped, so finished recordings cost a fingerprint check and a killed one
continues from its last finished stage (mapping from its checkpoint). A recording that fails or
whose worker dies fails alone; the others run on.

Every recording's options are checked before the first one starts (an unknown stage field or a
bad value is ``LIST:LINE: ...``), so a typo in line 40 does not surface after 39 recordings.
Inputs are not checked here: on a cluster they need exist only where the tasks run.

The summary file (default beside the list, :func:`tomgs_formats.batchlist.default_summary_path`)
is rewritten as each recording finishes, so a batch that is itself interrupted still leaves the
state of every recording.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from tomgs_formats.batchlist import BatchEntry, default_summary_path, merge_options, read_batch_list, write_batch_summary
from tomgs_formats.outputs import check_output_file
from tomgs_formats.workspace import Workspace
from tomgs_recon import __version__
from tomgs_recon.errors import InputError
from tomgs_recon.stages import checks
from tomgs_recon.stages.distributed import CPUS_PER_TASK, TaskOutcome, resolve_engine, run_tasks
from tomgs_recon.stages.progress import progress_bar
from tomgs_recon.stages.pipeline import (STAGE_ORDER, PipelineConfig, default_overrides, headline, make_config,
                                         run_pipeline)

RAY_MODES = {"auto": None, "on": True, "off": False}
# stage options that name files: relative values are resolved against the folder of whoever gave
# them (the list file's folder, or the current folder for --option)
PATH_OPTIONS = {
    "ingest": ("calib", "mask", "gt"),
    "depth": ("weights", "code_dir", "from_dir"),
    "track": ("from_colmap", "from_tum", "tracker.weights"),
    "render": ("poses", "out"),
    "eval": ("gt", "gt_temperature"),
}


@dataclass
class BatchConfig:
    ray: str = "auto"
    """auto: Ray when installed, else one by one | on: require Ray | off"""
    ray_address: str | None = None
    """Ray cluster to join; default $RAY_ADDRESS, else a private local Ray"""
    workers: int | None = None
    """recordings at once; default locally cores // cpus_per_task, on a cluster no cap"""
    cpus_per_task: int = CPUS_PER_TASK
    """CPUs each recording reserves on Ray (and its OMP_NUM_THREADS)"""
    retries: int = 0
    """Ray reruns of a recording whose worker died (0: report it; rerun the batch)"""
    summary: str | None = None
    """summary JSON; default <LIST without suffix>.summary.json beside LIST"""
    overwrite: bool = False
    """replace a summary path that tomgs did not write"""
    force: bool = False
    """redo every stage of every recording"""
    options: dict = field(default_factory=dict)
    """options for every recording, normalised (tomgs_formats.batchlist.normalise_options); a list entry's
    own options win"""

    def check(self) -> None:
        """Raise ``InputError`` naming the first option with an invalid value."""
        checks.one_of("ray", self.ray, tuple(RAY_MODES))
        checks.at_least("workers", self.workers, 1, allow_none=True)
        checks.at_least("cpus_per_task", self.cpus_per_task, 1)
        checks.at_least("retries", self.retries, 0)


@dataclass(frozen=True)
class RecordingJob:
    """Everything one recording's task needs (plain data: it travels to a Ray worker)."""

    input: str
    workspace: str
    overrides: dict
    """stage -> {config field: value}, as PipelineConfig.overrides"""
    mesh: bool = False
    depth_model: str = "auto"
    force: bool = False
    source: str = ""
    """LIST:LINE"""


@dataclass
class BatchReport:
    rows: list[dict]
    """one summary record per recording, in list order"""
    summary_path: Path
    engine: str

    @property
    def failed(self) -> int:
        return sum(r["status"] == "failed" for r in self.rows)


def _resolve_paths(options: dict, base: Path) -> dict:
    out = {}
    for key, value in options.items():
        if isinstance(value, dict):
            paths = PATH_OPTIONS.get(key, ())
            value = {k: (str(base / v) if k in paths and isinstance(v, str) and v and not Path(v).is_absolute()
                         else v) for k, v in value.items()}
        out[key] = value
    return out


def plan_job(entry: BatchEntry, common: dict, force: bool = False) -> RecordingJob:
    """The task of one list entry, its options checked against the stage configs (``InputError``
    naming ``entry.source``)."""
    opts = merge_options(common, entry.options)
    where = entry.source or str(entry.input)
    mesh = opts.pop("mesh", False)
    depth_model = opts.pop("depth_model", PipelineConfig.depth_model)
    if not isinstance(mesh, bool):
        raise InputError(f"{where}: mesh={mesh!r}: expected true or false")
    if not isinstance(depth_model, str):
        raise InputError(f"{where}: depth_model={depth_model!r}: expected a model name")
    unknown = sorted(set(opts) - set(STAGE_ORDER))
    if unknown:
        raise InputError(f"{where}: unknown stage(s) {unknown} in options (stages: {', '.join(STAGE_ORDER)})")
    if "input" in opts.get("ingest", {}):
        raise InputError(f"{where}: ingest.input: give the input as the entry's INPUT")
    job = RecordingJob(str(entry.input), str(entry.workspace), opts, mesh, depth_model, force, where)
    pcfg = _pipeline_config(job)
    over = default_overrides(pcfg)
    for name in STAGE_ORDER:
        if name == "mesh" and not mesh:
            continue
        try:
            make_config(name, **over.get(name, {})).check()
        except (ValueError, TypeError) as e:   # InputError is a ValueError
            raise InputError(f"{where}: {name}: {e}") from None
    return job


def _pipeline_config(job: RecordingJob) -> PipelineConfig:
    return PipelineConfig(input=job.input, mesh=job.mesh, depth_model=job.depth_model,
                          overrides=job.overrides, force=job.force)


def _number(figs: dict, key: str) -> float | None:
    v = figs.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


class _Label(logging.Filter):
    def __init__(self, label: str):
        super().__init__()
        self.label = label

    def filter(self, record: logging.LogRecord) -> bool:
        record.msg, record.args = f"{self.label}: {record.getMessage()}", ()
        return True


@contextlib.contextmanager
def _labelled_warnings(label: str) -> Iterator[None]:
    """Warnings of the ``tomgs`` logger name the recording while it runs (batches interleave them).
    In a process without a front end (a Ray worker) they go to stderr as ``warning: ...``, which
    Ray forwards to the driver's console."""
    log = logging.getLogger("tomgs")
    flt = _Label(label)
    log.addFilter(flt)
    bare = not log.handlers and not logging.getLogger().handlers
    handler = None
    if bare:
        handler = logging.StreamHandler()
        handler.setFormatter(logging.Formatter("warning: %(message)s"))
        handler.setLevel(logging.WARNING)
        log.addHandler(handler)
    try:
        yield
    finally:
        log.removeFilter(flt)
        if handler is not None:
            log.removeHandler(handler)


def run_recording(job: RecordingJob) -> dict:
    """One recording's task: the whole pipeline in its workspace; its key figures.

    ``{"frames", "ate_rmse" (m, Sim(3)-aligned; None without ground truth), "ate_percent_path",
    "psnr", "ssim" (held-out views), "ran": [stages that did work], "skipped": [up to date],
    "stage_seconds": {stage: s}, "headline": [lines]}``.
    """
    with _labelled_warnings(Path(job.workspace).name):
        results = run_pipeline(Workspace(job.workspace), _pipeline_config(job))
    figs = {r.name: r.figures for r in results}
    ev = figs.get("eval", {})
    return {
        "frames": figs.get("ingest", {}).get("frames"),
        "ate_rmse": _number(ev, "ate_rmse"),
        "ate_percent_path": _number(ev, "ate_rmse_percent_path"),
        "psnr": _number(ev, "psnr"),
        "ssim": _number(ev, "ssim"),
        "ran": [r.name for r in results if not r.skipped],
        "skipped": [r.name for r in results if r.skipped],
        "stage_seconds": {r.name: round(r.seconds, 3) for r in results if not r.skipped},
        "headline": headline(results),
    }


def _row(job: RecordingJob) -> dict:
    return {"source": job.source, "input": job.input, "workspace": job.workspace, "status": "pending",
            "frames": None, "ate_rmse": None, "ate_percent_path": None, "psnr": None, "ssim": None,
            "seconds": None, "ran": [], "headline": [], "error": None, "error_type": None, "host": None}


def _fill(row: dict, res: TaskOutcome) -> None:
    row["seconds"] = round(res.seconds, 3)
    row["host"] = f"{res.host} pid {res.pid}" if res.host else None
    if res.ok:
        v = res.value
        for k in ("frames", "ate_rmse", "ate_percent_path", "psnr", "ssim", "ran", "headline"):
            row[k] = v.get(k)
        row["status"] = "done" if v.get("ran") else "up to date"
    else:
        row["status"] = "failed"
        row["error"], row["error_type"] = res.error, res.error_type


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def run(list_path: str | os.PathLike, cfg: BatchConfig | None = None,
        on_done: Callable[[dict], None] | None = None, on_start: Callable[[str, int], None] | None = None
        ) -> BatchReport:
    """Run every recording of ``list_path``; ``on_start(engine, n)`` before the first, ``on_done(row)``
    as each finishes. Failed recordings are rows with ``status == "failed"`` (never an exception)."""
    cfg = cfg or BatchConfig()
    cfg.check()
    list_path = Path(list_path)
    entries = read_batch_list(list_path)
    summary = check_output_file(Path(cfg.summary) if cfg.summary else default_summary_path(list_path),
                                cfg.overwrite)
    common = _resolve_paths(cfg.options, Path.cwd())
    base = Path(os.path.abspath(list_path.parent))
    jobs = [plan_job(BatchEntry(e.input, e.workspace, _resolve_paths(e.options, base), e.source),
                     common, cfg.force) for e in entries]
    engine = resolve_engine(RAY_MODES[cfg.ray], cfg.ray_address, cfg.workers, cfg.cpus_per_task)
    rows = [_row(j) for j in jobs]
    doc: dict[str, Any] = {"list": str(list_path), "version": __version__, "engine": engine.description,
                           "started": _now(), "finished": None, "recordings": rows, "failed": 0}
    write_batch_summary(summary, doc)
    if on_start is not None:
        on_start(engine.description, len(jobs))

    with progress_bar("tomgs batch") as bar:
        finished = 0
        bar(0, len(jobs), engine.description)

        def done(res: TaskOutcome) -> None:
            nonlocal finished
            finished += 1
            _fill(rows[res.index], res)
            doc["failed"] = sum(r["status"] == "failed" for r in rows)
            write_batch_summary(summary, doc)
            bar(finished, len(jobs), f"{Path(rows[res.index]['workspace']).name}: {rows[res.index]['status']}")
            if on_done is not None:
                on_done(rows[res.index])

        run_tasks(run_recording, jobs, use_ray=engine.use_ray, address=engine.address, workers=engine.workers,
                  cpus_per_task=engine.cpus_per_task, retries=cfg.retries, on_done=done)
    doc["finished"] = _now()
    write_batch_summary(summary, doc)
    return BatchReport(rows, summary, engine.description)
