"""Calibration readers (plain, Kalibr, ROS camera_info, OpenCV) and undistortion maps."""
import cv2
import numpy as np
import pytest

from tomgs_formats.calibration import (Calibration, build_undistorter, find_calibration, read_calibration,
                                       write_calibration)
from tomgs_recon.errors import InputError

PLAIN = """fx: 400.5
fy: 401.0
cx: 319.0
cy: 255.0
width: 640
height: 512
distortion_model: radtan
k1: -0.2
k2: 0.05
p1: 0.001
p2: -0.0005
k3: 0.01
"""
KALIBR = """cam0:
  camera_model: pinhole
  intrinsics: [500.0, 501.0, 320.0, 240.0]
  distortion_model: radtan
  distortion_coeffs: [-0.1, 0.02, 0.0, 0.0]
  resolution: [640, 480]
  rostopic: /rgb/image
cam1:
  T_cn_cnm1: [[1, 0, 0, 0.2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
  camera_model: pinhole
  intrinsics: [404.98, 405.06, 319.05, 251.84]
  distortion_model: equidistant
  distortion_coeffs: [-0.092, 0.040, -0.038, 0.0107]
  resolution: [640, 512]
  rostopic: /thermal_left/image
"""
ROS = """image_width: 640
image_height: 512
camera_name: thermal
camera_matrix:
  rows: 3
  cols: 3
  data: [404.98, 0, 319.05, 0, 405.06, 251.84, 0, 0, 1]
distortion_model: equidistant
distortion_coefficients:
  rows: 1
  cols: 4
  data: [-0.092, 0.040, -0.038, 0.0107]
"""


def test_plain_yaml(tmp_path):
    p = tmp_path / "calib.yaml"
    p.write_text(PLAIN)
    c = read_calibration(p)
    assert (c.fx, c.fy, c.cx, c.cy, c.width, c.height) == (400.5, 401.0, 319.0, 255.0, 640, 512)
    assert c.distortion_model == "radtan" and c.distortion == [-0.2, 0.05, 0.001, -0.0005, 0.01]
    q = tmp_path / "out.yaml"
    write_calibration(q, c)
    c2 = read_calibration(q)
    assert (c2.fx, c2.cy, c2.width, c2.distortion_model, c2.distortion) == \
        (c.fx, c.cy, c.width, c.distortion_model, c.distortion)
    e = Calibration(300, 300, 159.5, 127.5, 320, 256, "equidistant", [0.1, -0.01, 0.002, -0.0003])
    write_calibration(q, e)
    assert read_calibration(q).distortion == [0.1, -0.01, 0.002, -0.0003]
    assert "k4: -0.0003" in q.read_text()


def test_kalibr_picks_thermal_camera(tmp_path):
    p = tmp_path / "camchain.yaml"
    p.write_text(KALIBR)
    c = read_calibration(p)
    assert (c.fx, c.width, c.height) == (404.98, 640, 512)
    assert c.distortion_model == "equidistant" and len(c.distortion) == 4


def test_ros_camera_info(tmp_path):
    p = tmp_path / "calib_thermal_camera.yaml"
    p.write_text(ROS)
    c = read_calibration(p)
    assert (c.fx, c.fy, c.cx, c.cy) == (404.98, 405.06, 319.05, 251.84)
    assert c.distortion_model == "equidistant" and c.distortion[0] == -0.092
    p.write_text(ROS.replace("equidistant", "plumb_bob").replace("cols: 4", "cols: 5")
                 .replace("0.0107]", "0.0107, 0.0]"))
    assert read_calibration(p).distortion_model == "radtan"


def test_vivid_k_thermal(tmp_path):
    p = tmp_path / "calib_ther_to_rgb.yaml"
    p.write_text("K_Thermal: 441.0 0.0 320.5 0.0 442.0 256.5 0.0 0.0 1.0\nR: 1 0 0 0 1 0 0 0 1\n")
    c = read_calibration(p)
    assert (c.fx, c.fy, c.cx, c.cy) == (441.0, 442.0, 320.5, 256.5) and not c.has_size
    assert c.with_size(640, 512).pinhole.width == 640
    with pytest.raises(ValueError, match="no image size"):
        build_undistorter(c)


def test_opencv_filestorage(tmp_path):
    p = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 160)
    fs.write("image_height", 128)
    fs.write("camera_matrix", np.array([[100.0, 0, 80], [0, 101, 64], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.1, 0.01, 0, 0, 0]]))
    fs.release()
    c = read_calibration(p)
    assert (c.fx, c.fy, c.cx, c.cy, c.width) == (100.0, 101.0, 80.0, 64.0, 160)
    assert c.distortion_model == "radtan"


def test_discovery_and_errors(tmp_path):
    assert find_calibration(tmp_path) is None
    (tmp_path / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
    (tmp_path / "other.yaml").write_text("foo: 1\n")
    assert find_calibration(tmp_path) is None
    (tmp_path / "zz_thermal.yaml").write_text(ROS)
    assert find_calibration(tmp_path).name == "zz_thermal.yaml"
    (tmp_path / "calib.yaml").write_text(PLAIN)
    assert find_calibration(tmp_path).name == "calib.yaml"
    bad = tmp_path / "bad.yaml"
    bad.write_text(PLAIN.replace("radtan", "kb8"))
    with pytest.raises(InputError, match="bad.yaml: unsupported distortion_model 'kb8'"):
        read_calibration(bad)
    bad.write_text("fx: [\n")
    with pytest.raises(InputError, match="bad.yaml: unreadable YAML"):
        read_calibration(bad)
    bad.write_text(KALIBR.replace("  resolution: [640, 512]\n", ""))
    with pytest.raises(InputError, match="bad.yaml: malformed calibration"):
        read_calibration(bad)
    bad.write_text(PLAIN.replace("fy: 401.0\n", ""))
    with pytest.raises(InputError, match="'fy' missing"):
        read_calibration(bad)


@pytest.mark.parametrize("model,dist", [("radtan", [-0.25, 0.06, 0.001, -0.001]),
                                        ("equidistant", [-0.092, 0.040, -0.038, 0.0107])])
def test_undistortion_maps_match_projection(model, dist):
    c = Calibration(200.0, 201.0, 159.3, 127.8, 320, 256, model, dist)
    u = build_undistorter(c)
    cam = u.camera
    assert (cam.width, cam.height) == (320, 256) and abs(cam.fx / cam.fy - 200 / 201) < 1e-9
    # every output pixel samples inside the input image (alpha=0 / balance=0: no black border)
    assert u.map1.min() >= -0.5 and u.map1.max() <= 319.5
    assert u.map2.min() >= -0.5 and u.map2.max() <= 255.5
    # the map equals the distortion model applied to the pinhole ray of each output pixel
    vv, uu = np.mgrid[0:256:37, 0:320:41].astype(np.float64)
    rays = np.stack([(uu - cam.cx) / cam.fx, (vv - cam.cy) / cam.fy, np.ones_like(uu)], -1).reshape(-1, 1, 3)
    if model == "equidistant":
        proj, _ = cv2.fisheye.projectPoints(rays, np.zeros(3), np.zeros(3), c.K, c.D.reshape(4, 1))
    else:
        proj, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), c.K, c.D)
    proj = proj.reshape(-1, 2)
    got = np.stack([u.map1[vv.astype(int), uu.astype(int)], u.map2[vv.astype(int), uu.astype(int)]], -1)
    np.testing.assert_allclose(got.reshape(-1, 2), proj, atol=0.05)
    # zero distortion is an exact identity
    z = build_undistorter(Calibration(200, 200, 159.5, 127.5, 320, 256, "radtan", [0, 0, 0, 0]))
    img = np.arange(320 * 256, dtype=np.uint16).reshape(256, 320)
    assert z.map1 is None and z.apply(img) is img and z.camera == c.pinhole.__class__(200, 200, 159.5, 127.5, 320, 256)
