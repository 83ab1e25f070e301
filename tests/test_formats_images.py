"""Frames and image folders: content-detected formats, the real Fieldscale frames, timestamps."""
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from tomgs_formats.depthmaps import colorize, read_depth, write_depth
from tomgs_formats.imagefolder import find_image_folder, open_image_folder, parse_time_lines, times_from_names
from tomgs_formats.images import read_image, sniff_format, write_png
from tomgs_recon.errors import InputError

REAL = Path(__file__).parent / "data" / "fieldscale_real"  # MIT frames, LICENSE beside them


def test_real_fieldscale_frames_are_16bit_pngs_named_tiff():
    files = sorted(REAL.glob("*.tiff"))
    assert len(files) == 5
    for f in files:
        assert sniff_format(f) == "png"
        img = read_image(f)
        assert img.dtype == np.uint16 and img.shape == (512, 640)
        # 14-bit raw counts: docs/thermal.md §5 gives values ~3..5656 for this clip
        assert 0 < img.min() < 200 and 3000 < img.max() <= 5656
        assert img.max() > 255  # really 16-bit, not an 8-bit image in a 16-bit container
    seq = open_image_folder(REAL, fps=30.0)
    assert len(seq) == 5 and seq.time_source == "--fps 30"
    t, src, img = next(seq.iter_frames())
    assert t == 0.0 and src.endswith("0040.tiff") and img.dtype == np.uint16


def test_png_tiff_jpeg_by_content(tmp_path):
    a16 = (np.arange(20 * 30, dtype=np.uint16).reshape(20, 30) * 97) % 16384
    write_png(tmp_path / "x.png", a16)
    np.testing.assert_array_equal(read_image(tmp_path / "x.png"), a16)
    tifffile.imwrite(tmp_path / "t.png", a16)  # a TIFF named .png
    assert sniff_format(tmp_path / "t.png") == "tiff"
    np.testing.assert_array_equal(read_image(tmp_path / "t.png"), a16)
    a8 = (a16 % 256).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "e.png"), a8)
    (tmp_path / "e.png").rename(tmp_path / "e.tif")
    got = read_image(tmp_path / "e.tif")
    assert got.dtype == np.uint8
    np.testing.assert_array_equal(got, a8)
    ok, jpg = cv2.imencode(".jpg", a8)
    (tmp_path / "j.bin").write_bytes(jpg.tobytes())
    assert read_image(tmp_path / "j.bin").dtype == np.uint8


def test_corrupt_and_truncated(tmp_path):
    a16 = np.random.default_rng(0).integers(0, 60000, (32, 32)).astype(np.uint16)
    write_png(tmp_path / "ok.png", a16)
    raw = (tmp_path / "ok.png").read_bytes()
    (tmp_path / "trunc.png").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="trunc.png"):
        read_image(tmp_path / "trunc.png")
    tifffile.imwrite(tmp_path / "ok.tif", a16, compression="zlib")
    raw = (tmp_path / "ok.tif").read_bytes()
    (tmp_path / "trunc.tiff").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(InputError, match="trunc.tiff: corrupt or truncated TIFF"):
        read_image(tmp_path / "trunc.tiff")
    (tmp_path / "empty.png").write_bytes(b"")
    with pytest.raises(InputError, match="empty.png: empty file"):
        read_image(tmp_path / "empty.png")
    (tmp_path / "text.png").write_text("hello")
    with pytest.raises(InputError, match="not a PNG"):
        read_image(tmp_path / "text.png")


def test_depth_round_trip(tmp_path):
    d = np.random.default_rng(1).uniform(0.5, 5, (16, 20)).astype(np.float32)
    d[0, 0] = 0
    write_depth(tmp_path / "000001.npy", d)
    np.testing.assert_array_equal(read_depth(tmp_path / "000001.npy"), d)
    prev = cv2.imread(str(tmp_path / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert prev.shape == (16, 20, 3) and prev.dtype == np.uint8 and (prev[0, 0] == 0).all()
    assert colorize(np.zeros((3, 3))).sum() == 0


def _write_frames(folder: Path, n=4, names=None, shape=(8, 10)):
    folder.mkdir(parents=True, exist_ok=True)
    names = names or [f"{i:06d}.png" for i in range(n)]
    for i, name in enumerate(names):
        write_png(folder / name, np.full(shape, 1000 + i, np.uint16))
    return names


def test_times_txt_seconds_and_sequence_layout(tmp_path):
    _write_frames(tmp_path / "seq" / "thermal")
    (tmp_path / "seq" / "times.txt").write_text("10.0\n10.05\n10.1\n10.15\n")
    assert find_image_folder(tmp_path / "seq") == tmp_path / "seq" / "thermal"
    seq = open_image_folder(tmp_path / "seq")
    np.testing.assert_allclose(seq.timestamps, [10.0, 10.05, 10.1, 10.15])
    vals = [int(img[0, 0]) for _, _, img in seq.iter_frames()]
    assert vals == [1000, 1001, 1002, 1003]


def test_vivid_layout_datetime_lines(tmp_path):
    root = tmp_path / "indoor_robust_global"
    _write_frames(root / "Thermal" / "data", names=[f"{i:06d}.png" for i in range(1, 4)])
    (root / "Thermal" / "timestamps.txt").write_text(
        "2019-11-04 17:31:04.500000\n2019-11-04 17:31:04.550000\n2019-11-04 17:31:04.600000\n")
    seq = open_image_folder(root)
    assert seq.path == root / "Thermal" / "data"
    np.testing.assert_allclose(np.diff(seq.timestamps), [0.05, 0.05], atol=1e-6)


def test_numeric_names_seconds_and_ns():
    mk = lambda names: [Path(n) for n in names]  # noqa: E731
    assert times_from_names(mk(["000001.png", "000002.png"])) is None  # frame counters
    np.testing.assert_allclose(times_from_names(mk(["1614072170.10.png", "1614072170.15.png"])),
                               [1614072170.10, 1614072170.15])
    ns = times_from_names(mk(["1614072170100000000.png", "1614072170150000000.png"]))
    np.testing.assert_allclose(np.diff(ns), [0.05], atol=1e-6)
    assert abs(ns[0] - 1614072170.1) < 1e-3
    assert times_from_names(mk(["a.png"])) is None


def test_ns_times_file_and_name_pairs(tmp_path):
    p = tmp_path / "times.txt"
    p.write_text("1614072170000000000\n1614072170050000000\n")
    t, names = parse_time_lines(p)
    assert names is None and abs(t[1] - t[0] - 0.05) < 1e-6
    p.write_text("0.1 Thermal/data/b.png\n0.0 Thermal/data/a.png\n")
    t, names = parse_time_lines(p)
    assert names == ["b.png", "a.png"] and t == [0.1, 0.0]


def test_folder_name_timestamps_and_fps(tmp_path):
    _write_frames(tmp_path / "a", names=["1.000.png", "1.050.png", "1.100.png"])
    seq = open_image_folder(tmp_path / "a")
    np.testing.assert_allclose(seq.timestamps, [1.0, 1.05, 1.1])
    _write_frames(tmp_path / "n", names=["1.5.png", "1.05.png", "1.25.png", "2.png"])  # by value, not text
    np.testing.assert_allclose(open_image_folder(tmp_path / "n").timestamps, [1.05, 1.25, 1.5, 2.0])
    _write_frames(tmp_path / "b", 3)
    seq = open_image_folder(tmp_path / "b")  # no times at all: the nominal rate, with a note
    assert seq.time_source == "nominal 30 Hz" and "no timestamps" in seq.notes[0]
    np.testing.assert_allclose(seq.timestamps, [0, 1 / 30, 2 / 30])
    seq = open_image_folder(tmp_path / "b", fps=20)
    np.testing.assert_allclose(seq.timestamps, [0, 0.05, 0.1])


def test_folder_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no image frames"):
        open_image_folder(tmp_path / "empty")
    _write_frames(tmp_path / "c", 3)
    (tmp_path / "c" / "times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(InputError, match="2 timestamps for 3 frames"):
        open_image_folder(tmp_path / "c")
    (tmp_path / "c" / "times.txt").write_text("0.0\n0.1\n0.1\n")
    with pytest.raises(InputError, match="duplicate timestamp 0.1 at frame 2"):
        open_image_folder(tmp_path / "c")
    (tmp_path / "c" / "times.txt").write_text("0.0\n0.2\n0.1\n")
    with pytest.raises(InputError, match="non-monotonic timestamp 0.1 at frame 2"):
        open_image_folder(tmp_path / "c")
