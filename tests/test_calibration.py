"""Tests for core.calibration: one real file per format, pixel-centre conversions,
malformed files, detection by content, writer round trips, and physical checks on the
real dome and Middlebury calibrations."""
from __future__ import annotations

import math
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import shared_data
from elastic_mesh_capture.core.calibration import (CalibrationError, detect, load_rig, read_colmap,
                                                   write_colmap_binary, write_colmap_text,
                                                   write_opencv)
from elastic_mesh_capture.core.calibration.colmap import (quaternion_to_rotation,
                                                          rotation_to_quaternion)
from elastic_mesh_capture.core.capture import Camera, Rig

DATA = Path(__file__).parent / "data" / "calibration"


def _rot(rvec):
    return cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]


def _ry(deg):
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rig_with_everything() -> Rig:
    """Cameras exercising skew, 4/5/8/12 distortion terms, odd names."""
    rng = np.random.default_rng(7)
    cams = []
    dists = [[], [-0.1, 0.02, 0.001, -0.002], [-0.1, 0.02, 0.001, -0.002, 0.003],
             [-0.1, 0.02, 0.001, -0.002, 0.003, 0.01, -0.02, 0.005],
             [-0.1, 0.02, 0.001, -0.002, 0.003, 0.01, -0.02, 0.005, 1e-4, -2e-4, 3e-4, -4e-4]]
    names = ["0", "cam one", "sub/dir/img_0001.png", "Ä-ß", "12"]
    for i, (d, n) in enumerate(zip(dists, names)):
        K = [[800 + i / 3, 0.123 * i, 319.5 + i / 7], [0, 805 - i / 9, 239.5 - i / 11], [0, 0, 1]]
        cams.append(Camera(n, 640 + i, 480 - i, K, d, _rot(rng.normal(size=3)), rng.normal(size=3) * 3))
    return Rig(cams)


def _assert_same_rig(a: Rig, b: Rig, tol=1e-12):
    assert a.names == b.names
    for ca, cb in zip(a, b):
        assert (ca.width, ca.height) == (cb.width, cb.height)
        np.testing.assert_allclose(ca.K, cb.K, rtol=0, atol=tol)
        np.testing.assert_allclose(ca.dist, cb.dist, rtol=0, atol=tol)
        np.testing.assert_allclose(ca.R, cb.R, rtol=0, atol=tol)
        np.testing.assert_allclose(ca.t, cb.t, rtol=0, atol=tol)


# -- OpenCV FileStorage ---------------------------------------------------------------------

def test_opencv_yaml_written_by_filestorage(tmp_path):
    p = tmp_path / "rig.yaml"
    R1 = _rot([0.1, -0.2, 0.3])
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_FORMAT_YAML)
    fs.write("note", "written by cv2.FileStorage")
    fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
    for name, R, t, dist in (("left", np.eye(3), [0, 0, 0], np.zeros((1, 4))),
                             ("right", R1, [0.5, 0.0, 0.1], np.array([[-0.2, 0.05, 0.001, 0.002, 0.01]]))):
        fs.startWriteStruct("", cv2.FILE_NODE_MAP)
        fs.write("name", name)
        fs.write("width", 1280)
        fs.write("height", 720)
        fs.write("K", np.array([[1000.0, 0, 639.5], [0, 1001.0, 359.5], [0, 0, 1]]))
        fs.write("dist", dist)
        fs.write("R", R)
        fs.write("t", np.array(t, dtype=np.float64).reshape(3, 1))
        fs.endWriteStruct()
    fs.endWriteStruct()
    fs.release()

    assert detect(p) == "opencv"
    rig = load_rig(p)
    assert rig.names == ["left", "right"]
    right = rig["right"]
    assert (right.width, right.height) == (1280, 720)
    np.testing.assert_allclose(right.R, R1, atol=1e-15)
    np.testing.assert_allclose(right.t, [0.5, 0.0, 0.1])
    np.testing.assert_allclose(right.dist[:5], [-0.2, 0.05, 0.001, 0.002, 0.01])
    assert right.cx == 639.5  # our own convention: used unchanged
    assert rig.source == str(p)


def test_opencv_xml_top_level_nodes_with_aliases(tmp_path):
    p = tmp_path / "calib.xml"
    rvec = np.array([[0.3], [0.1], [-0.2]])
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)  # XML from the extension
    fs.write("calibration_date", "2024-01-01")              # non-map node: skipped
    fs.write("reprojection_error", 0.21)                    # non-map node: skipped
    fs.write("board_to_world", np.eye(4))                   # bare matrix: skipped
    fs.startWriteStruct("camA", cv2.FILE_NODE_MAP)
    fs.write("camera_matrix", np.array([[900.0, 0.25, 511.5], [0, 905.0, 383.5], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[-0.1, 0.2, 0.0, 0.0, -0.05, 0.0, 0.0, 0.01]]))
    fs.write("rvec", rvec)
    fs.write("tvec", np.array([[1.0], [2.0], [3.0]]))
    fs.write("image_width", 1024)
    fs.write("image_height", 768)
    fs.endWriteStruct()
    fs.release()
    assert p.read_text().lstrip().startswith("<?xml")

    renamed = tmp_path / "calib.dat"  # content, not the extension, decides
    shutil.copy(p, renamed)
    assert detect(renamed) == "opencv"
    rig = load_rig(renamed)
    assert rig.names == ["camA"]
    c = rig[0]
    np.testing.assert_allclose(c.R, cv2.Rodrigues(rvec)[0], atol=1e-15)
    assert c.skew == 0.25
    assert c.dist_coeffs().size == 8 and c.dist[7] == 0.01
    assert (c.width, c.height) == (1024, 768)


def test_opencv_json_flavour(tmp_path):
    p = tmp_path / "rig.json"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)  # JSON from the extension
    fs.startWriteStruct("cam0", cv2.FILE_NODE_MAP)
    fs.write("K", np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]]))
    fs.write("R", _ry(30))
    fs.write("t", np.array([0.0, 0.0, 2.0]))
    fs.write("width", 640)
    fs.write("height", 480)
    fs.endWriteStruct()
    fs.release()
    assert detect(p) == "opencv"
    np.testing.assert_allclose(load_rig(p)["cam0"].R, _ry(30), atol=1e-15)


def test_opencv_missing_key_names_file_and_camera(tmp_path):
    p = tmp_path / "broken_rig.yaml"
    p.write_text("%YAML:1.0\n---\ncamA:\n   K: [800, 0, 320, 0, 800, 240, 0, 0, 1]\n"
                 "   R: [1, 0, 0, 0, 1, 0, 0, 0, 1]\n   width: 640\n   height: 480\n")
    with pytest.raises(CalibrationError) as e:
        load_rig(p)
    msg = str(e.value)
    assert "broken_rig.yaml" in msg and "'camA'" in msg and "'t' or 'tvec'" in msg
    assert e.value.line == 3  # the camera node's line


def test_opencv_non_rotation_and_syntax_error(tmp_path):
    p = tmp_path / "bad_r.yaml"
    p.write_text("%YAML:1.0\n---\ncameras:\n   -\n      name: c0\n      K: [800, 0, 320, 0, 800, 240, 0, 0, 1]\n"
                 "      R: [2, 0, 0, 0, 1, 0, 0, 0, 1]\n      t: [0, 0, 0]\n      width: 640\n      height: 480\n")
    with pytest.raises(CalibrationError, match=r"bad_r\.yaml: line 5: camera 'c0': R is not a rotation"):
        load_rig(p)
    q = tmp_path / "bad_syntax.yaml"
    q.write_text("%YAML:1.0\n---\ncam0:\n   K: [1, 2\n   x y z\n")
    with pytest.raises(CalibrationError, match=r"bad_syntax\.yaml: line 5: not a valid OpenCV"):
        load_rig(q)


def test_write_opencv_round_trip_is_exact(tmp_path):
    rig = _rig_with_everything()
    p = write_opencv(rig, tmp_path / "out" / "rig.yaml")
    assert p.read_text().startswith("%YAML:1.0")
    back = load_rig(p)
    _assert_same_rig(rig, back, tol=1e-12)
    # the writer's file is also what cv2 itself reads
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    assert fs.getNode("cameras").size() == len(rig)
    fs.release()


# -- COLMAP ---------------------------------------------------------------------------------

# The content of tests/data/calibration/colmap_text, for the binary writer below.
_COLMAP_CAMERAS = [(1, 0, 640, 480, [500, 320, 240]),
                   (2, 1, 640, 480, [510, 520, 330, 250]),
                   (3, 2, 800, 600, [600, 400, 300, -0.05]),
                   (4, 3, 800, 600, [610, 401, 299, -0.04, 0.01]),
                   (5, 4, 1024, 768, [700, 710, 512, 384, -0.1, 0.02, 0.001, -0.002])]
_S = math.sqrt(0.5)
_COLMAP_IMAGES = [(3, [1, 0, 0, 0], [0, 0, 4], 1, "front.png", [(340, 230, 1), (100.5, 200.25, -1)]),
                  (7, [_S, 0, _S, 0], [0.5, -0.25, 6], 2, "cam02/img_0001.jpg", []),
                  (11, [math.cos(math.radians(15)), 0, 0, math.sin(math.radians(15))], [1, 2, 3], 3,
                   "left.png", [(12.5, 7.25, -1)]),
                  (12, [0.5, 0.5, 0.5, 0.5], [0, 0, 8], 4, "top.png", []),
                  (20, [0, 1, 0, 0], [0.1, 0.2, 5], 5, "rig/back/000020.png", [(1, 2, -1)])]


def _write_colmap_bin_by_spec(d: Path):
    """cameras.bin / images.bin byte by byte per COLMAP's Reconstruction::Write*Binary."""
    d.mkdir(parents=True, exist_ok=True)
    b = bytearray(struct.pack("<Q", len(_COLMAP_CAMERAS)))
    for cid, model_id, w, h, params in _COLMAP_CAMERAS:
        b += struct.pack("<I", cid) + struct.pack("<i", model_id) + struct.pack("<QQ", w, h)
        b += b"".join(struct.pack("<d", float(v)) for v in params)
    (d / "cameras.bin").write_bytes(bytes(b))
    b = bytearray(struct.pack("<Q", len(_COLMAP_IMAGES)))
    for iid, q, t, cid, name, pts in _COLMAP_IMAGES:
        b += struct.pack("<I", iid) + struct.pack("<4d", *q) + struct.pack("<3d", *t)
        b += struct.pack("<I", cid) + name.encode() + b"\x00" + struct.pack("<Q", len(pts))
        for x, y, pid in pts:
            b += struct.pack("<dd", x, y) + struct.pack("<q", pid)
    (d / "images.bin").write_bytes(bytes(b))
    (d / "points3D.bin").write_bytes(struct.pack("<Q", 0))


def test_colmap_text_model():
    d = DATA / "colmap_text"
    assert detect(d) == "colmap"
    assert detect(d / "cameras.txt") == "colmap" and detect(d / "images.txt") == "colmap"
    rig = load_rig(d)
    assert rig.names == ["front.png", "cam02/img_0001.jpg", "left.png", "top.png", "rig/back/000020.png"]
    # intrinsics per model, cx/cy moved by -0.5
    f = rig["front.png"]
    np.testing.assert_array_equal(f.K, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    assert not f.has_distortion
    c2 = rig["cam02/img_0001.jpg"]
    assert (c2.fx, c2.fy, c2.cx, c2.cy) == (510, 520, 329.5, 249.5)
    np.testing.assert_allclose(c2.R, _ry(90), atol=1e-15)
    np.testing.assert_array_equal(c2.t, [0.5, -0.25, 6])
    assert rig["left.png"].dist_coeffs().tolist() == [-0.05, 0, 0, 0]
    assert rig["top.png"].dist_coeffs().tolist() == [-0.04, 0.01, 0, 0]
    back = rig["rig/back/000020.png"]
    assert back.dist_coeffs().tolist() == [-0.1, 0.02, 0.001, -0.002]
    assert (back.width, back.height) == (1024, 768)
    np.testing.assert_allclose(back.R, np.diag([1.0, -1.0, -1.0]), atol=1e-15)  # q = (0, 1, 0, 0)
    # q = (.5, .5, .5, .5): the 120-degree turn about (1,1,1) that maps x->y->z->x
    np.testing.assert_allclose(rig["top.png"].R, [[0, 0, 1], [1, 0, 0], [0, 1, 0]], atol=1e-15)
    # the same rig whichever file is given
    for p in (d / "cameras.txt", d / "images.txt"):
        _assert_same_rig(rig, load_rig(p), tol=0)


def test_colmap_binary_model_written_per_spec(tmp_path):
    d = tmp_path / "sparse" / "0"
    _write_colmap_bin_by_spec(d)
    for p in (d, d / "cameras.bin", d / "images.bin"):
        assert detect(p) == "colmap"
    rig_bin = load_rig(d)
    rig_txt = load_rig(DATA / "colmap_text")
    _assert_same_rig(rig_txt, rig_bin, tol=1e-15)
    # binary files are recognised by structure, not name
    shutil.copy(d / "images.bin", tmp_path / "mystery.dat")
    assert detect(tmp_path / "mystery.dat") == "colmap"


def test_colmap_writers_round_trip(tmp_path):
    rig = Rig([c.with_(K=c.K * [[1, 0, 1], [1, 1, 1], [1, 1, 1]], dist=c.dist[:8])  # no skew, no s1..s4
               for c in _rig_with_everything() if " " not in c.name])
    write_colmap_text(rig, tmp_path / "txt")
    write_colmap_binary(rig, tmp_path / "bin")
    t = read_colmap(tmp_path / "txt")
    b = read_colmap(tmp_path / "bin")
    _assert_same_rig(rig, t, tol=1e-12)
    _assert_same_rig(rig, b, tol=1e-12)
    assert (tmp_path / "txt" / "cameras.txt").read_text().startswith(
        "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n")
    # the writer shifts to COLMAP's convention: a camera with cx = 319.5 is written as 320
    cam = Camera("c", 640, 480, [[500, 0, 319.5], [0, 500, 239.5], [0, 0, 1]])
    write_colmap_text(Rig([cam]), tmp_path / "one")
    assert "1 PINHOLE 640 480 500 500 320 240" in (tmp_path / "one" / "cameras.txt").read_text()
    with pytest.raises(ValueError, match="skew"):
        write_colmap_text(Rig([cam.with_(K=[[500, 1, 319.5], [0, 500, 239.5], [0, 0, 1]])]), tmp_path / "x")


def test_quaternion_conversions_agree():
    rng = np.random.default_rng(3)
    Rs = [_rot(rng.normal(size=3)) for _ in range(50)] + [np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                                         np.diag([-1.0, -1, 1]), np.eye(3)]
    for R in Rs:
        q = rotation_to_quaternion(R)
        assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-15
        np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-14)


# -- pixel-centre conventions ---------------------------------------------------------------

def test_colmap_pixel_centre_conversion_and_projection(tmp_path):
    W, H = 640, 480
    d = tmp_path / "m"
    d.mkdir()
    (d / "cameras.txt").write_text(f"1 PINHOLE {W} {H} 500 500 {W / 2} {H / 2}\n")
    (d / "images.txt").write_text("1 1 0 0 0 0 0 4 1 a.png\n\n")
    cam = load_rig(d)["a.png"]
    assert cam.cx == W / 2 - 0.5 and cam.cy == H / 2 - 0.5
    # a point on the optical axis lands on the image centre, which in OpenCV pixels is
    # ((W - 1) / 2, (H - 1) / 2)
    np.testing.assert_allclose(cam.project([[0, 0, 1]]), [[(W - 1) / 2, (H - 1) / 2]])
    # COLMAP would put (0.2, -0.1, 1) (camera (0.2, -0.1, 5)) at (340, 230); we at -0.5
    np.testing.assert_allclose(cam.project([[0.2, -0.1, 1.0]]), [[339.5, 229.5]])
    # and cv2.projectPoints agrees with the converted camera
    uv = cv2.projectPoints(np.array([[0.2, -0.1, 1.0]]), np.zeros(3), cam.t, cam.K, None)[0]
    np.testing.assert_allclose(uv.reshape(1, 2), [[339.5, 229.5]])


def test_nerfstudio_transforms():
    p = DATA / "nerfstudio" / "transforms.json"
    assert detect(p) == "transforms_json"
    rig = load_rig(p)
    assert rig.names == ["frame_00001", "frame_00002"]
    a, b = rig
    # global intrinsics, cx/cy moved by -0.5, distortion in OpenCV order
    assert (a.width, a.height, a.fx, a.fy, a.cx, a.cy) == (640, 480, 600, 610, 319.5, 239.5)
    np.testing.assert_array_equal(a.dist_coeffs(), [-0.05, 0.01, 0.001, -0.0005])
    # per-frame intrinsics win
    assert (b.width, b.height, b.fx, b.cx, b.cy) == (660, 500, 650, 330.0, 249.5)
    # poses: centres are the matrices' translations; both look at the origin
    np.testing.assert_allclose(a.center, [0, 0, 5])
    np.testing.assert_allclose(b.center, [5, 0, 0])
    for c in rig:
        assert c.depth([[0, 0, 0]])[0] == pytest.approx(5.0)
        np.testing.assert_allclose(c.with_(dist=[]).project([[0, 0, 0]]), [[c.cx, c.cy]], atol=1e-12)
        # world +y is "up" in both cameras (OpenGL +y up), so it appears higher (smaller v)
        assert c.with_(dist=[]).project([[0, 1, 0]])[0, 1] < c.cy
    # b looks along -x: world +z is on its left (OpenGL +x right = world -z)
    assert b.with_(dist=[]).project([[0, 0, 1]])[0, 0] < b.cx


def test_instant_ngp_transforms():
    rig = load_rig(DATA / "instant_ngp" / "transforms.json")
    assert rig.names == ["r_0", "r_1"]
    for c in rig:
        # camera_angle_x = 2 atan(400/800): f = 800; cx defaults to w/2 in ngp's convention
        assert (c.width, c.height) == (800, 600)
        assert c.fx == pytest.approx(800, abs=1e-9) and c.fy == pytest.approx(800, abs=1e-9)
        assert (c.cx, c.cy) == (399.5, 299.5)
        np.testing.assert_allclose(c.project([[0, 0, 0]]), [[399.5, 299.5]], atol=1e-9)
        assert c.project([[0, 0, 1]])[0, 1] < c.cy  # Blender +z up appears above the centre
    np.testing.assert_allclose(rig["r_0"].center, [0, -4, 0], atol=1e-12)
    np.testing.assert_allclose(rig["r_1"].center, [0, 4, 0], atol=1e-12)


def test_transforms_size_from_image_and_unsupported(tmp_path):
    (tmp_path / "train").mkdir()
    cv2.imwrite(str(tmp_path / "train" / "r_0.png"), np.zeros((30, 40, 3), np.uint8))
    js = ('{"camera_angle_x": 0.5, "frames": [{"file_path": "./train/r_0", '
          '"transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,3],[0,0,0,1]]}]}')
    (tmp_path / "transforms_train.json").write_text(js)
    c = load_rig(tmp_path / "transforms_train.json")["r_0"]
    assert (c.width, c.height) == (40, 30)  # from the PNG header, extension guessed
    assert c.fx == pytest.approx(20 / math.tan(0.25))
    (tmp_path / "fish.json").write_text(js.replace('{"camera_angle_x"', '{"camera_model": "OPENCV_FISHEYE", "camera_angle_x"'))
    with pytest.raises(CalibrationError, match="OPENCV_FISHEYE"):
        load_rig(tmp_path / "fish.json")
    (tmp_path / "k4.json").write_text(js.replace('{"camera_angle_x"', '{"k4": 0.01, "camera_angle_x"'))
    with pytest.raises(CalibrationError, match=r"k4\.json: line 1: camera 'r_0': k4"):
        load_rig(tmp_path / "k4.json")
    (tmp_path / "nosize.json").write_text(js.replace("./train/r_0", "./missing/r_9"))
    with pytest.raises(CalibrationError, match="no image size"):
        load_rig(tmp_path / "nosize.json")


# -- Middlebury -----------------------------------------------------------------------------

def test_middlebury_dino_real():
    p = shared_data("middlebury", "dinoSparseRing", "dinoSR_par.txt")
    assert detect(p) == "middlebury"
    rig = load_rig(p)
    assert len(rig) == 16 and rig.names[0] == "dinoSR0001" and rig.names[-1] == "dinoSR0016"
    c = rig[0]
    assert (c.width, c.height) == (640, 480)  # from the PNG headers beside the file
    np.testing.assert_array_equal(c.K, [[3310.4, 0, 316.73], [0, 3325.5, 200.55], [0, 0, 1]])
    np.testing.assert_array_equal(c.t, [-0.010415508744, -0.0294278883669, 0.673097816109])
    # the README's tight bounding box of the dino: all 8 corners in front of every camera,
    # and its centre inside every image
    lo, hi = np.array([-0.061897, -0.018874, -0.057845]), np.array([0.010897, 0.068227, 0.015495])
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for cam in rig:
        assert np.all(cam.depth(corners) > 0)
        u, v = cam.project([(lo + hi) / 2])[0]
        assert 0 <= u < cam.width and 0 <= v < cam.height, (cam.name, u, v)


def test_middlebury_fixture_image_sizes(tmp_path):
    shutil.copy(DATA / "tiny_par.txt", tmp_path / "tiny_par.txt")
    cv2.imwrite(str(tmp_path / "tinyA.png"), np.zeros((24, 32), np.uint8))
    rig = load_rig(tmp_path / "tiny_par.txt")
    assert rig.names == ["tinyA", "tinyB"]
    assert (rig["tinyA"].width, rig["tinyA"].height) == (32, 24)    # PNG header
    assert (rig["tinyB"].width, rig["tinyB"].height) == (640, 480)  # documented default
    rig2 = load_rig(tmp_path / "tiny_par.txt", image_size=(320, 240))
    assert (rig2["tinyB"].width, rig2["tinyB"].height) == (320, 240)
    np.testing.assert_allclose(rig["tinyB"].center, [5, 0, 0])
    assert rig["tinyB"].cx == 159.5  # integer-centre convention assumed: unchanged


# -- dome -----------------------------------------------------------------------------------

def test_dome_real():
    p = shared_data("dome-lkB", "CalibParamsB.txt")
    assert detect(p) == "dome"
    rig = load_rig(p)
    assert len(rig) == 20 and rig.names == [str(i) for i in range(20)]
    c0 = rig["0"]
    np.testing.assert_array_equal(c0.R, np.eye(3))
    np.testing.assert_array_equal(c0.t, np.zeros(3))
    assert c0.skew == -0.780621 and c0.fx == 897.975 and c0.cy == 386.069
    np.testing.assert_array_equal(c0.dist_coeffs(), [-0.038376, 0.100915, 0, 0])
    assert all((c.width, c.height) == (1024, 768) for c in rig)

    # the rig looks inward: the point nearest to all 20 optical axes (least squares) ...
    C = rig.centers()
    D = np.array([c.R[2] for c in rig])  # optical axes in world coordinates
    P = np.eye(3)[None] - D[:, :, None] * D[:, None, :]
    X = np.linalg.solve(P.sum(0), np.einsum("nij,nj->i", P, C))
    v = X - C
    along = np.sum(v * D, axis=1)
    miss = np.linalg.norm(v - along[:, None] * D, axis=1)
    dist = np.linalg.norm(v, axis=1)
    assert np.all(along > 0)                         # ... is in front of every camera,
    assert miss.max() < 4.0                          # every axis passes within 4 units of it
    assert dist.std() / dist.mean() < 0.05           # (subject ~15.5 units tall), cameras are
    uv = np.array([c.project([X])[0] for c in rig])  # equidistant from it, and it images near
    assert np.all(np.abs(uv - [511.5, 383.5]) < [160, 120])  # the centre of every view.
    # and the cameras lie on a dome: equidistant from their own centroid too
    r = np.linalg.norm(C - C.mean(0), axis=1)
    assert r.std() / r.mean() < 0.02


def test_dome_fixture_and_image_size_option():
    p = DATA / "dome_small.txt"
    rig = load_rig(p)
    assert rig.names == ["0", "1", "2"]
    assert rig["0"].skew == 0.5 and rig["1"].skew == -0.25
    np.testing.assert_allclose(rig["1"].center, [10, 0, 0])
    np.testing.assert_allclose(rig["2"].center, -rig["2"].R.T @ [1, 2, 3])
    rig2 = load_rig(p, image_size=(640, 480))
    assert (rig2[0].width, rig2[0].height) == (640, 480)


# -- detection by content -------------------------------------------------------------------

def test_detection_is_by_content(tmp_path):
    cases = {"dome.yaml": DATA / "dome_small.txt",
             "par.json": DATA / "tiny_par.txt",
             "transforms.txt": DATA / "nerfstudio" / "transforms.json"}
    expected = {"dome.yaml": "dome", "par.json": "middlebury", "transforms.txt": "transforms_json"}
    for new, src in cases.items():
        shutil.copy(src, tmp_path / new)
        assert detect(tmp_path / new) == expected[new]
    assert len(load_rig(tmp_path / "dome.yaml")) == 3
    write_opencv(load_rig(DATA / "dome_small.txt"), tmp_path / "rig.txt")
    assert detect(tmp_path / "rig.txt") == "opencv"
    _assert_same_rig(load_rig(DATA / "dome_small.txt"), load_rig(tmp_path / "rig.txt"))
    (tmp_path / "junk.yaml").write_text("hello world\nthis is not calibration\n")
    with pytest.raises(CalibrationError, match=r"junk\.yaml: unrecognised"):
        detect(tmp_path / "junk.yaml")
    with pytest.raises(CalibrationError, match="no such file"):
        load_rig(tmp_path / "absent.txt")


# -- malformed files ------------------------------------------------------------------------

def _edit_line(text: str, lineno: int, fn) -> str:
    lines = text.splitlines()
    lines[lineno - 1] = fn(lines[lineno - 1])
    return "\n".join(lines) + "\n"


_DOME = (DATA / "dome_small.txt").read_text()
_PAR = (DATA / "tiny_par.txt").read_text()
_CAMS = (DATA / "colmap_text" / "cameras.txt").read_text()
_IMGS = (DATA / "colmap_text" / "images.txt").read_text()


@pytest.mark.parametrize("fname,text,line,what", [
    # truncated K line (camera 1's K row 2 is line 12)
    ("CalibDome.txt", _edit_line(_DOME, 12, lambda s: s.rsplit("\t", 1)[0]), 12, "K row 2: expected 3 numbers, got 2"),
    # non-numeric token
    ("CalibDome.txt", _edit_line(_DOME, 23, lambda s: s.replace("-0.090000", "-0.09O")), 23, "'-0.09O' is not a number"),
    # non-rotation R (camera 2's [R|t] row 1 is line 24)
    ("CalibDome.txt", _edit_line(_DOME, 25, lambda s: s.replace("0.866025", "0.966025")), 24, "R is not a rotation"),
    # file truncated in the middle of a block
    ("CalibDome.txt", "\n".join(_DOME.splitlines()[:21]) + "\n", 22, "camera block ends after"),
    # Middlebury: truncated line, non-numeric token, non-rotation R, wrong count
    ("thing_par.txt", _edit_line(_PAR, 3, lambda s: s.rsplit(" ", 1)[0]), 3, "expected 22 tokens"),
    ("thing_par.txt", _edit_line(_PAR, 2, lambda s: s.replace(" 160.0 ", " 16O.0 ")), 2, "'16O.0' is not a number"),
    ("thing_par.txt", _edit_line(_PAR, 3, lambda s: s.replace(" -1.0 ", " -2.0 ")), 3, "R is not a rotation"),
    ("thing_par.txt", _edit_line(_PAR, 1, lambda s: "3"), 1, "says 3 images but 2"),
    # COLMAP text: truncated camera line, non-numeric param
    ("cameras.txt", _edit_line(_CAMS, 8, lambda s: s.rsplit(" ", 1)[0]), 8, "OPENCV takes 8 parameters, got 7"),
    ("cameras.txt", _edit_line(_CAMS, 5, lambda s: s.replace("510", "5l0")), 5, "'5l0' is not a number"),
])
def test_malformed_files_name_file_and_line(tmp_path, fname, text, line, what):
    p = tmp_path / fname
    p.write_text(text)
    if fname == "cameras.txt":
        (tmp_path / "images.txt").write_text(_IMGS)
    with pytest.raises(CalibrationError) as e:
        load_rig(p)
    msg = str(e.value)
    assert fname in msg and f"line {line}:" in msg and what in msg, msg
    assert e.value.line == line
    assert isinstance(e.value, ValueError)


def test_malformed_colmap_images_and_json(tmp_path):
    d = tmp_path / "m"
    d.mkdir()
    (d / "cameras.txt").write_text(_CAMS)
    (d / "images.txt").write_text(_edit_line(_IMGS, 9, lambda s: s.replace(" 3 3 ", " 3 9 ")))
    with pytest.raises(CalibrationError, match=r"images\.txt: line 9: .*camera 9"):
        load_rig(d)
    (d / "images.txt").write_text(_edit_line(_IMGS, 5, lambda s: " ".join(s.split()[:6])))
    with pytest.raises(CalibrationError, match=r"images\.txt: line 5: expected IMAGE_ID"):
        load_rig(d)
    # binary: truncated cameras.bin
    b = tmp_path / "b"
    _write_colmap_bin_by_spec(b)
    (b / "cameras.bin").write_bytes((b / "cameras.bin").read_bytes()[:-5])
    with pytest.raises(CalibrationError, match=r"cameras\.bin: .*truncated"):
        load_rig(b)
    # JSON syntax error
    j = tmp_path / "transforms.json"
    j.write_text('{\n  "fl_x": 500,\n  "frames": [\n    {"file_path": "a.png",, }\n  ]\n}\n')
    with pytest.raises(CalibrationError, match=r"transforms\.json: line 4: invalid JSON"):
        load_rig(j)
    # a non-rotation transform_matrix blames the frame's line
    txt = (DATA / "nerfstudio" / "transforms.json").read_text().replace("[0.0, 1.0, 0.0, 0.0],\n                [-1.0",
                                                                         "[0.0, 2.0, 0.0, 0.0],\n                [-1.0")
    j.write_text(txt)
    with pytest.raises(CalibrationError, match=r"transforms\.json: line 25: camera 'frame_00002': R is not"):
        load_rig(j)
