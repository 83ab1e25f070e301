"""`tomgs batch` over tiny simulated recordings: three on a local Ray with one SIGKILLed mid-map,
then a rerun that skips the finished ones and completes the killed one; a failing recording that
fails alone with a non-zero exit; the same tasks one by one when Ray cannot be imported."""
from __future__ import annotations

import math
import os
import shutil
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from _ray_local import ray_local  # noqa: F401  (fixture)
from tomgs_cli.app import app
from tomgs_formats.batchlist import read_batch_summary
from tomgs_formats.manifest import Manifest
from tomgs_formats.workspace import Workspace
from tomgs_recon.stages.batch import BatchConfig, run as batch_run
from tomgs_recon.stages.distributed import ray_available, run_tasks

needs_ray = pytest.mark.skipif(not ray_available(), reason="ray is not installed")

# the reduced settings tests/test_end_to_end.py runs `tomgs run` with, smaller still
FAST = {"ingest": {"resize": "128x96"}, "render": {"backend": "cpu"},
        "map": {"mapper.init_iterations": 20, "mapper.iters_per_keyframe": 4, "mapper.final_iterations": 30,
                "mapper.checkpoint_every_iters": 10, "mapper.backend": "cpu"}}
FAST_FLAGS = [f"{s}.{k}={v}" for s, o in FAST.items() for k, v in o.items()]
BEFORE_MAP = ["ingest", "enhance", "depth", "track"]


@pytest.fixture(scope="module")
def seqs(tmp_path_factory) -> list[Path]:
    out = []
    for i in range(3):
        p = tmp_path_factory.mktemp("sim") / f"seq{i}"
        r = CliRunner().invoke(app, ["simulate", str(p), "--frames", "12", "--size", "128x96", "--seed", str(i + 2)])
        assert r.exit_code == 0, r.output
        out.append(p)
    return out


def _kill_when_running(ws: Workspace, stage: str, stop: threading.Event, killed: list) -> None:
    """SIGKILL the process recorded as running ``stage`` in ``ws`` (a Ray worker), once."""
    man = Manifest(ws)
    while not stop.is_set():
        try:
            rec = man.stage(stage)
        except ValueError:
            rec = None
        if rec and rec.get("status") == "running" and rec.get("pid") not in (None, os.getpid()):
            os.kill(rec["pid"], signal.SIGKILL)
            killed.append(rec["pid"])
            return
        time.sleep(0.05)


@pytest.fixture(scope="module")
def ray_batch(ray_local, seqs, tmp_path_factory):
    """A batch of three recordings on local Ray whose second is killed while mapping."""
    root = tmp_path_factory.mktemp("batch")
    lst = root / "batch.yaml"
    lst.write_text(f"- input: {seqs[0]}\n  workspace: ws/a\n"
                   f"- input: {seqs[1]}\n  workspace: ws/b\n"
                   "  options:\n    map: {mapper: {final_iterations: 60}}\n"
                   f"- input: {seqs[2]}\n  workspace: ws/c\n")
    cfg = BatchConfig(workers=2, cpus_per_task=1, options=FAST)
    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_when_running, args=(Workspace(root / "ws/b"), "map", stop, killed))
    killer.start()
    try:
        first = batch_run(lst, cfg)
    finally:
        stop.set()
        killer.join()
    first_summary = read_batch_summary(root / "batch.summary.json")
    b_manifest = Manifest(Workspace(root / "ws/b")).load()["stages"]
    a_manifest = Manifest(Workspace(root / "ws/a")).load()["stages"]
    second = batch_run(lst, cfg)
    return dict(root=root, lst=lst, killed=killed, first=first, first_summary=first_summary, b_manifest=b_manifest,
                a_manifest=a_manifest, second=second)


@needs_ray
def test_batch_on_local_ray_writes_the_summary_and_a_killed_recording_fails_alone(ray_batch):
    first, root = ray_batch["first"], ray_batch["root"]
    assert len(ray_batch["killed"]) == 1 and ray_batch["killed"][0] != os.getpid()
    a, b, c = first.rows
    assert "local Ray" in first.engine or "Ray cluster" in first.engine
    for r in (a, c):
        assert r["status"] == "done" and r["ran"] == BEFORE_MAP + ["map", "render", "eval"], r
        assert r["frames"] == 12 and 0 <= r["ate_rmse"] < 0.05 and 10 < r["psnr"] < 60 and r["seconds"] > 0
        assert r["host"] and not r["host"].endswith(f"pid {os.getpid()}")   # ran in a Ray worker
    assert b["status"] == "failed" and b["error_type"] == "WorkerDied" and b["psnr"] is None
    assert first.failed == 1 and b["source"] == f"{ray_batch['lst']}:3"
    summary = ray_batch["first_summary"]
    assert summary["written_by"].startswith("written by tomgs") and summary["failed"] == 1
    assert [r["status"] for r in summary["recordings"]] == ["done", "failed", "done"]
    assert summary["recordings"][0]["psnr"] == pytest.approx(a["psnr"]) and summary["finished"]
    # the killed workspace: finished stages kept, the map stage left as interrupted, nothing final
    man = ray_batch["b_manifest"]
    assert all(man[s]["status"] == "done" for s in BEFORE_MAP) and man["map"]["status"] == "running"
    assert "render" not in man


@needs_ray
def test_rerun_skips_finished_recordings_and_completes_the_killed_one(ray_batch):
    second, root = ray_batch["second"], ray_batch["root"]
    a, b, c = second.rows
    assert second.failed == 0
    assert a["status"] == c["status"] == "up to date" and a["ran"] == c["ran"] == []
    assert a["psnr"] == pytest.approx(ray_batch["first"].rows[0]["psnr"])      # figures from the manifest
    assert b["status"] == "done" and b["ran"] == ["map", "render", "eval"]
    assert b["frames"] == 12 and 10 < b["psnr"] < 60 and math.isfinite(b["ate_rmse"])
    after = Manifest(Workspace(root / "ws/a")).load()["stages"]
    assert all(after[s]["finished"] == ray_batch["a_manifest"][s]["finished"] for s in after)
    assert Workspace(root / "ws/b").splats_ply.exists()
    summary = read_batch_summary(root / "batch.summary.json")
    assert summary["failed"] == 0 and [r["status"] for r in summary["recordings"]] == ["up to date", "done",
                                                                                        "up to date"]


@needs_ray
def test_a_failing_recording_exits_non_zero_and_the_others_finish(ray_batch, seqs):
    root = ray_batch["root"]
    shutil.copytree(root / "ws/a", root / "ws/a2")
    lst = root / "cli.txt"
    lst.write_text("# a missing input first, then one with work left, then a finished one\n"
                   "missing/seq ws/missing\n"
                   f"{seqs[0]} ws/a2 eval.sheet_frames=2\n"
                   f"{seqs[2]} ws/c\n")
    args = ["batch", str(lst), "--workers", "2", "--cpus-per-task", "1"]
    for flag in FAST_FLAGS:
        args += ["-o", flag]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1, r.output
    assert f"{lst}:2: " in r.output and "input not found" in r.output and "1 of 3 recording(s) failed" in r.output
    rows = read_batch_summary(root / "cli.summary.json")["recordings"]
    assert [x["status"] for x in rows] == ["failed", "done", "up to date"]
    assert rows[0]["error_type"] == "InputError" and rows[1]["ran"] == ["eval"] and rows[1]["frames"] == 12


@needs_ray
def test_run_tasks_on_local_ray_reports_errors_and_dead_workers(ray_local):
    out = run_tasks(math.sqrt, [4.0, -1.0, 9.0], workers=2, cpus_per_task=1)
    assert [o.ok for o in out] == [True, False, True] and {o.engine for o in out} == {"ray"}
    assert out[2].value == 3.0 and out[1].error_type == "ValueError" and out[1].error == "math domain error"
    assert out[0].pid not in (None, os.getpid())                      # ran in a worker process
    died, = run_tasks(os._exit, [3], workers=1, cpus_per_task=1)      # the worker exits mid-task
    assert not died.ok and died.error_type == "WorkerDied" and "rerun to resume" in died.error


def test_without_ray_the_same_tasks_run_one_by_one(seqs, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)      # `import ray` raises ImportError
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    lst = tmp_path / "runs.txt"
    lst.write_text(f"{tmp_path / 'nothing'} ws/x\n{seqs[1]} ws/one\n")
    rep = batch_run(lst, BatchConfig(options=FAST, summary=str(tmp_path / "out" / "s.json")))
    assert "one by one" in rep.engine and "Ray not installed" in rep.engine
    bad, good = rep.rows
    assert bad["status"] == "failed" and bad["error_type"] == "InputError" and "input not found" in bad["error"]
    assert good["status"] == "done" and good["frames"] == 12 and np.isfinite(good["psnr"])
    assert good["host"].endswith(f"pid {os.getpid()}")                 # in this process
    assert read_batch_summary(tmp_path / "out" / "s.json")["failed"] == 1
