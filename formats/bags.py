"""Thermal frames from ROS bags through ``rosbags.highlevel.AnyReader``: ROS1 ``.bag``, ROS2
sqlite3 (``.db3``) and mcap bags (a folder with ``metadata.yaml``, or the storage file itself).

Messages: ``sensor_msgs/Image`` with encodings mono16 / 16UC1 (uint16), mono8 / 8UC1 (uint8),
bgr8 / rgb8 / bgra8 / rgba8 / 8UC3 (converted to 8-bit gray), honouring ``is_bigendian`` and
``step`` row padding; ``sensor_msgs/CompressedImage`` holding PNG (8/16-bit, also the
``compressedDepth`` variant with its 12-byte header) or JPEG. Timestamps are the header stamps
(the bag's receive time where a driver leaves the stamp at 0).

Topic choice: ``--topic``; else a known thermal topic (RRXIO ``/sensor_platform/camera_thermal/img``),
else the only image topic, else the only image topic whose name contains "therm". Otherwise the
error lists the image topics with their message counts.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import cv2
import numpy as np

from tomgs_formats.images import to_gray
from tomgs_recon.errors import InputError

if TYPE_CHECKING:
    from tomgs_formats.imagefolder import FrameSelection

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
KNOWN_THERMAL_TOPICS = ("/sensor_platform/camera_thermal/img",)  # RRXIO (docs/thermal.md §4.3)
_ENC = {  # encoding -> (numpy base dtype, channels)
    "mono16": ("u2", 1), "16uc1": ("u2", 1),
    "mono8": ("u1", 1), "8uc1": ("u1", 1),
    "bgr8": ("u1", 3), "rgb8": ("u1", 3), "8uc3": ("u1", 3),
    "bgra8": ("u1", 4), "rgba8": ("u1", 4), "8uc4": ("u1", 4),
}
BAG_SUFFIXES = (".bag", ".db3", ".mcap")


def find_bag(path: str | Path) -> Path | None:
    """The bag that ``path`` names or contains (a .bag file, a ROS2 folder, a folder with one bag)."""
    p = Path(path)
    if p.is_file():
        if p.suffix in (".db3", ".mcap") and (p.parent / "metadata.yaml").is_file():
            return p.parent
        return p if p.suffix in BAG_SUFFIXES else None
    if not p.is_dir():
        return None
    if (p / "metadata.yaml").is_file():
        return p
    bags = sorted(p.glob("*.bag"))
    if len(bags) == 1:
        return bags[0]
    if len(bags) > 1:
        raise InputError(f"{p}: several bags ({', '.join(b.name for b in bags)}); pass one as INPUT")
    return None


def _typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_HUMBLE)


def decode_image_msg(msg, where: str) -> np.ndarray:
    """(H, W) uint16/uint8 from a deserialised ``sensor_msgs/Image``."""
    enc = str(msg.encoding).strip().lower()
    if enc not in _ENC:
        raise InputError(f"{where}: unsupported image encoding {msg.encoding!r} "
                         f"(mono16, 16UC1, mono8, 8UC1, bgr8, rgb8 are read)")
    base, ch = _ENC[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    bpp = int(base[1]) * ch
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(),
                         dtype=np.uint8)
    if step < w * bpp or data.size < h * step:
        raise InputError(f"{where}: image data of {data.size} bytes does not fit {w}x{h} {msg.encoding} "
                         f"with step {step}")
    rows = data[: h * step].reshape(h, step)[:, : w * bpp]
    order = ">" if int(msg.is_bigendian) else "<"
    img = np.ascontiguousarray(rows).view(f"{order}{base}").reshape(h, w, ch) if ch > 1 else \
        np.ascontiguousarray(rows).view(f"{order}{base}").reshape(h, w)
    img = img.astype(np.dtype(base).newbyteorder("="), copy=False)
    if ch == 1:
        return np.ascontiguousarray(img)
    code = {("rgb8", 3): cv2.COLOR_RGB2GRAY, ("rgba8", 4): cv2.COLOR_RGBA2GRAY,
            ("bgra8", 4): cv2.COLOR_BGRA2GRAY, ("8uc4", 4): cv2.COLOR_BGRA2GRAY}.get((enc, ch), cv2.COLOR_BGR2GRAY)
    return cv2.cvtColor(np.ascontiguousarray(img), code)


def decode_compressed_msg(msg, where: str) -> np.ndarray:
    """(H, W) uint16/uint8 from a ``sensor_msgs/CompressedImage`` (PNG, JPEG, compressedDepth)."""
    buf = np.asarray(msg.data, dtype=np.uint8).reshape(-1)
    head = buf[:64].tobytes()
    k = head.find(b"\x89PNG")
    if k > 0:  # compressedDepth: config header before the PNG stream
        buf = buf[k:]
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{where}: undecodable CompressedImage (format {msg.format!r})")
    return to_gray(img, where)


def _stamp_ns(msg, t_ns: int) -> int:
    """Header stamp in integer nanoseconds (the bag's receive time when the stamp is 0)."""
    st = getattr(getattr(msg, "header", None), "stamp", None)
    if st is not None:
        sec = int(getattr(st, "sec", getattr(st, "secs", 0)))
        nsec = int(getattr(st, "nanosec", getattr(st, "nsecs", 0)))
        if sec or nsec:
            return sec * 1_000_000_000 + nsec
    return int(t_ns)


def list_image_topics(reader) -> dict[str, tuple[str, int]]:
    """topic -> (msgtype, message count) for image topics of an open AnyReader."""
    out: dict[str, tuple[str, int]] = {}
    for c in reader.connections:
        if c.msgtype in IMAGE_TYPES:
            typ, n = out.get(c.topic, (c.msgtype, 0))
            out[c.topic] = (typ, n + int(c.msgcount))
    return out


def _topic_list(topics: dict[str, tuple[str, int]]) -> str:
    return ", ".join(f"{t} ({n} msgs)" for t, (_, n) in sorted(topics.items())) or "none"


def choose_topic(topics: dict[str, tuple[str, int]], topic: str | None, where: str) -> str:
    if topic is not None:
        if topic not in topics:
            raise InputError(f"{where}: unknown image topic {topic!r}; image topics: {_topic_list(topics)}")
        return topic
    if not topics:
        raise InputError(f"{where}: no sensor_msgs/Image or CompressedImage topics in bag")
    for t in KNOWN_THERMAL_TOPICS:
        if t in topics:
            return t
    if len(topics) == 1:
        return next(iter(topics))
    thermal = [t for t in topics if "therm" in t.lower()]
    if len(thermal) == 1:
        return thermal[0]
    raise InputError(f"{where}: ambiguous image topic, pass --topic; image topics: {_topic_list(topics)}")


@dataclass
class BagSequence:
    path: Path
    topic: str
    msgtype: str
    count: int
    notes: list[str] = field(default_factory=list)
    kind: str = "bag"
    timestamps: np.ndarray | None = None
    selected: range | None = None
    """message indices kept by --frames/--stride (None: all)"""

    @property
    def where(self) -> str:
        return f"{self.path} {self.topic}"

    def __len__(self) -> int:
        return self.count if self.selected is None else len(self.selected)

    def iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]:
        try:
            yield from self._iter_frames()
        except InputError:
            raise
        except Exception as e:  # rosbags' own errors for a corrupt chunk or index mid-bag
            first = str(e).splitlines()[0] if str(e) else ""
            raise InputError(f"{self.path}: unreadable bag ({type(e).__name__}: {first})") from e

    def _iter_frames(self) -> Iterator[tuple[float, str, np.ndarray]]:
        from rosbags.highlevel import AnyReader

        with AnyReader([self.path], default_typestore=_typestore()) as r:
            conns = [c for c in r.connections if c.topic == self.topic]
            sel = self.selected
            for i, (c, t_ns, raw) in enumerate(r.messages(connections=conns)):
                if sel is not None:
                    if not sel or i > sel[-1]:
                        return
                    if i < sel.start or (i - sel.start) % sel.step:
                        continue  # not deserialised
                where = f"{self.path} {self.topic} message {i}"
                try:
                    msg = r.deserialize(raw, c.msgtype)
                except Exception as e:  # truncated / corrupt payload
                    raise InputError(f"{where}: cannot deserialise ({type(e).__name__})") from e
                if c.msgtype.endswith("CompressedImage"):
                    img = decode_compressed_msg(msg, where)
                else:
                    img = decode_image_msg(msg, where)
                ns = _stamp_ns(msg, t_ns)
                yield ns * 1e-9, f"{self.topic}@{ns}", img


def open_bag(path: str | Path, topic: str | None = None, select: FrameSelection | None = None) -> BagSequence:
    """Open a bag and pick the thermal image topic (see module docstring)."""
    from rosbags.highlevel import AnyReader

    path = Path(path)
    try:
        with AnyReader([path], default_typestore=_typestore()) as r:
            topics = list_image_topics(r)
    except InputError:
        raise
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        raise InputError(f"{path}: unreadable bag ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    t = choose_topic(topics, topic, str(path))
    typ, n = topics[t]
    if n == 0:
        raise InputError(f"{path}: image topic {t} has no messages")
    selected = None if select is None or select.is_all else select.indices(n)
    return BagSequence(path, t, typ, n, selected=selected)
