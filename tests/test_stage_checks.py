"""Every stage config has a ``check()`` (COLMAP ``Options::Check`` style): the defaults pass, a bad
value raises one ``InputError`` naming the option and the value, and the runner calls it before
touching any file."""
from __future__ import annotations

import dataclasses

import pytest

from tomgs_formats.workspace import Workspace
from tomgs_recon.errors import InputError
from tomgs_recon.stages import pipeline

REQUIRED = {"ingest": {"input": "in"}, "export": {"kind": "ply", "out": "o.ply"}}
BAD = [  # (stage, field overrides, text the message must hold)
    ("ingest", {"stride": 0}, "--stride 0"),
    ("ingest", {"gt_format": "csv"}, "--gt-format 'csv'"),
    ("enhance", {"method": "nope"}, "--method 'nope'"),
    ("enhance", {"window": 0}, "--window 0"),
    ("depth", {"batch": 0}, "--batch 0"),
    ("depth", {"prior_kind": "depht", "model": "external"}, "--prior-kind 'depht'"),
    ("depth", {"device": "tpu"}, "--device 'tpu'"),
    ("depth", {"model": "none", "scale": 2.0}, "only apply to --model external"),
    ("calibrate", {"model": "OPENCV"}, "--model 'OPENCV'"),
    ("track", {"tracking_image": "raw"}, "--tracking-image 'raw'"),
    ("track", {"method": "slam"}, "--method 'slam'"),
    ("track", {"tracker.operator": "raft"}, "--operator 'raft'"),
    ("track", {"from_colmap": "a", "from_tum": "b"}, "--from-colmap and --from-tum"),
    ("map", {"target": "kelvin"}, "--target 'kelvin'"),
    ("map", {"support_gap": -1}, "--support-gap -1"),
    ("map", {"sensor_field_px": -2}, "--sensor-field -2"),
    ("map", {"kelvin_per_count": 0.0}, "--kelvin-per-count 0.0"),
    ("map", {"mapper.appearance.model": "pixel"}, "--appearance 'pixel'"),
    ("map", {"mapper.coarse_factor": 0}, "--coarse 0"),
    ("map", {"submaps.count": "0"}, "--submaps '0'"),
    ("map", {"submaps.overlap": -1}, "--submap-overlap -1"),
    ("render", {"colormap": "jet"}, "--colormap 'jet'"),
    ("render", {"every": -1}, "--every -1"),
    ("eval", {"gt_format": "csv"}, "--gt-format 'csv'"),
    ("export", {"kind": "obj"}, "export kind 'obj'"),
    ("export", {"layout": "sh3"}, "--layout 'sh3'"),
    ("mesh", {"min_alpha": 1.5}, "--min-alpha 1.5"),
    ("simulate", {"prior_format": "exr"}, "--prior-format 'exr'"),
]
STAGES = sorted({s for s, _, _ in BAD})


def _config(stage: str, over: dict):
    """The stage's default config with ``over`` set afterwards (as the CLI sets nested options)."""
    cfg = pipeline.make_config(stage, **REQUIRED.get(stage, {}))
    for key, value in over.items():
        *path, name = key.split(".")
        obj = cfg
        for p in path:
            obj = getattr(obj, p)
        setattr(obj, name, value)
    return cfg


@pytest.mark.parametrize("stage", STAGES)
def test_defaults_pass_check(stage):
    pipeline.make_config(stage, **REQUIRED.get(stage, {})).check()


@pytest.mark.parametrize("stage,over,text", BAD, ids=[f"{s}-{next(iter(o))}" for s, o, _ in BAD])
def test_bad_value_names_option_and_value(stage, over, text):
    cfg = _config(stage, over)
    with pytest.raises(InputError) as e:
        cfg.check()
    assert text in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("stage", ["enhance", "depth", "track", "map", "render", "eval", "mesh"])
def test_runner_checks_before_reading_the_workspace(stage, tmp_path):
    stage_bad = {s: o for s, o, _ in reversed(BAD)}
    cfg = _config(stage, stage_bad[stage])
    ws = Workspace(tmp_path / "missing")      # no workspace at all: a later check would say "missing"
    with pytest.raises(InputError):
        pipeline.stage_module(stage).run(ws, cfg)
    assert not ws.root.exists()


def test_every_stage_config_has_check():
    for stage in pipeline.STAGE_ORDER + ("calibrate", "export", "simulate"):
        cls = pipeline.config_class(stage)
        assert dataclasses.is_dataclass(cls) and callable(getattr(cls, "check", None)), stage


def test_cli_shows_the_config_defaults_and_leaves_validation_to_check(tmp_path):
    from typer.testing import CliRunner

    from tomgs_cli.app import app
    from tomgs_recon.stages.map import MapStageConfig

    d = MapStageConfig()
    r = CliRunner().invoke(app, ["map", "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0
    line = next(ln for ln in r.output.splitlines() if "--init-iterations" in ln)
    assert f"[default: ({d.mapper.init_iterations})]" in line
    r = CliRunner().invoke(app, ["map", str(tmp_path / "ws"), "--coarse", "0"])
    assert r.exit_code == 1 and "error: --coarse 0: must be >= 1" in r.output
    assert not (tmp_path / "ws").exists()


def test_top_level_help_does_not_load_the_stage_modules():
    import subprocess
    import sys

    code = ("import sys; from typer.testing import CliRunner; from tomgs_cli.app import app; "
            "r = CliRunner().invoke(app, ['--help']); assert r.exit_code == 0 and 'simulate' in r.output; "
            "print(sorted(m for m in sys.modules if m.startswith('tomgs_recon.stages') or m == 'torch'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
