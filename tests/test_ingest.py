"""`tomgs ingest` through the CLI: simulator-style folders, bags, masks, ground truth, bad input."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats import trajectory as tj
from tomgs_formats.calibration import Calibration, build_undistorter, write_calibration
from tomgs_formats.frames import read_camera, read_frames
from tomgs_formats.images import read_image, write_png
from tomgs_formats.workspace import Workspace
from tomgs_recon.geometry.camera import quat_wxyz_to_matrix

sys.path.insert(0, str(Path(__file__).parent))
from test_formats_bags import RRXIO, STAMP0, TS2, image_msg, write_bag  # noqa: E402

W, H = 160, 128
runner = CliRunner()


def ingest(*args):
    return runner.invoke(app, ["ingest", *map(str, args)])


def make_sequence(root: Path, n=6, dtype=np.uint16, dist=None, times=None, size=(W, H)):
    """A folder laid out the way `tomgs simulate` writes one."""
    (root / "thermal").mkdir(parents=True)
    rng = np.random.default_rng(0)
    frames = []
    for i in range(n):
        hi = 16383 if dtype == np.uint16 else 255
        img = rng.integers(0, hi, (size[1], size[0])).astype(dtype)
        write_png(root / "thermal" / f"{i:06d}.png", img)
        frames.append(img)
    t = times if times is not None else [100.0 + 0.05 * i for i in range(n)]
    (root / "times.txt").write_text("".join(f"{v:.6f}\n" for v in t))
    model, d = dist if dist else ("none", [])
    write_calibration(root / "calib.yaml", Calibration(150.0, 150.0, size[0] / 2 - 0.5, size[1] / 2 - 0.5,
                                                       size[0], size[1], model, d))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = np.arange(n)[:, None] * [0.1, 0, 0]
    tj.write_tum(root / "groundtruth.txt", t, T)
    (root / "depth").mkdir()
    (root / "prior").mkdir()
    np.save(root / "depth" / "000000.npy", np.ones((size[1], size[0]), np.float32))
    return frames, T


def assert_not_ingested(ws: Path, res, *needles):
    assert res.exit_code != 0, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.output
    for n in needles:
        assert n in lines[0], lines[0]
    assert not (ws / "frames.json").exists()
    assert not (ws / "camera.json").exists()
    assert not (ws / "raw").exists()


def test_simulator_folder_no_flags(tmp_path):
    frames, T = make_sequence(tmp_path / "seq")
    ws = tmp_path / "ws"
    res = ingest(tmp_path / "seq", ws)
    assert res.exit_code == 0, res.output
    assert "ingest" in res.output and "frames=6" in res.output
    w = Workspace(ws)
    recs = read_frames(w)
    assert [r.name for r in recs] == [f"{i:06d}.png" for i in range(6)]
    np.testing.assert_allclose([r.timestamp for r in recs], [100.0 + 0.05 * i for i in range(6)])
    assert recs[2].source.endswith("thermal/000002.png") and recs[0].flags == []
    cam = read_camera(w)
    assert (cam.width, cam.height) == (320, 256)  # default working resolution (the paper's)
    assert cam.fx == pytest.approx(300.0) and cam.cx == pytest.approx(159.5) and cam.cy == pytest.approx(127.5)
    orig = json.loads((ws / "camera.json").read_text())["original"]
    assert orig["width"] == W and orig["fx"] == 150.0 and orig["undistortion"] == "none"
    raw = read_image(w.raw_frame(3))
    assert raw.dtype == np.uint16 and raw.shape == (256, 320)
    t_gt, T_gt = tj.read_tum(w.gt_trajectory)
    np.testing.assert_allclose(T_gt, T, atol=1e-9)
    man = json.loads((ws / "manifest.json").read_text())["stages"]["ingest"]
    assert man["status"] == "done" and man["figures"]["frames"] == 6 and man["figures"]["bits"] == 16
    # unchanged -> skipped; --force redoes it; native size keeps pixels bit-exact
    res = ingest(tmp_path / "seq", ws)
    assert res.exit_code == 0 and "skipped" in res.output
    res = ingest(tmp_path / "seq", ws, "--resize", "native", "--force")
    assert res.exit_code == 0, res.output
    np.testing.assert_array_equal(read_image(w.raw_frame(4)), frames[4])
    assert read_camera(w).width == W


def test_distortion_mask_and_resize(tmp_path):
    dist = ("equidistant", [-0.092, 0.040, -0.038, 0.0107])
    make_sequence(tmp_path / "seq", n=3, dist=dist)
    mask = np.full((H, W), 255, np.uint8)
    mask[H - 20:, :] = 0  # the vehicle's hood
    write_png(tmp_path / "hood.png", mask)
    ws = tmp_path / "ws"
    res = ingest(tmp_path / "seq", ws, "--mask", tmp_path / "hood.png", "--resize", "80x64")
    assert res.exit_code == 0, res.output
    w = Workspace(ws)
    und = build_undistorter(Calibration(150.0, 150.0, W / 2 - 0.5, H / 2 - 0.5, W, H, *dist))
    cam = read_camera(w)
    expect = und.camera.resized(80, 64)
    assert cam == expect and cam.fx != 75.0  # undistortion changed the focal length
    m = read_image(w.mask_png)
    assert m.shape == (64, 80) and set(np.unique(m)) == {0, 255}
    assert (m[-3:] == 0).all() and (m[:20] == 255).all()
    assert read_image(w.raw_frame(0)).shape == (64, 80)
    orig = json.loads(w.camera_json.read_text())["original"]
    assert orig["distortion_model"] == "equidistant" and orig["distortion"][0] == -0.092
    assert orig["undistortion"].startswith("cv2.fisheye")


def test_bag_input_and_kitti_gt(tmp_path):
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 16383, (H, W)).astype(np.uint16) for _ in range(4)]
    bag = write_bag(tmp_path / "rrxio", "mcap",
                    {RRXIO: ("sensor_msgs/msg/Image", [image_msg(TS2, False, i, im, "mono16", pad=4)
                                                       for i, im in enumerate(imgs)]),
                     "/sensor_platform/camera_visual/img": ("sensor_msgs/msg/Image",
                                                            [image_msg(TS2, False, 0, imgs[0], "mono16")])})
    write_calibration(tmp_path / "thermal.yaml", Calibration(150, 150, 79.5, 63.5, W, H))
    T = np.tile(np.eye(4), (4, 1, 1))
    T[:, :3, :3] = quat_wxyz_to_matrix(rng.normal(size=(4, 4)))
    tj.write_kitti(tmp_path / "poses_thermal.txt", T)
    ws = tmp_path / "ws"
    res = ingest(bag, ws, "--calib", tmp_path / "thermal.yaml", "--resize", "native",
                 "--gt", tmp_path / "poses_thermal.txt")
    assert res.exit_code == 0, res.output
    w = Workspace(ws)
    recs = read_frames(w)
    np.testing.assert_allclose([r.timestamp for r in recs], [STAMP0 + i + 0.25 for i in range(4)])
    assert recs[0].source.startswith(RRXIO + "@")
    np.testing.assert_array_equal(read_image(w.raw_frame(2)), imgs[2])
    t_gt, T_gt = tj.read_tum(w.gt_trajectory)  # KITTI converted to TUM on the frame times
    np.testing.assert_allclose(t_gt, [r.timestamp for r in recs], atol=1e-6)
    np.testing.assert_allclose(T_gt, T, atol=1e-7)


def test_vivid_layout_no_flags(tmp_path):
    root = tmp_path / "indoor_robust_global"
    (root / "Thermal" / "data").mkdir(parents=True)
    for i in range(1, 4):
        ramp = (np.arange(H * W).reshape(H, W) % 50).astype(np.uint16)  # not a dead (constant) frame
        write_png(root / "Thermal" / "data" / f"{i:06d}.png", 2000 + i + ramp)
    (root / "Thermal" / "timestamps.txt").write_text(
        "2019-11-04 17:31:04.500000\n2019-11-04 17:31:04.550000\n2019-11-04 17:31:04.600000\n")
    (root / "calibration").mkdir()
    (root / "calibration" / "calib_ther_to_rgb.yaml").write_text(
        "K_Thermal: 150.0 0.0 79.5 0.0 151.0 63.5 0.0 0.0 1.0\nK_RGB: 1 0 0 0 1 0 0 0 1\n"
        "R: 1 0 0 0 1 0 0 0 1\nT: 0.1 0 0\n")
    T = np.tile(np.eye(4), (3, 1, 1))
    T[:, 0, 3] = [0, 0.1, 0.2]
    tj.write_kitti(root / "poses_thermal.txt", T)
    ws = tmp_path / "ws"
    res = ingest(root, ws, "--resize", "native")
    assert res.exit_code == 0, res.output
    w = Workspace(ws)
    recs = read_frames(w)
    np.testing.assert_allclose(np.diff([r.timestamp for r in recs]), [0.05, 0.05], atol=1e-6)
    assert read_camera(w) == type(read_camera(w))(150.0, 151.0, 79.5, 63.5, W, H)
    assert int(read_image(w.raw_frame(2))[0, 0]) == 2003
    t_gt, T_gt = tj.read_tum(w.gt_trajectory)
    np.testing.assert_allclose(T_gt, T, atol=1e-9)
    np.testing.assert_allclose(t_gt, [r.timestamp for r in recs], atol=1e-6)


def test_8bit_accepted_with_warning(tmp_path):
    make_sequence(tmp_path / "seq", n=3, dtype=np.uint8)
    ws = tmp_path / "ws"
    res = ingest(tmp_path / "seq", ws, "--resize", "native")
    assert res.exit_code == 0, res.output
    assert "warning:" in res.output and "8-bit" in res.output
    assert read_image(Workspace(ws).raw_frame(0)).dtype == np.uint8


# --- bad input: one line naming the culprit, non-zero exit, nothing that looks ingested ----
def test_bad_empty_folder(tmp_path):
    (tmp_path / "empty").mkdir()
    res = ingest(tmp_path / "empty", tmp_path / "ws")
    assert_not_ingested(tmp_path / "ws", res, "empty", "no image frames")


def test_bad_mixed_sizes(tmp_path):
    make_sequence(tmp_path / "seq", n=4)
    write_png(tmp_path / "seq" / "thermal" / "000002.png", np.zeros((H, W + 2), np.uint16))
    res = ingest(tmp_path / "seq", tmp_path / "ws")
    assert_not_ingested(tmp_path / "ws", res, "000002.png", "mixed image sizes", "162x128")


def test_bad_truncated_frame(tmp_path):
    make_sequence(tmp_path / "seq", n=4)
    p = tmp_path / "seq" / "thermal" / "000003.png"
    p.write_bytes(p.read_bytes()[:500])
    res = ingest(tmp_path / "seq", tmp_path / "ws")
    assert_not_ingested(tmp_path / "ws", res, "000003.png", "truncated")


def test_bad_truncated_bag_image(tmp_path):
    im = np.zeros((H, W), np.uint16)
    m = image_msg(TS2, False, 0, im, "mono16")
    m.data = m.data[:100]
    ok = image_msg(TS2, False, 1, im, "mono16")
    bag = write_bag(tmp_path / "b", "sqlite3", {"/thermal": ("sensor_msgs/msg/Image", [m, ok])})
    write_calibration(tmp_path / "c.yaml", Calibration(150, 150, 79.5, 63.5, W, H))
    res = ingest(bag, tmp_path / "ws", "--calib", tmp_path / "c.yaml")
    assert_not_ingested(tmp_path / "ws", res, "/thermal message 0", "does not fit")


def test_bad_topics(tmp_path):
    im = np.zeros((H, W), np.uint16)
    bag = write_bag(tmp_path / "b", "mcap", {"/a/img": ("sensor_msgs/msg/Image", [image_msg(TS2, False, 0, im, "mono16")]),
                                             "/b/img": ("sensor_msgs/msg/Image", [image_msg(TS2, False, 0, im, "mono16")])})
    write_calibration(tmp_path / "c.yaml", Calibration(150, 150, 79.5, 63.5, W, H))
    res = ingest(bag, tmp_path / "ws", "--calib", tmp_path / "c.yaml")
    assert_not_ingested(tmp_path / "ws", res, "ambiguous image topic", "/a/img (1 msgs)", "/b/img (1 msgs)")
    res = ingest(bag, tmp_path / "ws", "--calib", tmp_path / "c.yaml", "--topic", "/zzz")
    assert_not_ingested(tmp_path / "ws", res, "unknown image topic '/zzz'", "/a/img (1 msgs)")


def test_bad_calibration_size(tmp_path):
    make_sequence(tmp_path / "seq", n=2)
    write_calibration(tmp_path / "seq" / "calib.yaml", Calibration(300, 300, 319.5, 255.5, 640, 512))
    res = ingest(tmp_path / "seq", tmp_path / "ws")
    assert_not_ingested(tmp_path / "ws", res, "calib.yaml", "640x512", "160x128")


def test_missing_calibration_falls_back_to_the_fov_guess(tmp_path):
    # noise frames: self-calibration (tests/test_calibrate.py) finds no structure, the guess is used
    make_sequence(tmp_path / "seq", n=2)
    (tmp_path / "seq" / "calib.yaml").unlink()
    res = ingest(tmp_path / "seq", tmp_path / "ws", "--fov-deg", "60")
    assert res.exit_code == 0, res.output
    assert "field-of-view guess" in res.output
    cam = json.loads((tmp_path / "ws" / "camera.json").read_text())
    assert cam["original"]["self_calibration"]["self_calibrated"] is False
    assert cam["original"]["fx"] == pytest.approx(0.5 * W / np.tan(np.radians(30)))


@pytest.mark.parametrize("times,kind", [([0.0, 0.1, 0.1, 0.3], "duplicate"), ([0.0, 0.2, 0.1, 0.3], "non-monotonic")])
def test_bad_timestamps(tmp_path, times, kind):
    make_sequence(tmp_path / "seq", n=4, times=times)
    res = ingest(tmp_path / "seq", tmp_path / "ws")
    assert_not_ingested(tmp_path / "ws", res, "times.txt", f"{kind} timestamp", "frame 2")


def test_bad_rerun_keeps_the_earlier_complete_ingest(tmp_path):
    make_sequence(tmp_path / "seq", n=3)
    ws = tmp_path / "ws"
    assert ingest(tmp_path / "seq", ws, "--resize", "native").exit_code == 0
    before = {p.name: p.read_bytes() for p in (ws / "frames.json", ws / "camera.json", ws / "groundtruth.txt")}
    raw_before = sorted((ws / "raw").iterdir())
    p = tmp_path / "seq" / "thermal" / "000001.png"
    p.write_bytes(p.read_bytes()[:300])
    res = ingest(tmp_path / "seq", ws, "--resize", "native", "--force")
    assert res.exit_code != 0
    # the failed rerun touched nothing: the earlier set is complete and consistent
    assert {n: (ws / n).read_bytes() for n in before} == before
    assert sorted((ws / "raw").iterdir()) == raw_before
    assert not [q for q in ws.iterdir() if ".tmp" in q.name]
    # a rejected input leaves the manifest as it was too: the earlier ingest stays the record
    man = json.loads((ws / "manifest.json").read_text())["stages"]["ingest"]
    assert man["status"] == "done" and "000001.png" in res.output


def test_bad_kitti_rerun_keeps_the_earlier_ingest(tmp_path):
    _, T = make_sequence(tmp_path / "seq", n=4)
    ws = tmp_path / "ws"
    assert ingest(tmp_path / "seq", ws, "--resize", "native").exit_code == 0
    frames_before = (ws / "frames.json").read_bytes()
    tj.write_kitti(tmp_path / "short.txt", T[:3])
    res = ingest(tmp_path / "seq", ws, "--resize", "native", "--gt", tmp_path / "short.txt",
                 "--gt-format", "kitti", "--force")
    assert res.exit_code != 0 and "short.txt" in res.output and "3 KITTI poses for 4 frames" in res.output
    assert (ws / "frames.json").read_bytes() == frames_before and (ws / "groundtruth.txt").exists()


def test_bad_mask_size(tmp_path):
    make_sequence(tmp_path / "seq", n=2)
    write_png(tmp_path / "m.png", np.zeros((10, 10), np.uint8))
    res = ingest(tmp_path / "seq", tmp_path / "ws", "--mask", tmp_path / "m.png")
    assert_not_ingested(tmp_path / "ws", res, "m.png", "10x10", "160x128")


def test_kill9_mid_ingest_leaves_nothing_finished(tmp_path):
    """A SIGKILL while frames are written leaves no raw/, frames.json or camera.json; a rerun works."""
    import os
    import signal
    import subprocess
    import time

    make_sequence(tmp_path / "seq", n=40)
    ws = tmp_path / "ws"
    script = (
        "import time\n"
        "import tomgs_recon.stages.ingest as ing\n"
        "from tomgs_formats.workspace import Workspace\n"
        "orig = ing.write_png\n"
        "def slow(p, a):\n"
        "    orig(p, a); time.sleep(0.1)\n"
        "ing.write_png = slow\n"
        f"ing.run(Workspace({str(ws)!r}), ing.IngestConfig(input={str(tmp_path / 'seq')!r}, resize='native'))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    deadline = time.time() + 30
    written = 0
    while time.time() < deadline and proc.poll() is None:
        tmps = [p for p in ws.glob(".raw.dir-*")] if ws.exists() else []
        written = sum(len(list(p.glob("*.png"))) for p in tmps)
        if written >= 3:
            break
        time.sleep(0.05)
    assert proc.poll() is None and written >= 3, "ingest finished or never started before the kill"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (ws / "raw").exists() and not (ws / "frames.json").exists() and not (ws / "camera.json").exists()
    man = json.loads((ws / "manifest.json").read_text())["stages"]["ingest"]
    assert man["status"] == "running"  # never marked done
    res = ingest(tmp_path / "seq", ws, "--resize", "native")
    assert res.exit_code == 0, res.output
    assert len(read_frames(Workspace(ws))) == 40 and not list(ws.glob(".raw.dir-*"))


def test_rerun_with_the_input_spelt_relative_or_absolute_is_up_to_date(tmp_path, monkeypatch):
    """The ingest fingerprint uses resolved paths: the same input named relative to the current
    folder or absolute (as `tomgs batch` names it) is the same ingest."""
    make_sequence(tmp_path / "seq")
    monkeypatch.chdir(tmp_path)
    res = ingest(Path("seq"), Path("ws"))
    assert res.exit_code == 0, res.output
    res = ingest(tmp_path / "seq", tmp_path / "ws")
    assert res.exit_code == 0 and "skipped" in res.output, res.output
    man = json.loads((tmp_path / "ws" / "manifest.json").read_text())["stages"]["ingest"]
    assert man["params"]["input"] == str((tmp_path / "seq").resolve())


@pytest.mark.parametrize("native,expect", [((640, 512), (320, 256)), ((640, 480), (320, 240)),
                                           ((160, 120), (320, 240)), ((80, 60), (320, 240)),
                                           ((1920, 1080), (320, 176)), ((382, 288), (320, 240))])
def test_auto_working_size_keeps_the_aspect_ratio(native, expect):
    from tomgs_recon.stages.ingest import parse_resize
    w, h = parse_resize("auto", native)
    assert (w, h) == expect
    assert w % 8 == 0 and h % 8 == 0
    assert abs(w / h - native[0] / native[1]) < 0.03 * native[0] / native[1]
    assert parse_resize("native", native) == native and parse_resize("200x100", native) == (200, 100)
