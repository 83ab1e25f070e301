"""`tomgs batch` lists (text and YAML), their one-line errors naming file and line, the option
checks made before any recording starts, and the execution layer run one by one and its engine
choice with and without Ray (tests/test_batch_ray.py runs it on a local Ray)."""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import pytest

from tomgs_formats.batchlist import (default_summary_path, merge_options, normalise_options, parse_option,
                                     read_batch_list)
from tomgs_recon.errors import InputError
from tomgs_recon.stages.batch import BatchConfig, plan_job, run as batch_run
from tomgs_recon.stages.distributed import ray_available, resolve_engine, run_tasks

def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_text_list_comments_quotes_options_and_relative_paths(tmp_path):
    p = _write(tmp_path, "runs.txt", "# INPUT WORKSPACE\n\n"
               "seq/a  ws/a   # first\n"
               "'/data/with space'  /abs/ws_b  ingest.resize=160x128 map.mapper.iters_per_keyframe=8 mesh=true\n"
               "  seq/c ws/c map.kelvin_per_count=1e-3 ingest.calib=\n")
    a, b, c = read_batch_list(p)
    assert (a.input, a.workspace, a.options, a.source) == (tmp_path / "seq/a", tmp_path / "ws/a", {}, f"{p}:3")
    assert (b.input, b.workspace) == (Path("/data/with space"), Path("/abs/ws_b"))
    assert b.options == {"ingest": {"resize": "160x128"}, "map": {"mapper.iters_per_keyframe": 8}, "mesh": True}
    assert c.options == {"map": {"kelvin_per_count": 0.001}, "ingest": {"calib": None}} and c.source == f"{p}:5"


def test_yaml_list_nested_and_dotted_options_by_suffix_or_content(tmp_path):
    text = ("# recordings\n- input: seq/a\n  workspace: ws/a\n"
            "- input: seq/b\n  workspace: ws/b\n  options:\n    map: {mapper: {iters_per_keyframe: 8}, target: enhanced}\n"
            "    ingest: {resize: 160x128}\n    depth_model: none\n")
    for name in ("runs.yaml", "runs.list"):
        a, b = read_batch_list(_write(tmp_path, name, text))
        assert a.input == tmp_path / "seq/a" and a.options == {} and a.source.endswith(f"{name}:2")
        assert b.source.endswith(f"{name}:4") and b.workspace == tmp_path / "ws/b"
        assert b.options == {"map": {"mapper.iters_per_keyframe": 8, "target": "enhanced"},
                             "ingest": {"resize": "160x128"}, "depth_model": "none"}


@pytest.mark.parametrize("name,text,where,what", [
    ("l.txt", "a ws_a\nonly_one_field\n", 2, "expected `INPUT WORKSPACE"),
    ("l.txt", "a ws_a\nb ws_b resize\n", 2, "expected an option KEY=VALUE"),
    ("l.txt", "a ws_a\nb ws_b =3\n", 2, "expected an option KEY=VALUE"),
    ("l.txt", "a 'ws_a\n", 1, "No closing quotation"),
    ("l.txt", "a ws_a resize=3\n", 1, "expected STAGE.FIELD=VALUE"),
    ("l.txt", "a ws\nb ./ws\n", 2, f"is also the workspace of"),
    ("l.yaml", "- input: a\n  workspace: b\n- input: c\n", 3, "missing workspace"),
    ("l.yaml", "- input: a\n  workspace: b\n  option: {}\n", 1, "unknown key(s) ['option']"),
    ("l.yaml", "- input: a\n  workspace: b\n  options: [1, 2]\n", 1, "options must be a mapping"),
    ("l.yaml", "- input: a\n  workspace: b\n- just a string\n", 3, "expected a mapping"),
    ("l.yaml", "- input: a\n  workspace: [x]\n", 1, "workspace must be a path"),
    ("l.yaml", "- input: a\n  workspace: b\n   bad: indent\n", 3, "not valid YAML"),
    ("l.yaml", "input: a\nworkspace: b\n", 1, "expected a YAML list"),
])
def test_bad_lines_name_file_and_line(tmp_path, name, text, where, what):
    p = _write(tmp_path, name, text)
    with pytest.raises(InputError) as e:
        read_batch_list(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}:{where}: ") and what in msg and "\n" not in msg, msg


def test_empty_or_missing_list(tmp_path):
    for text in ("", "# nothing yet\n\n"):
        with pytest.raises(InputError, match="no recordings listed"):
            read_batch_list(_write(tmp_path, "e.txt", text))
    with pytest.raises(InputError, match="batch list not found"):
        read_batch_list(tmp_path / "absent.txt")


def test_options_parse_merge_and_summary_path():
    assert parse_option("map.mapper.backend=cpu", "x") == ("map.mapper.backend", "cpu")
    assert parse_option("ingest.stride=2", "x") == ("ingest.stride", 2)
    with pytest.raises(InputError, match=r"^--option: 'map\.=1'"):
        parse_option("map.=1", "--option")
    base = normalise_options({"map.mapper.backend": "cpu", "map.target": "auto", "mesh": False}, "cli")
    top = normalise_options({"map": {"target": "enhanced"}, "mesh": True}, "list")
    assert merge_options(base, top) == {"map": {"mapper.backend": "cpu", "target": "enhanced"}, "mesh": True}
    assert base["map"]["target"] == "auto"                     # merging copies
    assert default_summary_path("runs/batch.txt") == Path("runs/batch.summary.json")


@pytest.mark.parametrize("line,what", [
    ("seq ws colour.method=x", "unknown stage(s) ['colour']"),
    ("seq ws map.mapper.no_such=1", "map: stage 'map.mapper' has no option(s) ['no_such']"),
    ("seq ws map.support_gap=-1", "map: --support-gap -1: must be >= 0"),
    ("seq ws enhance.method=sharpest", "enhance: --method 'sharpest': unknown"),
    ("seq ws mesh=maybe", "mesh='maybe': expected true or false"),
    ("seq ws ingest.input=other", "ingest.input: give the input as the entry's INPUT"),
])
def test_options_are_checked_before_any_recording_starts(tmp_path, line, what):
    p = _write(tmp_path, "l.txt", "seq ws_ok\n" + line + "\n")
    with pytest.raises(InputError) as e:
        batch_run(p, BatchConfig(ray="off"))
    assert str(e.value).startswith(f"{p}:2: ") and what in str(e.value), str(e.value)
    assert not (tmp_path / "ws_ok").exists() and not (tmp_path / "l.summary.json").exists()


def test_path_options_resolve_against_the_list_folder(tmp_path):
    (entry,) = read_batch_list(_write(tmp_path, "l.txt", "seq ws ingest.gt=gt.txt ingest.resize=160x128 "
                                                          "eval.gt=/abs/gt.txt\n"))
    from tomgs_recon.stages.batch import _resolve_paths

    opts = _resolve_paths(entry.options, tmp_path)
    job = plan_job(entry.__class__(entry.input, entry.workspace, opts, entry.source), {})
    assert job.overrides["ingest"] == {"gt": str(tmp_path / "gt.txt"), "resize": "160x128"}
    assert job.overrides["eval"] == {"gt": "/abs/gt.txt"} and job.input == str(tmp_path / "seq")


def test_summary_path_not_written_by_tomgs_is_refused(tmp_path):
    p = _write(tmp_path, "l.txt", "seq ws\n")
    _write(tmp_path, "l.summary.json", '{"mine": 1}\n')
    with pytest.raises(InputError, match="l.summary.json: file exists and was not written by tomgs"):
        batch_run(p, BatchConfig(ray="off"))


def test_run_tasks_one_by_one_isolates_failures():
    seen = []
    out = run_tasks(math.sqrt, [4.0, -1.0, 9.0], use_ray=False, on_done=lambda o: seen.append(o.index))
    assert seen == [0, 1, 2] and [o.ok for o in out] == [True, False, True]
    assert out[0].value == 2.0 and out[2].value == 3.0 and out[0].engine == "local"
    assert out[1].error == "math domain error" and out[1].error_type == "ValueError"


def test_engine_without_ray(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)      # `import ray` raises ImportError
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert not ray_available()
    eng = resolve_engine(None)
    assert not eng.use_ray and "Ray not installed" in eng.description
    with pytest.raises(InputError, match="Ray is not installed"):
        resolve_engine(True)
    with pytest.raises(InputError, match="--ray-address ray://head:10001: Ray is off or not installed"):
        resolve_engine(None, "ray://head:10001")
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")     # a cluster in the environment: still one by one
    assert not resolve_engine(None).use_ray
    with pytest.raises(InputError, match="--workers 0"):
        resolve_engine(False, workers=0)


def test_engine_with_ray_local_and_cluster(monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    eng = resolve_engine(None, cpus_per_task=1, workers=3)
    assert eng.use_ray and eng.address is None and eng.workers == 3 and "local Ray (3 CPUs" in eng.description
    assert resolve_engine(None).workers == max(1, (os.cpu_count() or 1) // 2)
    monkeypatch.setenv("RAY_ADDRESS", "head:6379")
    eng = resolve_engine(None)
    assert eng.address == "head:6379" and eng.workers is None and "Ray cluster head:6379" in eng.description
    assert not resolve_engine(False).use_ray


@pytest.mark.parametrize("over,text", [({"ray": "maybe"}, "--ray 'maybe'"), ({"workers": 0}, "--workers 0"),
                                       ({"cpus_per_task": 0}, "--cpus-per-task 0"), ({"retries": -1}, "--retries -1")])
def test_batch_config_check_comes_first(tmp_path, over, text):
    with pytest.raises(InputError) as e:
        batch_run(tmp_path / "no_list.txt", BatchConfig(**over))    # the list is never read
    assert text in str(e.value)


def test_warnings_name_the_recording(caplog):
    from tomgs_recon.stages.batch import _labelled_warnings
    from tomgs_recon.stages.progress import warn

    with caplog.at_level("WARNING", logger="tomgs"):
        with _labelled_warnings("lab_01"):
            warn("track: 3 frames not posed")
        warn("after")
    assert [r.getMessage() for r in caplog.records] == ["lab_01: track: 3 frames not posed", "after"]
