"""Metrics, the SGBM baseline and the colour images."""
import numpy as np
import pytest

from aauformer import metrics, viz
from aauformer.sgbm import SGBMParams, fill_row_holes, sgbm_disparity


def test_disparity_errors_by_hand():
    gt = np.array([[10.0, 10.0, 10.0, 100.0, 20.0, np.inf, 0.0, 5.0]])
    pred = gt + np.array([[0.5, 1.5, 2.5, 3.5, 10.0, 0.0, 1.0, np.nan]])
    # Scored: the first five (inf/0 GT: no GT; NaN prediction: not predicted, counted in density).
    e = np.array([0.5, 1.5, 2.5, 3.5, 10.0])
    result = metrics.disparity_errors(pred, gt)
    assert result["pixels"] == 5 and result["density"] == pytest.approx(100 * 5 / 6)
    assert result["epe"] == pytest.approx(e.mean())
    assert (result["bad1"], result["bad2"], result["bad3"]) == pytest.approx((80.0, 60.0, 40.0))
    assert result["d1"] == pytest.approx(20.0)  # 3.5 px on 100 px is within 5 %; 10 px on 20 px is not
    masked = metrics.disparity_errors(pred, gt, mask=np.array([[1, 1, 0, 0, 0, 0, 0, 0]], bool))
    assert masked["pixels"] == 2 and masked["epe"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.disparity_errors(pred[:, :3], gt)


def test_occlusion_iou():
    gt = np.array([1, 1, 0, 0, 1], bool)
    prob = np.array([0.9, 0.2, 0.7, 0.1, 0.6])
    assert metrics.occlusion_iou(prob, gt) == pytest.approx(2 / 4)
    assert metrics.occlusion_iou(prob, gt, mask=np.array([1, 1, 0, 1, 1], bool)) == pytest.approx(2 / 3)
    assert np.isnan(metrics.occlusion_iou(np.zeros(3), np.zeros(3, bool)))


def test_accumulator_mean_over_images_and_pooled():
    acc = metrics.MetricAccumulator()
    gt_a, gt_b = np.full((1, 2), 10.0), np.full((1, 8), 10.0)
    acc.add("a", gt_a + 4.0, gt_a, {"all": None}, np.array([[0.9, 0.1]]), np.array([[1, 1]], bool))
    acc.add("b", gt_b, gt_b, {"all": None}, np.zeros((1, 8)), np.zeros((1, 8), bool))
    summary = acc.summary()
    assert summary["all"]["mean"]["epe"] == pytest.approx(2.0)  # (4 + 0) / 2 images
    assert summary["all"]["pooled"]["epe"] == pytest.approx(8.0 / 10)  # 8 px of error over 10 pixels
    assert summary["all"]["mean"]["bad3"] == pytest.approx(50.0)
    assert summary["all"]["pooled"]["bad3"] == pytest.approx(20.0)
    assert summary["occ_iou"]["mean"] == pytest.approx(0.5)  # image b has an empty union: skipped
    assert summary["occ_iou"]["pooled"] == pytest.approx(0.5)
    assert [r["name"] for r in acc.images] == ["a", "b"]


def test_fill_row_holes():
    nan = np.nan
    disp = np.array([[nan, nan, 3.0, nan, 5.0, nan], [nan] * 6, [1.0, 2.0, nan, nan, nan, nan]], np.float32)
    np.testing.assert_array_equal(fill_row_holes(disp), [[3, 3, 3, 3, 5, 5], [0] * 6, [1, 2, 2, 2, 2, 2]])


def test_sgbm_recovers_a_constant_shift(rng):
    """A random texture shifted by 9 px: SGBM finds 9 px on the pixels it keeps."""
    texture = np.random.default_rng(rng.initial_seed()).integers(0, 256, size=(60, 140, 3)).astype(np.uint8)
    left, right = texture[:, 11:131], texture[:, 20:140]  # left(x) = right(x - 9)
    disp = sgbm_disparity(left, right, SGBMParams(num_disparities=16, block_size=5))
    own = metrics.disparity_errors(disp, np.full(disp.shape, 9.0))
    assert own["density"] > 60 and own["epe"] < 0.25
    assert np.isnan(disp[:, :16]).all()  # the leftmost numDisparities columns never get a value
    with pytest.raises(ValueError, match="multiple of 16"):
        SGBMParams(num_disparities=40)
    with pytest.raises(ValueError, match="odd"):
        SGBMParams(block_size=4)


def test_sgbm_on_the_motorcycle_matches_the_reference_measurement():
    """The numbers of shared/reference/stereo-ecosystem.md §5 (OpenCV 5.1, SGBM 3WAY bs3 nd64)."""
    skimage_data = pytest.importorskip("skimage.data")
    left, right, gt = skimage_data.stereo_motorcycle()
    raw = sgbm_disparity(left, right, SGBMParams(num_disparities=64, block_size=3))
    own, dense = metrics.disparity_errors(raw, gt), metrics.disparity_errors(fill_row_holes(raw), gt)
    assert own["density"] == pytest.approx(86.5, abs=1.0) and own["epe"] == pytest.approx(0.94, abs=0.1)
    assert dense["epe"] == pytest.approx(1.54, abs=0.1) and dense["bad3"] == pytest.approx(8.4, abs=0.5)


def test_colorize_disparity():
    disp = np.array([[0.0, np.nan, 1e-3, 5.0, 10.0, 20.0]], np.float32)
    for cmap in viz.COLORMAPS:
        rgb = viz.colorize_disparity(disp, 10.0, cmap)
        assert rgb.shape == (1, 6, 3) and rgb.dtype == np.uint8
        assert (rgb[0, :2] == 0).all()  # invalid: black
        np.testing.assert_array_equal(rgb[0, 4], rgb[0, 5])  # clipped at max_disp
    kitti = viz.colorize_disparity(disp, 10.0, "kitti")
    assert (kitti[0, 4] == 255).all()  # the KITTI map ends in white
    assert kitti[0, 2].max() <= 1  # and starts in black
    with pytest.raises(ValueError, match="colormap must be one of"):
        viz.colorize_disparity(disp, 10.0, "rainbow")


def test_error_image_bins():
    gt = np.full((1, 5), 20.0)
    pred = gt + np.array([[0.0, 2.999, 3.5, 100.0, 1.0]])
    mask = np.array([[1, 1, 1, 1, 0]], bool)
    rgb = viz.error_image(pred, gt, mask)
    np.testing.assert_array_equal(rgb[0, 0], viz.ERROR_COLORS[0])  # exact
    np.testing.assert_array_equal(rgb[0, 1], viz.ERROR_COLORS[4])  # just within 3 px: last blue bin
    np.testing.assert_array_equal(rgb[0, 2], viz.ERROR_COLORS[5])  # 3.5 px and 17.5 %: first warm bin
    np.testing.assert_array_equal(rgb[0, 3], viz.ERROR_COLORS[-1])
    assert (rgb[0, 4] == 0).all()
