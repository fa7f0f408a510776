"""File formats: PFM, KITTI 16-bit PNG, images, calibration, depth and PLY."""
import dataclasses

import cv2
import numpy as np
import pytest

from aauformer import io
from tests.stereo_files import kitti_png, pfm_bytes, write_png


def _random(rng_np, shape):
    return rng_np.uniform(-50, 300, size=shape).astype(np.float32)


@pytest.fixture
def rng_np(rng):
    """numpy generator seeded from the suite's fresh per-test seed (printed on failure)."""
    return np.random.default_rng(rng.initial_seed())


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(7, 13), (5, 9, 3)])
def test_pfm_reader_matches_the_format(tmp_path, rng_np, little_endian, shape):
    """A file written by hand (rows bottom to top, byte order from the scale's sign) reads
    back top row first, inf and nan kept."""
    array = _random(rng_np, shape)
    array[0, 0], array[-1, -1] = np.inf, np.nan
    path = tmp_path / "d.pfm"
    path.write_bytes(pfm_bytes(array, little_endian))
    read = io.read_pfm(path)
    assert read.dtype == np.float32 and read.shape == shape
    np.testing.assert_array_equal(read, array)  # assert_array_equal treats nan == nan


@pytest.mark.parametrize("little_endian", [True, False])
@pytest.mark.parametrize("shape", [(6, 11), (4, 3, 3)])
def test_pfm_round_trip_and_layout(tmp_path, rng_np, little_endian, shape):
    array = _random(rng_np, shape)
    array[1, 2] = np.inf
    path = io.write_pfm(tmp_path / "d.pfm", array, little_endian=little_endian)
    assert path.read_bytes() == pfm_bytes(array, little_endian)
    np.testing.assert_array_equal(io.read_pfm(path), array)


def test_pfm_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        io.read_pfm(tmp_path / "missing.pfm")
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P6\n3 2\n255\n" + bytes(18))
    with pytest.raises(ValueError, match="not 'Pf' or 'PF'"):
        io.read_pfm(bad)
    bad.write_bytes(pfm_bytes(np.ones((4, 4)))[:-5])
    with pytest.raises(ValueError, match="truncated"):
        io.read_pfm(bad)
    bad.write_bytes(b"Pf\nfour 4\n-1.0\n")
    with pytest.raises(ValueError, match="malformed"):
        io.read_pfm(bad)
    bad.write_bytes(b"Pf" + bytes(range(128, 256)) * 4096)  # no whitespace: refused without scanning the file
    with pytest.raises(ValueError, match="unreadable header"):
        io.read_pfm(bad)
    bad.write_bytes(b"Pf\n4 4\n")
    with pytest.raises(ValueError, match="header ends after 3 of 4 fields"):
        io.read_pfm(bad)
    with pytest.raises(ValueError, match=r"\[H, W\] or \[H, W, 3\]"):
        io.write_pfm(tmp_path / "x.pfm", np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match="real numbers"):
        io.write_pfm(tmp_path / "x.pfm", np.zeros((2, 2), dtype=np.complex64))


@pytest.mark.parametrize("header", [b"Pf\n5 3 -1.0\n", b"Pf 5 3\n-1.0\n", b"Pf\r\n5 3\r\n-1.0\n", b"Pf\n5  3\n-1.0 "])
def test_pfm_reader_accepts_other_header_layouts(tmp_path, rng_np, header):
    """The fields are whitespace-separated; writers differ in where they break lines. The
    single byte after the scale ends the header, even when the data starts with a byte that
    looks like whitespace."""
    array = rng_np.standard_normal((3, 5)).astype("<f4")
    array[-1, 0] = np.frombuffer(b"\x20\x0a\x0d\x09", dtype="<f4")[0]  # the first data bytes: whitespace
    path = tmp_path / "d.pfm"
    path.write_bytes(header + np.flipud(array).tobytes())
    np.testing.assert_array_equal(io.read_pfm(path), array)


def test_kitti_png_reader_matches_the_format(tmp_path, rng_np):
    disp = rng_np.uniform(0.5, 200, size=(9, 17)).astype(np.float32)
    disp[rng_np.random(disp.shape) < 0.3] = 0
    path = write_png(tmp_path / "000000_10.png", kitti_png(disp))
    read = io.read_disparity_png(path)
    np.testing.assert_array_equal(read, kitti_png(disp).astype(np.float32) / 256)
    assert ((read == 0) == (disp == 0)).all()
    np.testing.assert_allclose(read[disp > 0], disp[disp > 0], atol=0.5 / 256 + 1e-6)


def test_kitti_png_round_trip(tmp_path, rng_np):
    disp = rng_np.uniform(0, 250, size=(8, 12)).astype(np.float32)
    disp[0, :4] = [0, -3, np.inf, np.nan]  # all invalid
    disp[1, 0] = 1e-4  # tiny but valid: must stay valid
    disp[1, 1] = 300.0  # beyond 65535 / 256: clipped
    path = io.write_disparity_png(tmp_path / "d.png", disp)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16
    read = io.read_disparity(path)
    assert (read[0, :4] == 0).all()
    assert read[1, 0] == 1 / 256 and read[1, 1] == 65535 / 256
    body = np.ones(disp.shape, bool)
    body[:2] = False
    np.testing.assert_allclose(read[body], disp[body], atol=0.5 / 256 + 1e-6)


def test_kitti_png_rejects_8_bit(tmp_path):
    path = write_png(tmp_path / "d.png", np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError, match="16-bit single-channel"):
        io.read_disparity_png(path)


def test_read_disparity_by_extension(tmp_path, rng_np):
    disp = rng_np.uniform(1, 9, size=(5, 6)).astype(np.float32)
    np.save(tmp_path / "d.npy", disp)
    np.savez(tmp_path / "d.npz", disparity=disp, other=disp * 2)
    np.savez(tmp_path / "one.npz", disp)
    np.savez(tmp_path / "two.npz", a=disp, b=disp)
    for name in ("d.npy", "d.npz", "one.npz"):
        np.testing.assert_array_equal(io.read_disparity(tmp_path / name), disp)
    with pytest.raises(ValueError, match="name the disparity"):
        io.read_disparity(tmp_path / "two.npz")
    with pytest.raises(ValueError, match="unknown disparity format"):
        io.read_disparity(tmp_path / "d.exr")
    for suffix in (".pfm", ".png", ".tiff", ".npy"):
        path = io.write_disparity(tmp_path / f"w{suffix}", disp)
        np.testing.assert_allclose(io.read_disparity(path), disp, atol=1 / 512)


def test_read_disparity_tiff(tmp_path, rng_np):
    disp = rng_np.uniform(0, 200, size=(7, 5)).astype(np.float32)
    disp[2, 3] = np.inf  # no data, kept as stored
    cv2.imwrite(str(tmp_path / "f.tif"), disp)
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "f.tif"), disp)
    np.testing.assert_array_equal(io.read_disparity(io.write_disparity(tmp_path / "w.tiff", disp[:, ::2])), disp[:, ::2])
    counts = rng_np.integers(0, 65536, size=(7, 5), dtype=np.uint16)
    cv2.imwrite(str(tmp_path / "u.tiff"), counts)
    np.testing.assert_allclose(io.read_disparity(tmp_path / "u.tiff", png_scale=100.0), counts / 100.0, rtol=1e-6)
    cv2.imwrite(str(tmp_path / "rgb.tiff"), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="single-channel float or 16-bit TIFF"):
        io.read_disparity(tmp_path / "rgb.tiff")
    with pytest.raises(FileNotFoundError):
        io.read_disparity(tmp_path / "missing.tiff")


def test_read_image_conversions(tmp_path, rng_np):
    rgb = rng_np.integers(0, 256, size=(6, 7, 3), dtype=np.uint8)
    np.testing.assert_array_equal(io.read_image(write_png(tmp_path / "rgb.png", rgb)), rgb)
    gray = rng_np.integers(0, 256, size=(6, 7), dtype=np.uint8)
    read = io.read_image(write_png(tmp_path / "gray.png", gray))
    assert read.shape == (6, 7, 3) and (read == gray[..., None]).all()
    rgba = np.concatenate([rgb, np.full((6, 7, 1), 9, np.uint8)], axis=2)
    assert cv2.imwrite(str(tmp_path / "rgba.png"), rgba[..., [2, 1, 0, 3]])
    np.testing.assert_array_equal(io.read_image(tmp_path / "rgba.png"), rgb)
    wide = (gray.astype(np.uint16) * 257)
    np.testing.assert_array_equal(io.read_image(write_png(tmp_path / "g16.png", wide))[..., 0], gray)


def test_read_image_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="left image .*missing.png does not exist"):
        io.read_image(tmp_path / "missing.png", "left image")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="not a readable image"):
        io.read_image(tmp_path / "junk.png")
    with pytest.raises(ValueError, match="not a file"):
        io.read_image(tmp_path)
    a = write_png(tmp_path / "a.png", np.zeros((20, 30, 3), np.uint8))
    b = write_png(tmp_path / "b.png", np.zeros((20, 31, 3), np.uint8))
    with pytest.raises(ValueError, match="is 30x20 but right image .* is 31x20"):
        io.read_stereo_pair(a, b)
    small = write_png(tmp_path / "s.png", np.zeros((10, 30, 3), np.uint8))
    with pytest.raises(ValueError, match="at least 16"):
        io.read_stereo_pair(small, small)


MIDDLEBURY_CALIB = """cam0=[3997.684 0 1176.728; 0 3997.684 1011.728; 0 0 1]
cam1=[3997.684 0 1307.839; 0 3997.684 1011.728; 0 0 1]
doffs=131.111
baseline=193.001
width=2964
height=1988
ndisp=280
isint=0
vmin=31
vmax=257
dyavg=0.918
dymax=1.516
"""


def test_middlebury_calib_and_depth_units(tmp_path):
    path = tmp_path / "calib.txt"
    path.write_text(MIDDLEBURY_CALIB)
    calib = io.read_calibration(path)
    assert (calib.fx, calib.cx, calib.cy, calib.doffs) == (3997.684, 1176.728, 1011.728, 131.111)
    assert calib.baseline == pytest.approx(0.193001)  # millimetres in the file, metres here
    assert (calib.ndisp, calib.vmin, calib.vmax, calib.width, calib.height) == (280, 31.0, 257.0, 2964, 1988)
    disp = np.array([[100.0, 0.0, np.inf, -200.0]], np.float32)
    depth = io.disparity_to_depth(disp, calib)
    # Z = baseline * f / (d + doffs): 193.001 mm * 3997.684 / 231.111 = 3338.5 mm
    assert depth[0, 0] == pytest.approx(193.001 * 3997.684 / 231.111 / 1000, rel=1e-6)
    assert np.isnan(depth[0, 1:]).all()
    half = calib.scaled(0.5)
    assert (half.fx, half.doffs, half.ndisp, half.baseline) == (calib.fx / 2, calib.doffs / 2, 140, calib.baseline)
    assert (half.width, half.height) == (1482, 994)
    half.check_image_size(994, 1482, path)
    with pytest.raises(ValueError, match="is for 1482x994 images, the image is 1482x993"):
        half.check_image_size(993, 1482, path)
    dataclasses.replace(half, height=None).check_image_size(993, 1482, path)  # only the sizes the file states
    with pytest.raises(ValueError, match="is for 1482xNone images"):
        dataclasses.replace(half, height=None).check_image_size(994, 1481, path)
    # Disparity halves with the image, so depth is unchanged.
    assert io.disparity_to_depth(disp / 2, half)[0, 0] == pytest.approx(depth[0, 0], rel=1e-6)


def test_eth3d_calib_without_doffs_and_k_txt(tmp_path):
    eth = tmp_path / "calib.txt"
    eth.write_text("cam0=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\n"
                   "cam1=[541.764 0 553.869; 0 541.764 232.396; 0 0 1]\nwidth=941\nheight=490\nbaseline=55.0604\n")
    calib = io.read_calibration(eth)
    assert calib.doffs == 0 and calib.baseline == pytest.approx(0.0550604)
    k = tmp_path / "K.txt"
    k.write_text("754.668 0.0 489.379 0.0 754.668 265.162 0.0 0.0 1.0\n0.063\n")
    calib = io.read_calibration(k)
    assert (calib.fx, calib.cx, calib.cy, calib.baseline, calib.doffs) == (754.668, 489.379, 265.162, 0.063, 0.0)
    k.write_text("1 2 3\n")
    with pytest.raises(ValueError, match="not a K.txt"):
        io.read_calibration(k)
    with pytest.raises(FileNotFoundError):
        io.read_calibration(tmp_path / "none.txt")


def test_points_and_ply_round_trip(tmp_path):
    calib = io.Calibration(fx=100.0, fy=100.0, cx=2.0, cy=1.0, baseline=0.5)
    disp = np.full((3, 5), 10.0, np.float32)
    disp[0, 0] = 0  # no depth
    depth = io.disparity_to_depth(disp, calib)
    assert depth[1, 1] == pytest.approx(5.0)  # 0.5 m * 100 px / 10 px
    mask = np.ones(disp.shape, bool)
    mask[2, 4] = False
    points, pixels = io.depth_to_points(depth, calib, mask)
    assert len(points) == 13
    row, col = 2, 3
    index = np.flatnonzero((pixels[:, 0] == row) & (pixels[:, 1] == col))[0]
    np.testing.assert_allclose(points[index], [(col - 2) * 5 / 100, (row - 1) * 5 / 100, 5.0], rtol=1e-6)
    colors = np.arange(39, dtype=np.uint8).reshape(13, 3)
    path = io.write_ply(tmp_path / "c.ply", points, colors)
    assert path.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 13\n")
    read_points, read_colors = io.read_ply(path)
    np.testing.assert_array_equal(read_points, points)
    np.testing.assert_array_equal(read_colors, colors)
    with pytest.raises(TypeError, match="colors must be uint8 RGB"):
        io.write_ply(tmp_path / "f.ply", points, colors / 255.0)


def test_read_ply_refuses_what_is_not_a_whole_ply(tmp_path):
    """A text file, a binary file, a cut header and cut vertices: each a ValueError (reading
    past the end once looped forever)."""
    whole = io.write_ply(tmp_path / "whole.ply", np.zeros((4, 3), np.float32), np.zeros((4, 3), np.uint8)).read_bytes()
    header_end = whole.index(b"end_header")
    cases = {"text": (b"hello\nworld\n", "is not a PLY file"),
             "binary": (b"\x89PNG\r\n\x1a\n" + bytes(range(256)), "is not a PLY file"),
             "header": (whole[:header_end - 5], "header ends before end_header"),
             "count": (whole.replace(b"element vertex 4", b"element vertex x"), "no readable vertex count"),
             "vertices": (whole[:-7], "holds 53 bytes of vertices, its header 4 vertices of 15 bytes")}
    for name, (content, message) in cases.items():
        (tmp_path / f"{name}.ply").write_bytes(content)
        with pytest.raises(ValueError, match=message):
            io.read_ply(tmp_path / f"{name}.ply")


def test_writers_refuse_what_they_would_write_wrongly(tmp_path, rng_np):
    """RGBA images keep their channel order; float images and disparity maps that are not
    [H, W] are refused (they were written as files the readers then refused, or mangled)."""
    rgba = rng_np.integers(0, 256, (5, 7, 4), dtype=np.uint8)
    io.write_image(tmp_path / "rgba.png", rgba)
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "rgba.png"), cv2.IMREAD_UNCHANGED)[..., [2, 1, 0, 3]], rgba)
    with pytest.raises(TypeError, match="uint8 or uint16 pixels, got float64"):
        io.write_image(tmp_path / "f.png", rgba / 255.0)
    with pytest.raises(ValueError, match=r"\[H, W\], \[H, W, 3\] or \[H, W, 4\] images, got shape \(5, 7, 2\)"):
        io.write_image(tmp_path / "two.png", rgba[..., :2])
    disp = rng_np.uniform(1, 100, (5, 7)).astype(np.float32)
    io.write_disparity(tmp_path / "one.png", disp[..., None])
    np.testing.assert_array_equal(io.read_disparity(tmp_path / "one.png"), np.round(disp * 256) / 256)
    for suffix in (".png", ".pfm", ".npy", ".tiff"):
        for bad in (np.stack([disp] * 3, -1), disp[None].repeat(2, 0)):
            with pytest.raises(ValueError, match="a disparity map must have shape \\[H, W\\]"):
                io.write_disparity(tmp_path / f"bad{suffix}", bad)
    with pytest.raises(ValueError, match="a disparity map must have shape"):
        io.write_disparity_png(tmp_path / "bad.png", disp[None].repeat(2, 0))
    assert not list(tmp_path.glob("bad*"))
