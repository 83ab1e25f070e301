"""Bags written with rosbags inside the tests (ROS1, ROS2 sqlite3, ROS2 mcap), read back with stamps."""
from pathlib import Path

import cv2
import numpy as np
import pytest
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from tomgs_formats.bags import find_bag, open_bag
from tomgs_formats.imagefolder import open_input
from tomgs_recon.errors import InputError

TS1 = get_typestore(Stores.ROS1_NOETIC)
TS2 = get_typestore(Stores.ROS2_HUMBLE)
RRXIO = "/sensor_platform/camera_thermal/img"
H, W = 12, 10
STAMP0 = 1614072170


def frames16(n=3, seed=0):
    return [np.random.default_rng(seed + i).integers(0, 65535, (H, W)).astype(np.uint16) for i in range(n)]


def _header(ts, ros1, i, sec, nsec):
    kw = dict(stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id="thermal")
    if ros1:
        kw["seq"] = i
    return ts.types["std_msgs/msg/Header"](**kw)


def image_msg(ts, ros1, i, img, encoding, bigendian=False, pad=0):
    """sensor_msgs/Image with the payload laid out as a driver would (byte order, row padding)."""
    if img.ndim == 2 and img.dtype == np.uint16:
        rows = img.astype(">u2" if bigendian else "<u2").view(np.uint8).reshape(img.shape[0], -1)
    else:
        rows = img.reshape(img.shape[0], -1).view(np.uint8)
    step = rows.shape[1] + pad
    buf = np.zeros((img.shape[0], step), np.uint8)
    buf[:, : rows.shape[1]] = rows
    return ts.types["sensor_msgs/msg/Image"](
        header=_header(ts, ros1, i, STAMP0 + i, 250_000_000), height=img.shape[0], width=img.shape[1],
        encoding=encoding, is_bigendian=int(bigendian), step=step, data=buf.reshape(-1))


def compressed_msg(ts, ros1, i, img, ext=".png", fmt="mono16; png compressed"):
    ok, enc = cv2.imencode(ext, img)
    assert ok
    return ts.types["sensor_msgs/msg/CompressedImage"](
        header=_header(ts, ros1, i, STAMP0 + i, 250_000_000), format=fmt, data=enc.reshape(-1))


def write_bag(path: Path, kind: str, topics: dict):
    """``topics``: name -> (msgtype, [messages]). kind: ros1 | sqlite3 | mcap."""
    if kind == "ros1":
        ts = TS1
        with Writer1(path) as w:
            for topic, (typ, msgs) in topics.items():
                c = w.add_connection(topic, typ, typestore=ts)
                for i, m in enumerate(msgs):  # receive time 0.1 s after the stamp
                    w.write(c, (STAMP0 + i) * 10**9 + 350_000_000, ts.serialize_ros1(m, typ))
    else:
        ts = TS2
        plug = StoragePlugin.SQLITE3 if kind == "sqlite3" else StoragePlugin.MCAP
        with Writer2(path, version=9, storage_plugin=plug) as w:
            for topic, (typ, msgs) in topics.items():
                c = w.add_connection(topic, typ, typestore=ts)
                for i, m in enumerate(msgs):
                    w.write(c, (STAMP0 + i) * 10**9 + 350_000_000, ts.serialize_cdr(m, typ))
    return path


def _bag_path(tmp_path, kind):
    return tmp_path / ("t.bag" if kind == "ros1" else f"t_{kind}")


def _read(bag, topic=None):
    seq = open_bag(bag, topic)
    out = list(seq.iter_frames())
    return seq, [o[0] for o in out], [o[1] for o in out], [o[2] for o in out]


KINDS = ["ros1", "sqlite3", "mcap"]


@pytest.mark.parametrize("kind", KINDS)
def test_mono16_padded_and_bigendian(tmp_path, kind):
    ts, ros1 = (TS1, True) if kind == "ros1" else (TS2, False)
    imgs = frames16()
    msgs = [image_msg(ts, ros1, i, im, "mono16", bigendian=(i == 1), pad=6 if i == 2 else 0)
            for i, im in enumerate(imgs)]
    bag = write_bag(_bag_path(tmp_path, kind), kind, {RRXIO: ("sensor_msgs/msg/Image", msgs)})
    seq, t, src, got = _read(bag)
    assert seq.topic == RRXIO and len(seq) == 3
    np.testing.assert_allclose(t, [STAMP0 + i + 0.25 for i in range(3)], atol=1e-6)  # header stamps
    assert src[0] == f"{RRXIO}@{STAMP0 * 10**9 + 250_000_000}"
    for a, b in zip(got, imgs):
        assert a.dtype == np.uint16
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("kind", KINDS)
def test_8bit_color_and_compressed(tmp_path, kind):
    ts, ros1 = (TS1, True) if kind == "ros1" else (TS2, False)
    rng = np.random.default_rng(5)
    g8 = [rng.integers(0, 255, (H, W)).astype(np.uint8) for _ in range(2)]
    bgr = [rng.integers(0, 255, (H, W, 3)).astype(np.uint8) for _ in range(2)]
    imgs = frames16(2, 9)
    topics = {
        "/mono8": ("sensor_msgs/msg/Image", [image_msg(ts, ros1, i, im, "mono8", pad=2) for i, im in enumerate(g8)]),
        "/bgr8": ("sensor_msgs/msg/Image", [image_msg(ts, ros1, i, im, "bgr8", pad=3) for i, im in enumerate(bgr)]),
        "/png16": ("sensor_msgs/msg/CompressedImage", [compressed_msg(ts, ros1, i, im) for i, im in enumerate(imgs)]),
        "/u16c1": ("sensor_msgs/msg/Image", [image_msg(ts, ros1, i, im, "16UC1") for i, im in enumerate(imgs)]),
    }
    bag = write_bag(_bag_path(tmp_path, kind), kind, topics)
    _, t, _, got = _read(bag, "/mono8")
    assert [g.dtype for g in got] == [np.uint8, np.uint8]
    np.testing.assert_array_equal(got[1], g8[1])
    np.testing.assert_allclose(t, [STAMP0 + 0.25, STAMP0 + 1.25], atol=1e-6)
    _, _, _, got = _read(bag, "/bgr8")
    np.testing.assert_array_equal(got[0], cv2.cvtColor(bgr[0], cv2.COLOR_BGR2GRAY))
    _, t, _, got = _read(bag, "/png16")
    assert got[0].dtype == np.uint16
    np.testing.assert_array_equal(got[1], imgs[1])
    np.testing.assert_allclose(t, [STAMP0 + 0.25, STAMP0 + 1.25], atol=1e-6)
    _, _, _, got = _read(bag, "/u16c1")
    np.testing.assert_array_equal(got[0], imgs[0])


def test_rgb8_jpeg_and_stamp_fallback(tmp_path):
    rng = np.random.default_rng(1)
    rgb = rng.integers(0, 255, (H, W, 3)).astype(np.uint8)
    flat = np.full((H, W), 77, np.uint8)
    m_rgb = image_msg(TS2, False, 0, rgb, "rgb8")
    m_jpg = compressed_msg(TS2, False, 0, flat, ".jpg", "jpeg")
    m_zero = image_msg(TS2, False, 0, flat, "mono8")
    m_zero.header.stamp.sec, m_zero.header.stamp.nanosec = 0, 0
    bag = write_bag(tmp_path / "b", "sqlite3", {"/rgb": ("sensor_msgs/msg/Image", [m_rgb]),
                                                 "/jpg": ("sensor_msgs/msg/CompressedImage", [m_jpg]),
                                                 "/zero": ("sensor_msgs/msg/Image", [m_zero])})
    np.testing.assert_array_equal(_read(bag, "/rgb")[3][0], cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    got = _read(bag, "/jpg")[3][0]
    assert got.dtype == np.uint8 and np.abs(got.astype(int) - 77).max() <= 2
    _, t, _, _ = _read(bag, "/zero")  # stamp 0: the bag's receive time is used
    np.testing.assert_allclose(t, [STAMP0 + 0.35], atol=1e-6)


def test_topic_selection_and_errors(tmp_path):
    imgs = frames16(2)
    one = lambda: [image_msg(TS2, False, i, im, "mono16") for i, im in enumerate(imgs)]  # noqa: E731
    bag = write_bag(tmp_path / "two", "mcap", {"/cam_a/image": ("sensor_msgs/msg/Image", one()),
                                                "/cam_b/image": ("sensor_msgs/msg/Image", one()[:1])})
    with pytest.raises(InputError) as e:
        open_bag(bag)
    msg = str(e.value)
    assert "ambiguous image topic" in msg and "/cam_a/image (2 msgs)" in msg and "/cam_b/image (1 msgs)" in msg
    assert "\n" not in msg
    with pytest.raises(InputError, match=r"unknown image topic '/nope'.*/cam_a/image \(2 msgs\)"):
        open_bag(bag, "/nope")
    assert open_bag(bag, "/cam_b/image").count == 1
    # single image topic needs no --topic; a "thermal" topic wins among several
    bag2 = write_bag(tmp_path / "th.bag", "ros1", {
        "/rgb/image": ("sensor_msgs/msg/Image", [image_msg(TS1, True, 0, imgs[0], "mono16")]),
        "/thermal/image_raw": ("sensor_msgs/msg/Image", [image_msg(TS1, True, 0, imgs[0], "mono16")])})
    assert open_bag(bag2).topic == "/thermal/image_raw"
    # a bad encoding names the topic
    bad = image_msg(TS2, False, 0, imgs[0], "yuv422")
    bag3 = write_bag(tmp_path / "enc", "sqlite3", {"/x": ("sensor_msgs/msg/Image", [bad])})
    with pytest.raises(InputError, match=r"/x message 0: unsupported image encoding 'yuv422'"):
        list(open_bag(bag3).iter_frames())


def test_find_bag_and_dispatch(tmp_path):
    imgs = frames16(2)
    msgs = [image_msg(TS2, False, i, im, "mono16") for i, im in enumerate(imgs)]
    bag = write_bag(tmp_path / "r2", "sqlite3", {RRXIO: ("sensor_msgs/msg/Image", msgs)})
    assert find_bag(bag) == bag
    assert find_bag(next(bag.glob("*.db3"))) == bag
    seq = open_input(bag)
    assert seq.kind == "bag" and len(seq) == 2
    ros1 = tmp_path / "seq"
    ros1.mkdir()
    write_bag(ros1 / "mocap_easy.bag", "ros1",
              {RRXIO: ("sensor_msgs/msg/Image", [image_msg(TS1, True, 0, imgs[0], "mono16")])})
    assert find_bag(ros1) == ros1 / "mocap_easy.bag"
    assert open_input(ros1).topic == RRXIO
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(InputError, match="junk.bag: unreadable bag"):
        open_bag(tmp_path / "junk.bag")
