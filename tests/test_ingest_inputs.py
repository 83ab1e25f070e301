"""Input forms of `tomgs ingest`: TIFFs OpenCV cannot decode, TIFF stacks, video files, folders
without timestamps, --frames/--stride, dead (dropout) frames, too few frames."""
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from typer.testing import CliRunner

from tomgs_cli.app import app
from tomgs_formats.calibration import Calibration, write_calibration
from tomgs_formats.frames import FLAG_DROPOUT, read_frames
from tomgs_formats.imagefolder import open_input, parse_selection
from tomgs_formats.images import read_image, write_png
from tomgs_formats.workspace import Workspace
from tomgs_recon.enhance.dropout import dropout_reason
from tomgs_recon.errors import InputError

DUNR = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "thermitage_dunr"
W, H = 96, 80
runner = CliRunner()


def cli(*args):
    return runner.invoke(app, [*map(str, args)])


def error_line(res) -> str:
    assert res.exit_code != 0, res.output
    lines = [ln for ln in res.output.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, res.output
    return lines[0]


def calib(folder: Path, size=(W, H)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    write_calibration(folder / "calib.yaml", Calibration(100.0, 100.0, size[0] / 2 - 0.5, size[1] / 2 - 0.5,
                                                         size[0], size[1], "none", []))


def scene_frames(n: int, dtype=np.uint16, seed: int = 0) -> list[np.ndarray]:
    """A smooth textured scene panning 2 px per frame, with sensor noise (16-bit counts or 8-bit)."""
    rng = np.random.default_rng(seed)
    big = cv2.GaussianBlur(rng.random((H + 4 * n, W + 4 * n)).astype(np.float32), (0, 0), 3)
    big = (big - big.min()) / (big.max() - big.min())
    out = []
    for i in range(n):
        f = big[i: i + H, 2 * i: 2 * i + W]
        if dtype == np.uint16:
            f = 8000 + 3000 * f + rng.normal(0, 4, f.shape)
            out.append(np.clip(f, 0, 65535).astype(np.uint16))
        else:
            out.append(np.clip(20 + 200 * f + rng.normal(0, 1, f.shape), 0, 255).astype(np.uint8))
    return out


def write_tiff_without_photometric(path: Path, img: np.ndarray, photometric: str = "minisblack") -> None:
    """A TIFF written by tifffile whose PhotometricInterpretation tag is then renamed to a private
    tag, as some camera software writes them (OpenCV refuses such files)."""
    tifffile.imwrite(path, img, photometric=photometric)
    with tifffile.TiffFile(path) as tif:
        tag = tif.pages[0].tags["PhotometricInterpretation"]
        off, order = tag.offset, tif.byteorder
    raw = bytearray(path.read_bytes())
    raw[off: off + 2] = struct.pack(order + "H", 65000)
    path.write_bytes(bytes(raw))


# --- TIFF ------------------------------------------------------------------------------------
def test_tiff_without_photometric_tag(tmp_path):
    img = scene_frames(1)[0]
    p = tmp_path / "frame.tiff"
    write_tiff_without_photometric(p, img)
    with tifffile.TiffFile(p) as tif:
        assert "PhotometricInterpretation" not in tif.pages[0].tags
    assert cv2.imread(str(p), cv2.IMREAD_UNCHANGED) is None  # the fallback is what reads it
    got = read_image(p)
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, img)
    # a folder of such frames ingests end to end
    seq = tmp_path / "seq"
    (seq / "thermal").mkdir(parents=True)
    for i, f in enumerate(scene_frames(3)):
        write_tiff_without_photometric(seq / "thermal" / f"{i:06d}.tiff", f)
    calib(seq)
    (seq / "times.txt").write_text("0.0\n0.1\n0.2\n")
    res = cli("ingest", seq, tmp_path / "ws", "--resize", "native")
    assert res.exit_code == 0, res.output
    np.testing.assert_array_equal(read_image(Workspace(tmp_path / "ws").raw_frame(2)), scene_frames(3)[2])


def test_tiff_unsupported_layouts_are_one_line_errors(tmp_path):
    rgb = tmp_path / "rgb.tiff"
    write_tiff_without_photometric(rgb, np.zeros((20, 30, 3), np.uint8), "rgb")
    with pytest.raises(InputError, match=r"rgb.tiff: TIFF with 3 samples per pixel"):
        read_image(rgb)
    flt = tmp_path / "float.tiff"
    write_tiff_without_photometric(flt, np.zeros((20, 30), np.float32))
    with pytest.raises(InputError, match=r"float.tiff: .*float32"):
        read_image(flt)


@pytest.mark.skipif(not DUNR.is_dir(), reason="shared DUNR data not present")
def test_real_dunr_tiff():
    img = read_image(DUNR / "thermal" / "000000.tiff")
    assert img.dtype == np.uint16 and img.shape == (512, 640)
    assert img.max() > 255 and img.std() > 10
    assert dropout_reason(img) is None


def test_multipage_tiff_stack_is_a_sequence(tmp_path):
    frames = scene_frames(5)
    stack = tmp_path / "rec" / "stack.tif"
    calib(stack.parent)
    tifffile.imwrite(stack, np.stack(frames), photometric="minisblack")
    res = cli("ingest", stack, tmp_path / "ws", "--resize", "native", "--stride", "2")
    assert res.exit_code == 0, res.output
    assert "nominal 30 Hz" in res.output
    w = Workspace(tmp_path / "ws")
    recs = read_frames(w)
    assert [r.source.rsplit("#", 1)[1] for r in recs] == ["page0", "page2", "page4"]
    np.testing.assert_allclose([r.timestamp for r in recs], [0, 2 / 30, 4 / 30])
    for k, r in enumerate(recs):
        np.testing.assert_array_equal(read_image(w.raw_frame(r.index)), frames[2 * k])


# --- video -----------------------------------------------------------------------------------
def write_avi(path: Path, frames: list[np.ndarray], fps: float) -> None:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H), isColor=False)
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()


def test_video_ingest_with_frames_and_stride(tmp_path):
    frames = scene_frames(12, np.uint8)
    vid = tmp_path / "rec" / "clip.avi"
    calib(vid.parent)
    write_avi(vid, frames, 20.0)
    res = cli("ingest", vid, tmp_path / "ws", "--resize", "native")
    assert res.exit_code == 0, res.output
    assert "radiometry is lost" in res.output
    recs = read_frames(Workspace(tmp_path / "ws"))
    assert len(recs) == 12
    ts = np.array([r.timestamp for r in recs])
    assert np.all(np.diff(ts) > 0)
    np.testing.assert_allclose(np.diff(ts), 0.05, atol=1e-3)  # container times at 20 fps
    raw = read_image(Workspace(tmp_path / "ws").raw_frame(5))
    assert raw.dtype == np.uint8 and raw.ndim == 2
    assert np.abs(raw.astype(float) - frames[5]).mean() < 3  # MJPEG is lossy, but close
    res = cli("ingest", vid, tmp_path / "ws2", "--resize", "native", "--frames", "2:10", "--stride", "3")
    assert res.exit_code == 0, res.output
    recs = read_frames(Workspace(tmp_path / "ws2"))
    assert [r.source.rsplit("#", 1)[1] for r in recs] == ["frame2", "frame5", "frame8"]
    np.testing.assert_allclose([r.timestamp for r in recs], [0.1, 0.25, 0.4], atol=1e-3)


def test_video_16bit_ffv1_is_lossless(tmp_path):
    frames = scene_frames(6)
    vid = tmp_path / "rec16.mkv"
    vw = cv2.VideoWriter(str(vid), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"FFV1"), 25.0, (W, H),
                         [cv2.VIDEOWRITER_PROP_DEPTH, cv2.CV_16U, cv2.VIDEOWRITER_PROP_IS_COLOR, 0])
    if not vw.isOpened():
        pytest.skip("this OpenCV build writes no 16-bit FFV1")
    for f in frames:
        vw.write(f)
    vw.release()
    seq = open_input(vid)
    got = [img for _, _, img in seq.iter_frames()]
    assert len(got) == 6 and all(g.dtype == np.uint16 for g in got)
    for g, f in zip(got, frames):
        np.testing.assert_array_equal(g, f)
    np.testing.assert_allclose(np.diff(seq.timestamps), 0.04, atol=1e-6)


def test_video_12bit_through_pyav(tmp_path):
    av = pytest.importorskip("av")
    frames = [(f // 16).astype(np.uint16) for f in scene_frames(4)]  # 12-bit counts
    vid = tmp_path / "rec12.mkv"
    with av.open(str(vid), "w") as c:
        st = c.add_stream("ffv1", rate=25)
        st.width, st.height, st.pix_fmt = W, H, "gray12le"
        for f in frames:
            fr = av.VideoFrame(W, H, "gray12le")
            plane = fr.planes[0]
            buf = np.zeros((H, plane.line_size // 2), "<u2")
            buf[:, :W] = f
            plane.update(buf.tobytes())
            for pk in st.encode(fr):
                c.mux(pk)
        for pk in st.encode():
            c.mux(pk)
    seq = open_input(vid)
    assert seq.backend == "pyav"
    for (_, _, g), f in zip(seq.iter_frames(), frames):
        np.testing.assert_array_equal(g, f)


def test_video_needing_pyav_without_it_names_the_file(tmp_path, monkeypatch):
    test_video_12bit_through_pyav(tmp_path)
    monkeypatch.setitem(__import__("sys").modules, "av", None)  # `import av` now fails
    with pytest.raises(InputError, match=r"rec12.mkv: 12-bit video .*pip install av"):
        open_input(tmp_path / "rec12.mkv")


def test_bag_frames_and_stride(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_formats_bags import STAMP0, TS2, image_msg, write_bag

    imgs = scene_frames(7)
    bag = write_bag(tmp_path / "b", "mcap",
                    {"/thermal": ("sensor_msgs/msg/Image", [image_msg(TS2, False, i, im, "mono16")
                                                            for i, im in enumerate(imgs)])})
    seq = open_input(bag, select=parse_selection("1:", 2))
    assert len(seq) == 3
    got = list(seq.iter_frames())
    np.testing.assert_allclose([t for t, _, _ in got], [STAMP0 + i + 0.25 for i in (1, 3, 5)])
    for (_, _, g), i in zip(got, (1, 3, 5)):
        np.testing.assert_array_equal(g, imgs[i])


# --- timestamps ------------------------------------------------------------------------------
def test_folder_without_times_uses_nominal_rate(tmp_path):
    seq = tmp_path / "seq"
    (seq / "thermal").mkdir(parents=True)
    for i, f in enumerate(scene_frames(4)):
        write_png(seq / "thermal" / f"{i:06d}.png", f)  # frame counters, not times
    calib(seq)
    res = cli("ingest", seq, tmp_path / "ws", "--resize", "native")
    assert res.exit_code == 0, res.output
    assert "warning:" in res.output and "nominal 30 Hz" in res.output and "--fps" in res.output
    np.testing.assert_allclose([r.timestamp for r in read_frames(Workspace(tmp_path / "ws"))],
                               np.arange(4) / 30.0)
    res = cli("ingest", seq, tmp_path / "ws10", "--resize", "native", "--fps", "10", "--frames", "1:")
    assert res.exit_code == 0, res.output
    assert "nominal" not in res.output
    np.testing.assert_allclose([r.timestamp for r in read_frames(Workspace(tmp_path / "ws10"))], [0.1, 0.2, 0.3])


# --- dead frames -----------------------------------------------------------------------------
def _folder(root: Path, frames: list[np.ndarray]) -> Path:
    (root / "thermal").mkdir(parents=True)
    for i, f in enumerate(frames):
        write_png(root / "thermal" / f"{i:06d}.png", f)
    (root / "times.txt").write_text("".join(f"{0.05 * i:.3f}\n" for i in range(len(frames))))
    calib(root)
    return root


@pytest.mark.parametrize("dead_value", [0, 1234])
def test_dead_frame_flagged_and_later_frames_unaffected(tmp_path, dead_value):
    frames = scene_frames(24)
    k = 10
    dead = np.full((H, W), dead_value, np.uint16)
    with_dead = _folder(tmp_path / "a", frames[:k] + [dead] + frames[k:])
    without = _folder(tmp_path / "b", frames)
    for src, ws in ((with_dead, "wa"), (without, "wb")):
        res = cli("ingest", src, tmp_path / ws, "--resize", "native")
        assert res.exit_code == 0, res.output
        res = cli("enhance", tmp_path / ws)
        assert res.exit_code == 0, res.output
    wa, wb = Workspace(tmp_path / "wa"), Workspace(tmp_path / "wb")
    recs = read_frames(wa)
    assert [r.index for r in recs if FLAG_DROPOUT in r.flags] == [k]
    assert recs[k].no_info and not any(r.flags for r in read_frames(wb))
    for j in range(len(frames)):
        a = read_image(wa.enhanced_frame(j if j < k else j + 1)).astype(int)
        b = read_image(wb.enhanced_frame(j)).astype(int)
        assert np.abs(a - b).max() <= 1, j
    assert read_image(wa.enhanced_frame(k)).max() == 0


def test_dropout_frames_are_not_tracked(tmp_path, monkeypatch):
    """The tracker receives a dropout frame as 'no information' (interpolated, like frozen ones)."""
    import tomgs_recon.stages.track as track_stage

    frames = scene_frames(6)
    src = _folder(tmp_path / "a", frames[:3] + [np.zeros((H, W), np.uint16)] + frames[3:])
    assert cli("ingest", src, tmp_path / "ws", "--resize", "native").exit_code == 0
    assert cli("enhance", tmp_path / "ws").exit_code == 0
    seen = {}

    class Stop(Exception):
        pass

    def fake(images, camera, ts, frozen, *a, **kw):
        seen["frozen"] = np.asarray(frozen).tolist()
        raise Stop

    monkeypatch.setattr(track_stage, "track_sequence", fake)
    with pytest.raises(Stop):
        track_stage.run(Workspace(tmp_path / "ws"))
    assert seen["frozen"] == [False, False, False, True, False, False, False]


def test_dropout_reasons():
    assert dropout_reason(np.zeros((40, 50), np.uint16)) == "all-zero"
    assert dropout_reason(np.full((40, 50), 16383, np.uint16)) == "saturated"
    assert dropout_reason(np.full((40, 50), 255, np.uint8)) == "saturated"
    dither = 700 + np.random.default_rng(1).integers(0, 2, (40, 50))
    assert dropout_reason(dither.astype(np.uint16)) == "constant"
    assert dropout_reason(scene_frames(1)[0]) is None
    assert dropout_reason(scene_frames(1, np.uint8)[0]) is None


# --- too few frames --------------------------------------------------------------------------
def test_too_few_frames_fail_at_ingest(tmp_path):
    one = _folder(tmp_path / "one", scene_frames(1))
    line = error_line(cli("ingest", one, tmp_path / "ws1"))
    assert "1 frame(s)" in line and "at least 2" in line
    assert not (tmp_path / "ws1" / "frames.json").exists()
    three = _folder(tmp_path / "three", scene_frames(3))
    line = error_line(cli("ingest", three, tmp_path / "ws2", "--frames", "1:2"))
    assert "--frames 1:2" in line and "at least 2" in line
    dead = _folder(tmp_path / "dead", [scene_frames(1)[0], np.zeros((H, W), np.uint16), np.zeros((H, W), np.uint16)])
    line = error_line(cli("ingest", dead, tmp_path / "ws3"))
    assert "only 1 usable frame(s) of 3" in line
    assert not (tmp_path / "ws3" / "frames.json").exists()
    assert "--stride" in error_line(cli("ingest", three, tmp_path / "ws4", "--stride", "0"))
    assert "--frames" in error_line(cli("ingest", three, tmp_path / "ws5", "--frames", "5:2"))
