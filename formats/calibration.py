"""Camera calibration files and undistortion to a pinhole camera.

Readable layouts (detected from the keys):

* **plain YAML** (what ``tomgs simulate`` writes)::

      fx: 400.0
      fy: 400.0
      cx: 319.5
      cy: 255.5
      width: 640
      height: 512
      distortion_model: radtan      # none | radtan (k1 k2 p1 p2 [k3]) | equidistant (k1 k2 k3 k4)
      k1: 0.0
      k2: 0.0
      p1: 0.0
      p2: 0.0

  (a ``distortion: [..]`` list may replace the k*/p* keys).
* **Kalibr camchain** (``cam0: {intrinsics: [fu, fv, pu, pv], resolution: [w, h],
  distortion_model: radtan|equidistant, distortion_coeffs: [...]}``); the first camera, or the
  one whose ``rostopic`` contains "therm" if several.
* **ROS camera_info YAML** (``image_width``, ``image_height``, ``camera_matrix.data``,
  ``distortion_model: plumb_bob|rational_polynomial|equidistant``, ``distortion_coefficients.data``).
* **VIVID** ``calib_ther_to_rgb.yaml`` (``K_Thermal: v1 .. v9`` KITTI-style lines, docs/thermal.md
  §4.1): pinhole without distortion; it states no image size, so the frames' size is used.
* **OpenCV FileStorage YAML** (``%YAML:1.0`` or ``!!opencv-matrix`` nodes, ``camera_matrix``/``K``, ``distortion_coefficients``/
  ``D``, ``image_width``/``image_height``).

Intrinsics are taken in the OpenCV pixel-centre convention (ROS, Kalibr and OpenCV all use it).

Undistortion (:func:`build_undistorter`): radtan through ``cv2.initUndistortRectifyMap`` with the
new matrix from ``cv2.getOptimalNewCameraMatrix(alpha=0)`` (made isotropic again, see
:func:`_same_aspect`); equidistant through ``cv2.fisheye``
with ``estimateNewCameraMatrixForUndistortRectify(balance=0)``. Both keep the input size and choose
the pinhole camera whose every pixel sees valid data (no black borders entering photometric
costs), at the price of slightly cropping the corners. Zero distortion is an exact identity.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np

from tomgs_formats.workspace import write_text_atomic
from tomgs_recon.errors import InputError
from tomgs_recon.geometry.camera import Intrinsics, PinholeCamera

DISTORTION_MODELS = ("none", "radtan", "equidistant")
_ALIASES = {
    "": "none", "none": "none", "pinhole": "none",
    "radtan": "radtan", "plumb_bob": "radtan", "rational_polynomial": "radtan", "brown": "radtan",
    "opencv": "radtan",
    "equidistant": "equidistant", "fisheye": "equidistant", "kannala_brandt": "equidistant",
}
# names tried first when looking for a calibration inside an input folder
CALIB_NAMES = ("calib.yaml", "calibration.yaml", "camera_info.yaml", "calib_thermal_camera.yaml",
               "camera.yaml", "camchain.yaml", "calib.yml", "camera_info.yml",
               "calibration/calib_ther_to_rgb.yaml")
_NOT_CALIB = ("metadata.yaml",)  # rosbag2 metadata sits beside the bag


@dataclass(frozen=True)
class Calibration(Intrinsics):
    """Intrinsics as the calibration file states them, with the lens distortion (``.pinhole``: the
    same numbers without it; :func:`build_undistorter` gives the camera after undistortion)."""

    distortion_model: str = "none"
    """none | radtan | equidistant (aliases normalised by the readers)"""
    distortion: list[float] = field(default_factory=list)
    """radtan k1 k2 p1 p2 [k3..]; equidistant k1..k4"""
    source: str = ""
    """the file (and layout) it was read from"""

    @property
    def D(self) -> np.ndarray:
        if self.distortion_model == "equidistant":
            d = list(self.distortion) + [0.0] * (4 - len(self.distortion))
            return np.array(d[:4], dtype=np.float64)
        d = list(self.distortion) + [0.0] * max(0, 4 - len(self.distortion))
        return np.array(d, dtype=np.float64)

    @property
    def is_distorted(self) -> bool:
        return self.distortion_model != "none" and bool(np.any(np.abs(self.D) > 0))

    @property
    def has_size(self) -> bool:
        """False for calibrations without an image size (VIVID's K_Thermal): the frames give it."""
        return self.width > 0 and self.height > 0

    def with_size(self, width: int, height: int) -> "Calibration":
        return replace(self, width=int(width), height=int(height))

    @property
    def pinhole(self) -> PinholeCamera:
        return PinholeCamera(self.fx, self.fy, self.cx, self.cy, self.width, self.height)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["distortion"] = [float(v) for v in self.distortion]
        return d


def _num(d: dict, key: str, where: str) -> float:
    try:
        return float(d[key])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{where}: calibration value {key!r} missing or not a number") from None


def _model(name, where: str) -> str:
    m = _ALIASES.get(str(name or "").strip().lower())
    if m is None:
        raise InputError(f"{where}: unsupported distortion_model {name!r} "
                         f"(expected radtan/plumb_bob or equidistant/fisheye)")
    return m


MAX_FOCAL_PX = 1e6        # beyond any real lens/sensor pairing (a 1e6 px focal is a 0.01 deg field of view)
MAX_DISTORTION = 1e3      # |coefficient| above this is a unit or layout error, not a lens
MAX_IMAGE_SIDE = 1 << 16  # pixels per side


def _check(c: Calibration, where: str) -> Calibration:
    """Every value finite and in range, named in the error (NaN would poison every later stage)."""
    for key in ("fx", "fy", "cx", "cy"):
        v = getattr(c, key)
        if not np.isfinite(v):
            raise InputError(f"{where}: calibration value {key} = {v!r} is not finite")
    for key in ("fx", "fy"):
        v = getattr(c, key)
        if not 0 < v <= MAX_FOCAL_PX:
            raise InputError(f"{where}: calibration value {key} = {v!r} out of range (0, {MAX_FOCAL_PX:g}] px")
    if not (0 <= c.width <= MAX_IMAGE_SIDE and 0 <= c.height <= MAX_IMAGE_SIDE):
        raise InputError(f"{where}: calibration image size {c.width}x{c.height} out of range")
    if c.width > 0 and c.height > 0:
        for key, n in (("cx", c.width), ("cy", c.height)):
            v = getattr(c, key)
            if not -0.5 * n <= v <= 1.5 * n:
                raise InputError(f"{where}: calibration value {key} = {v!r} lies far outside the "
                                 f"{c.width}x{c.height} image")
    names = {"equidistant": ["k1", "k2", "k3", "k4"]}.get(c.distortion_model, ["k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"])
    for j, v in enumerate(c.distortion):
        name = names[j] if j < len(names) else f"distortion[{j}]"
        if not np.isfinite(v) or abs(v) > MAX_DISTORTION:
            raise InputError(f"{where}: distortion coefficient {name} = {v!r} is not finite or out of range")
    size_ok = (c.width > 0 and c.height > 0) or (c.width == 0 and c.height == 0)  # 0x0: from the frames
    if not (c.fx > 0 and c.fy > 0 and size_ok):
        raise InputError(f"{where}: invalid calibration (fx={c.fx}, fy={c.fy}, size {c.width}x{c.height})")
    if c.distortion_model == "equidistant" and len(c.distortion) not in (0, 4):
        raise InputError(f"{where}: equidistant distortion needs 4 coefficients k1..k4, got {len(c.distortion)}")
    if c.distortion_model == "radtan" and len(c.distortion) not in (0, 4, 5, 8):
        raise InputError(f"{where}: radtan distortion needs k1 k2 p1 p2 [k3], got {len(c.distortion)} values")
    return c


def _floats(v) -> list[float]:
    """Floats from a list or a whitespace-separated string (KITTI-style ``key: v1 v2 ...``)."""
    if isinstance(v, str):
        try:
            return [float(x) for x in v.replace(",", " ").split()]
        except ValueError:
            return []
    return [float(x) for x in (v or [])]


def _data(v):
    """ROS/OpenCV matrices come as {rows, cols, data: [...]} or a bare list."""
    if isinstance(v, dict):
        v = v.get("data", [])
    return [float(x) for x in (v or [])]


def parse_calibration(d: dict, where: str) -> Calibration:
    """A :class:`Calibration` from an already-parsed YAML mapping (layout detected from keys)."""
    try:
        return _parse(d, where)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise InputError(f"{where}: malformed calibration ({type(e).__name__}: {e})") from e


def _parse(d: dict, where: str) -> Calibration:
    if not isinstance(d, dict):
        raise InputError(f"{where}: not a calibration file (YAML mapping expected)")
    # Kalibr camchain: cam0, cam1, ...
    cams = {k: v for k, v in d.items() if str(k).startswith("cam") and isinstance(v, dict) and "intrinsics" in v}
    if cams:
        keys = sorted(cams)
        thermal = [k for k in keys if "therm" in str(cams[k].get("rostopic", "")).lower()]
        c = cams[(thermal or keys)[0]]
        model = str(c.get("camera_model", "pinhole")).lower()
        if model not in ("pinhole",):
            raise InputError(f"{where}: Kalibr camera_model {model!r} unsupported (pinhole expected)")
        fx, fy, cx, cy = (float(v) for v in c["intrinsics"][:4])
        w, h = (int(v) for v in c["resolution"][:2])
        cal = Calibration(fx, fy, cx, cy, w, h, _model(c.get("distortion_model", "none"), where),
                          [float(v) for v in c.get("distortion_coeffs", [])], where)
        return _check(cal, where)
    # VIVID calib_ther_to_rgb.yaml: "K_Thermal: v1 .. v9" lines, no image size (taken from the frames)
    if "K_Thermal" in d:
        Kd = _floats(d["K_Thermal"])
        if len(Kd) != 9:
            raise InputError(f"{where}: K_Thermal must have 9 values, got {len(Kd)}")
        cal = Calibration(Kd[0], Kd[4], Kd[2], Kd[5], 0, 0, "none", [], where)
        return _check(cal, where)
    # ROS camera_info / OpenCV
    if "camera_matrix" in d or "K" in d:
        Kd = _data(d.get("camera_matrix", d.get("K")))
        if len(Kd) != 9:
            raise InputError(f"{where}: camera_matrix must have 9 values, got {len(Kd)}")
        w = d.get("image_width", d.get("width"))
        h = d.get("image_height", d.get("height"))
        if w is None or h is None:
            raise InputError(f"{where}: calibration lacks image_width/image_height")
        dist = _data(d.get("distortion_coefficients", d.get("D", [])))
        model = d.get("distortion_model", "radtan" if any(dist) else "none")
        cal = Calibration(Kd[0], Kd[4], Kd[2], Kd[5], int(w), int(h), _model(model, where), dist, where)
        return _check(cal, where)
    # plain
    if "fx" in d:
        model = _model(d.get("distortion_model", "none"), where)
        if "distortion" in d or "distortion_coeffs" in d:
            dist = [float(v) for v in (d.get("distortion") or d.get("distortion_coeffs") or [])]
        elif model == "equidistant":
            dist = [float(d.get(k, 0.0)) for k in ("k1", "k2", "k3", "k4")]
        elif model == "radtan":
            dist = [float(d.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2")]
            if "k3" in d:
                dist.append(float(d["k3"]))
        else:
            dist = []
        w = d.get("width", d.get("image_width"))
        h = d.get("height", d.get("image_height"))
        if w is None or h is None:
            raise InputError(f"{where}: calibration lacks width/height")
        cal = Calibration(_num(d, "fx", where), _num(d, "fy", where), _num(d, "cx", where),
                          _num(d, "cy", where), int(w), int(h), model, dist, where)
        return _check(cal, where)
    raise InputError(f"{where}: not a recognised calibration (expected fx/fy/cx/cy, a Kalibr camchain "
                     f"or a ROS camera_info)")


def _read_opencv_yaml(path: Path) -> dict:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        out: dict = {}
        for key in ("camera_matrix", "K", "distortion_coefficients", "D"):
            n = fs.getNode(key)
            if not n.empty():
                out[key] = n.mat().reshape(-1).tolist()
        for key in ("image_width", "image_height", "width", "height"):
            n = fs.getNode(key)
            if not n.empty():
                out[key] = int(n.real())
        n = fs.getNode("distortion_model")
        if not n.empty():
            out["distortion_model"] = n.string()
        return out
    finally:
        fs.release()


def read_calibration(path: str | Path) -> Calibration:
    """Read any supported calibration file; :class:`InputError` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: calibration file not found")
    text = path.read_text(errors="replace")
    if text.lstrip().startswith("%YAML:1") or "!!opencv-matrix" in text:
        return parse_calibration(_read_opencv_yaml(path), str(path))
    from ruamel.yaml import YAML  # ships with rosbags
    from ruamel.yaml.error import YAMLError

    try:
        d = YAML(typ="safe", pure=True).load(text)
    except RecursionError:
        raise InputError(f"{path}: YAML nested too deeply to be a calibration") from None
    except YAMLError as e:
        d = _kitti_style(text)  # VIVID's "key: v1 v2 ..." files are not always valid YAML
        if not d:
            raise InputError(f"{path}: unreadable YAML ({str(e).splitlines()[0]})") from e
    return parse_calibration(d, str(path))


def _kitti_style(text: str) -> dict:
    out = {}
    for line in text.splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            vals = _floats(v)
            if vals:
                out[k.strip()] = v.strip()
    return out


def write_calibration(path: str | Path, cal: Calibration) -> None:
    """Write the plain YAML layout (atomically)."""
    lines = [f"fx: {cal.fx!r}", f"fy: {cal.fy!r}", f"cx: {cal.cx!r}", f"cy: {cal.cy!r}",
             f"width: {int(cal.width)}", f"height: {int(cal.height)}",
             f"distortion_model: {cal.distortion_model}"]
    names = {"radtan": ["k1", "k2", "p1", "p2", "k3"], "equidistant": ["k1", "k2", "k3", "k4"]}.get(
        cal.distortion_model, [])
    for k, v in zip(names, cal.distortion):
        lines.append(f"{k}: {float(v)!r}")
    write_text_atomic(path, "\n".join(lines) + "\n")


def find_calibration(folder: str | Path) -> Path | None:
    """The calibration file inside ``folder`` (known names first, then any parseable *.yaml)."""
    folder = Path(folder)
    if not folder.is_dir():
        return None
    for name in CALIB_NAMES:
        if (folder / name).is_file():
            return folder / name
    for p in sorted(list(folder.glob("*.yaml")) + list(folder.glob("*.yml"))):
        if p.name in _NOT_CALIB:
            continue
        try:
            read_calibration(p)
            return p
        except InputError:
            continue
    return None


def _same_aspect(K: np.ndarray, newK: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Make OpenCV's alpha=0 matrix keep the input's fx/fy ratio (it scales the axes independently).

    Both focal lengths take the larger of the two zoom factors, and the principal point moves so the
    view stays centred on the valid rectangle OpenCV found; the view therefore lies inside it.
    """
    s = max(newK[0, 0] / K[0, 0], newK[1, 1] / K[1, 1])
    out = newK.copy()
    for ax, n in ((0, size[0]), (1, size[1])):
        f_old, c_old = newK[ax, ax], newK[ax, 2]
        centre = ((n - 1) / 2.0 - c_old) / f_old  # normalised coordinate seen at the image centre
        out[ax, ax] = K[ax, ax] * s
        out[ax, 2] = (n - 1) / 2.0 - out[ax, ax] * centre
    return out


@dataclass
class Undistorter:
    """Maps from the distorted input to the undistorted pinhole ``camera`` (same size)."""

    camera: PinholeCamera
    map1: np.ndarray | None = None
    """None: identity (no distortion)"""
    map2: np.ndarray | None = None

    def apply(self, img: np.ndarray, nearest: bool = False) -> np.ndarray:
        if self.map1 is None:
            return img
        interp = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
        return cv2.remap(img, self.map1, self.map2, interp, borderMode=cv2.BORDER_REPLICATE)


def build_undistorter(cal: Calibration) -> Undistorter:
    """Undistortion maps to a pinhole camera of the input size (see module docstring for the choice)."""
    if not cal.has_size:
        raise ValueError(f"{cal.source}: calibration has no image size; call with_size() first")
    size = (int(cal.width), int(cal.height))
    if not cal.is_distorted:
        return Undistorter(cal.pinhole)
    K, D = cal.K, cal.D
    if cal.distortion_model == "equidistant":
        newK = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(K, D.reshape(4, 1), size, np.eye(3),
                                                                      balance=0.0)
        m1, m2 = cv2.fisheye.initUndistortRectifyMap(K, D.reshape(4, 1), np.eye(3), newK, size, cv2.CV_32FC1)
    else:
        newK, _ = cv2.getOptimalNewCameraMatrix(K, D, size, 0.0, size)
        newK = _same_aspect(K, newK, size)
        m1, m2 = cv2.initUndistortRectifyMap(K, D, np.eye(3), newK, size, cv2.CV_32FC1)
    cam = PinholeCamera(float(newK[0, 0]), float(newK[1, 1]), float(newK[0, 2]), float(newK[1, 2]),
                        size[0], size[1])
    zoom = cam.fx / cal.fx
    if not (np.all(np.isfinite(newK)) and 0.2 < zoom < 5.0 and np.isfinite(m1).mean() > 0.99):
        raise InputError(f"{cal.source}: the distortion coefficients {[round(float(v), 6) for v in cal.D]} give a "
                         f"degenerate undistortion (working fx {cam.fx:.4g} from fx {cal.fx:.4g}); "
                         "check the calibration's distortion model and values")
    return Undistorter(cam, m1, m2)
