"""Stage runners report progress through the installed renderer only (one style, drawn by the CLI)
and warnings through the ``tomgs`` logger."""
from __future__ import annotations

import logging

from tomgs_recon.stages import progress


def _recorder():
    bars: dict[str, list] = {}
    closed: list[str] = []

    def renderer(label):
        bars[label] = []
        return (lambda done, total, info="": bars[label].append((done, total, info))), (lambda: closed.append(label))
    return renderer, bars, closed


def test_simulate_stage_reports_through_the_renderer(tmp_path):
    from tomgs_recon.stages.simulate import SimConfig, SimulateConfig, run

    renderer, bars, closed = _recorder()
    prev = progress.set_renderer(renderer)
    try:
        run(tmp_path / "seq", SimulateConfig(sim=SimConfig(frames=3, width=64, height=48)))
    finally:
        progress.set_renderer(prev)
    assert set(bars) == {"simulate render", "simulate write"} and sorted(closed) == sorted(bars)
    assert bars["simulate render"][-1][:2] == (3, 3) and bars["simulate write"][-1][:2] == (3, 3)


def test_without_a_renderer_bars_are_silent_and_disabled_bars_never_open():
    renderer, bars, _ = _recorder()
    prev = progress.set_renderer(None)
    try:
        with progress.progress_bar("x") as bar:
            bar(1, 2, "")
        progress.set_renderer(renderer)
        with progress.progress_bar("y", enabled=False) as bar:
            bar(1, 2, "")
    finally:
        progress.set_renderer(prev)
    assert bars == {}


def test_warnings_go_to_the_tomgs_logger():
    got: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            got.append(record.getMessage())

    log = logging.getLogger("tomgs")
    h, level = Keep(logging.WARNING), log.level
    log.addHandler(h)
    log.setLevel(logging.INFO)
    try:
        progress.warn("frames 3-5 lost")
    finally:
        log.removeHandler(h)
        log.setLevel(level)
    assert got == ["frames 3-5 lost"]


def test_cli_renderer_nests_bars_in_one_live_display():
    from tomgs_cli import progress as cli_progress

    upd_a, close_a = cli_progress._bar("tomgs run")
    live = cli_progress._live
    upd_b, close_b = cli_progress._bar("map")
    assert cli_progress._live is live and len(live.tasks) == 2
    upd_b(5, 10, "123 Gaussians")
    assert live.tasks[1].completed == 5 and live.tasks[1].fields["info"] == "123 Gaussians"
    close_b()
    assert cli_progress._live is live
    close_a()
    assert cli_progress._live is None
