"""Property-based fuzzing of the input boundary (hypothesis, derandomised, about a minute in all).

Mutated frames, calibrations, timestamps, bags, priors and ground truth are thrown at
`tomgs ingest`, `tomgs depth` and `tomgs eval` on an existing good workspace. Whatever the input,
the command either succeeds or exits 1 with exactly one `error:` line, never a traceback, and a
rejected input never changes the workspace.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, str(Path(__file__).parent))
from test_formats_bags import RRXIO, TS2, image_msg, write_bag  # noqa: E402
from test_safety import H, N, W, cli, make_input, tree_state  # noqa: E402

from tomgs_formats import trajectory as tj  # noqa: E402
from tomgs_formats.calibration import Calibration, write_calibration  # noqa: E402

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


class Target:
    """A good workspace and its pristine copy; ``check`` runs one command against it."""

    def __init__(self, root: Path, ws: Path):
        self.root, self.ws = root, ws
        self.pristine = root / "pristine"
        shutil.copytree(ws, self.pristine)
        self.state = tree_state(ws)

    def check(self, *args) -> int:
        r = cli(*args)
        assert r.exit_code in (0, 1), r.output
        assert "Traceback" not in r.output, r.output
        assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
        if r.exit_code == 1:
            assert sum(ln.startswith("error:") for ln in r.output.splitlines()) == 1, r.output
            now = tree_state(self.ws)
            changed = sorted(k for k in set(now) | set(self.state) if now.get(k) != self.state.get(k))
            assert not changed, f"rejected input changed {changed} in the workspace: {args}; {r.output}"
        else:  # the mutation happened to be valid input: put the good workspace back
            shutil.rmtree(self.ws)
            shutil.copytree(self.pristine, self.ws)
        return r.exit_code


@pytest.fixture(scope="module")
def target(tmp_path_factory) -> Target:
    root = tmp_path_factory.mktemp("fuzz")
    src = make_input(root / "good")
    ws = root / "ws"
    assert cli("ingest", src, ws, "--resize", "native").exit_code == 0
    assert cli("enhance", ws).exit_code == 0
    T = np.tile(np.eye(4), (N, 1, 1))
    T[:, 0, 3] = 0.05 * np.arange(N)
    tj.write_tum(ws / "tracking" / "trajectory.txt", 10 + 0.1 * np.arange(N), T)
    tj.write_tum(ws / "groundtruth.txt", 10 + 0.1 * np.arange(N), T)
    return Target(root, ws)


def _fresh(target: Target, name: str) -> Path:
    d = target.root / name
    shutil.rmtree(d, ignore_errors=True)
    return make_input(d)


def _mutate(data: bytes, edits: list[tuple[int, int]], cut: float | None) -> bytes:
    b = bytearray(data)
    for pos, val in edits:
        b[pos % len(b)] = val
    if cut is not None:
        b = b[: int(len(b) * cut)]
    return bytes(b)


EDITS = st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 255)), max_size=6)
CUT = st.none() | st.floats(0.0, 1.0)
NUMBER = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**9, 10**9),
                   st.sampled_from(["abc", "", "[]", "{a: 1}", "1e400", "-0", "0x10"]))


@FUZZ
@given(frame=st.integers(0, N - 1), edits=EDITS, cut=CUT)
def test_fuzz_frames(target, frame, edits, cut):
    src = _fresh(target, "in_frames")
    p = src / "thermal" / f"{frame:06d}.png"
    p.write_bytes(_mutate(p.read_bytes(), edits, cut))
    target.check("ingest", src, target.ws)


@FUZZ
@given(values=st.dictionaries(st.sampled_from(["fx", "fy", "cx", "cy", "width", "height", "k1", "k2", "p1",
                                               "distortion_model"]), NUMBER, min_size=1, max_size=4),
       drop=st.sets(st.sampled_from(["fx", "cy", "width"]), max_size=1))
def test_fuzz_calibration(target, values, drop):
    src = _fresh(target, "in_calib")
    write_calibration(src / "calib.yaml", Calibration(60.0, 60.0, 31.5, 23.5, W, H, "radtan", [0, 0, 0, 0]))
    lines = {ln.split(":")[0]: ln for ln in (src / "calib.yaml").read_text().splitlines()}
    for k, v in values.items():
        lines[k] = f"{k}: {v}"
    for k in drop:
        lines.pop(k, None)
    (src / "calib.yaml").write_text("\n".join(lines.values()) + "\n")
    target.check("ingest", src, target.ws)


@FUZZ
@given(lines=st.lists(st.one_of(NUMBER.map(str), st.text(max_size=12)), min_size=0, max_size=N + 2))
def test_fuzz_timestamps(target, lines):
    src = _fresh(target, "in_times")
    (src / "times.txt").write_text("\n".join(lines) + "\n")
    target.check("ingest", src, target.ws)


@FUZZ
@given(edits=EDITS, cut=CUT)
def test_fuzz_bag(target, edits, cut):
    d = target.root / "bag"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    rng = np.random.default_rng(0)
    msgs = [image_msg(TS2, False, i, rng.integers(0, 16383, (H, W)).astype(np.uint16), "mono16") for i in range(3)]
    bag = write_bag(d / "rec", "mcap", {RRXIO: ("sensor_msgs/msg/Image", msgs)})
    write_calibration(d / "calib.yaml", Calibration(60.0, 60.0, 31.5, 23.5, W, H))
    files = sorted(p for p in bag.rglob("*") if p.is_file() and p.suffix == ".mcap")
    files[0].write_bytes(_mutate(files[0].read_bytes(), edits, cut))
    target.check("ingest", bag, target.ws, "--calib", d / "calib.yaml")


ARRAYS = st.tuples(st.sampled_from([(H, W), (H // 2, W // 2), (10, 40), (H, W, 3), (0, 0), (H,)]),
                   st.sampled_from([np.float32, np.float64, np.uint16, np.int8, np.bool_, np.complex64]),
                   st.sampled_from([0.0, np.nan, np.inf, -5.0, 2.0, 1e30]))


@FUZZ
@given(maps=st.lists(ARRAYS, min_size=1, max_size=N), kind=st.sampled_from(["depth", "disparity"]))
def test_fuzz_priors(target, maps, kind):
    d = target.root / "pri"
    shutil.rmtree(d, ignore_errors=True)
    d.mkdir()
    for i in range(N):
        shape, dtype, fill = maps[i % len(maps)]
        with np.errstate(invalid="ignore", over="ignore"):
            a = np.full(shape, 2.0, dtype=np.float64)
            a.flat[:: max(1, a.size // 5 or 1)] = fill
            np.save(d / f"{i:06d}.npy", a.astype(dtype))
    target.check("depth", target.ws, "--model", "external", "--from", d, "--prior-kind", kind)


@FUZZ
@given(rows=st.lists(st.lists(NUMBER.map(str), min_size=0, max_size=13), min_size=0, max_size=N + 1),
       sep=st.sampled_from([" ", ",", "\t"]))
def test_fuzz_ground_truth(target, rows, sep):
    gt = target.root / "gt.txt"
    gt.write_text("\n".join(sep.join(r) for r in rows) + "\n")
    target.check("eval", target.ws, "--gt", gt)
