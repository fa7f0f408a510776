"""Data set loaders on tiny trees in the real on-disk layouts, augmentations, synthetic data set."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from aauformer import data
from aauformer.cli import main
from aauformer.loss import occlusion_from_disparity
from tests.stereo_files import TINY, kitti_png, pair, sintel_png, sparse, write_pfm, write_png


def out_of_frame(disp, valid):
    x = np.arange(disp.shape[1])[None, :]
    return valid & (x - disp < 0)


def derived_occlusion(disp, disp_right=None):
    right = None if disp_right is None else torch.from_numpy(np.asarray(disp_right, np.float32))
    return occlusion_from_disparity(torch.from_numpy(np.asarray(disp, np.float32)), right).numpy()


def check_sample(sample, left, right, disp, valid, occ, name):
    """The loader's sample equals what was written (images as float, disparity 0 where invalid)."""
    assert sample["name"] == name
    assert sample["left"].shape == (3, *disp.shape) and sample["left"].dtype == torch.float32
    np.testing.assert_array_equal(sample["left"].permute(1, 2, 0).numpy(), left)
    np.testing.assert_array_equal(sample["right"].permute(1, 2, 0).numpy(), right)
    np.testing.assert_array_equal(sample["valid"].numpy(), valid)
    np.testing.assert_allclose(sample["disp"].numpy(), np.where(valid, disp, 0), rtol=0, atol=1e-6)
    np.testing.assert_array_equal(sample["occ"].numpy(), occ | out_of_frame(np.where(valid, disp, 0), valid))


def test_flyingthings3d(tmp_path):
    scenes = [("A", "0000", "0006"), ("A", "0000", "0007"), ("B", "0001", "0006")]
    written = {}
    for i, (letter, seq, frame) in enumerate(scenes):
        p = pair(i)
        frames = tmp_path / "frames_cleanpass" / "TRAIN" / letter / seq
        write_png(frames / "left" / f"{frame}.png", p["left"])
        write_png(frames / "right" / f"{frame}.png", p["right"])
        disp = tmp_path / "disparity" / "TRAIN" / letter / seq
        write_pfm(disp / "left" / f"{frame}.pfm", p["disp_left"], little_endian=False)
        write_pfm(disp / "right" / f"{frame}.pfm", -p["disp_right"])  # stored signed: the loader takes abs
        written[f"{letter}_{seq}_{frame}"] = p
    ds = data.FlyingThings3D(tmp_path, "train")
    assert len(ds) == 3
    for i, name in enumerate(sorted(written)):
        p = written[name]
        valid = np.ones(p["disp_left"].shape, bool)
        check_sample(ds[i], p["left"], p["right"], p["disp_left"], valid,
                     derived_occlusion(p["disp_left"], p["disp_right"]), name)
    with pytest.raises(ValueError, match="no samples found under .*frames_finalpass"):
        data.build_dataset("things_final", tmp_path, train=True)
    (tmp_path / "frames_cleanpass").rename(tmp_path / "frames_finalpass")
    assert len(data.build_dataset("things_final", tmp_path, train=True)) == 3


def test_sceneflow_joins_flyingthings_monkaa_and_driving(tmp_path):
    """torchvision's layout: FlyingThings3D (TRAIN/TEST), Monkaa (<scene>) and Driving
    (<focal>/<direction>/<speed>) under one root, each with frames_*pass and disparity."""
    parts = {"FlyingThings3D": [("TRAIN", "A", "0000"), ("TEST", "A", "0001")],
             "Monkaa": [("eating_x2",), ("flower_storm_x2",)],
             "Driving": [("15mm_focallength", "scene_forwards", "fast")]}
    written, seed = {}, 30
    for part, paths in parts.items():
        for path in paths:
            p = pair(seed)
            seed += 1
            frames = tmp_path / part / "frames_cleanpass" / Path(*path)
            write_png(frames / "left" / "0006.png", p["left"])
            write_png(frames / "right" / "0006.png", p["right"])
            write_pfm(tmp_path / part / "disparity" / Path(*path) / "left" / "0006.pfm", p["disp_left"])
            write_pfm(tmp_path / part / "disparity" / Path(*path) / "right" / "0006.pfm", p["disp_right"])
            split = path[0] if part == "FlyingThings3D" else "TRAIN"
            written.setdefault(split, []).append(("_".join((*path[part == "FlyingThings3D":], "0006")), p))
    train = data.build_dataset("sceneflow", tmp_path, train=True)
    test = data.build_dataset("sceneflow", tmp_path, train=False)
    assert [len(train), len(test)] == [4, 1]
    for ds, split in ((train, "TRAIN"), (test, "TEST")):
        for i, (name, p) in enumerate(written[split]):
            valid = np.ones(p["disp_left"].shape, bool)
            check_sample(ds[i], p["left"], p["right"], p["disp_left"], valid,
                         derived_occlusion(p["disp_left"], p["disp_right"]), name)
    swapped = data.build_dataset("sceneflow", tmp_path, train=True, transform=data.ViewSwap(prob=1.0))[3]
    np.testing.assert_allclose(swapped["disp"].numpy(), written["TRAIN"][3][1]["disp_right"][:, ::-1])
    (tmp_path / "FlyingThings3D" / "frames_cleanpass").rename(tmp_path / "FlyingThings3D" / "frames_finalpass")
    assert len(data.build_dataset("sceneflow_final", tmp_path, train=False)) == 1
    with pytest.raises(ValueError, match="no samples found under .*Monkaa.*frames_finalpass"):
        data.build_dataset("sceneflow_final", tmp_path, train=True)


def test_flyingthings3d_subset_ships_occlusion(tmp_path):
    for split, seeds in (("train", (0, 1)), ("val", (2,))):
        for n, seed in enumerate(seeds):
            p = pair(seed)
            base = tmp_path / split
            write_png(base / "image_clean" / "left" / f"{n:07d}.png", p["left"])
            write_png(base / "image_clean" / "right" / f"{n:07d}.png", p["right"])
            write_pfm(base / "disparity" / "left" / f"{n:07d}.pfm", p["disp_left"])
            write_png(base / "disparity_occlusions" / "left" / f"{n:07d}.png", p["occ_left"].astype(np.uint8) * 255)
    ds = data.build_dataset("things_subset", tmp_path, train=False)
    assert len(ds) == 1
    p = pair(2)
    check_sample(ds[0], p["left"], p["right"], p["disp_left"], np.ones(p["disp_left"].shape, bool), p["occ_left"],
                 "0000000")
    assert len(data.build_dataset("things_subset", tmp_path, train=True)) == 2
    for split in ("train", "val"):
        (tmp_path / split / "image_clean").rename(tmp_path / split / "image_final")
    assert len(data.build_dataset("things_subset_final", tmp_path, train=True)) == 2


def test_existing_files_with_glob_characters_are_files_not_patterns(tmp_path):
    literal = tmp_path / "left[1].png"
    write_png(literal, pair(0)["left"])
    write_png(tmp_path / "left1.png", pair(1)["left"])
    assert data.expand_paths(str(literal)) == [literal]
    assert data.expand_paths(str(tmp_path / "left[1].png").replace("[1]", "[0-9]")) == [tmp_path / "left1.png"]


def write_kitti(root, year, seed):
    """Two KITTI training pairs (plus the second frames and a testing split, which are not
    samples); returns (pair, quantised disparity, valid, occluded, name) per sample."""
    left_dir, right_dir, occ_dir, noc_dir = (("image_2", "image_3", "disp_occ_0", "disp_noc_0") if year == 2015
                                             else ("colored_0", "colored_1", "disp_occ", "disp_noc"))
    expected = []
    for n in range(2):
        p = pair(seed + n)
        name = f"{n:06d}_10"
        base = root / "training"
        write_png(base / left_dir / f"{name}.png", p["left"])
        write_png(base / left_dir / f"{n:06d}_11.png", p["left"])  # the second frame: not a sample
        write_png(base / right_dir / f"{name}.png", p["right"])
        disp = sparse(p["disp_left"], seed + n)
        write_png(base / occ_dir / f"{name}.png", kitti_png(disp))
        write_png(base / noc_dir / f"{name}.png", kitti_png(np.where(p["occ_left"], 0, disp)))
        quantised = kitti_png(disp).astype(np.float32) / 256
        valid = quantised > 0
        expected.append((p, quantised, valid, valid & p["occ_left"], name))
        write_png(root / "testing" / left_dir / f"{name}.png", p["left"])
        write_png(root / "testing" / right_dir / f"{name}.png", p["right"])
    return expected


@pytest.mark.parametrize("year", [2015, 2012])
def test_kitti(tmp_path, year):
    expected = write_kitti(tmp_path, year, 10)
    ds = data.build_dataset(f"kitti{year % 100}", tmp_path, train=True)
    assert len(ds) == 2
    for i, (p, disp, valid, occ, name) in enumerate(expected):
        check_sample(ds[i], p["left"], p["right"], disp, valid, occ, name)
    test = (data.Kitti2015 if year == 2015 else data.Kitti2012)(tmp_path, "testing")
    sample = test[1]
    assert not sample["valid"].any() and not sample["occ"].any() and (sample["disp"] == 0).all()


def test_kitti_2012_and_2015_together_keep_their_names_apart(tmp_path):
    expected = [(year, e) for year in (2012, 2015) for e in write_kitti(tmp_path / f"KITTI{year}", year, year)]
    ds = data.build_dataset("kitti", tmp_path, train=True)
    assert len(ds) == 4
    for i, (year, (p, disp, valid, occ, name)) in enumerate(expected):
        check_sample(ds[i], p["left"], p["right"], disp, valid, occ, f"kitti{year % 100}_{name}")
    assert len(data.build_dataset("kitti", tmp_path, train=False, split="testing")) == 4
    with pytest.raises(ValueError, match="2 name prefixes for 1 parts"):
        data.StereoConcat([ds], prefixes=("a", "b"))


def test_pairs_with_ground_truth_counts_through_subsets_and_concatenations(tmp_path):
    """Files with a disparity map count, synthetic pairs always do; concatenations and subsets
    of those are counted through; a set of another kind is None (not checked)."""
    write_kitti(tmp_path, 2015, 10)  # two training pairs with ground truth, two testing pairs without
    training, testing = data.Kitti2015(tmp_path, "training"), data.Kitti2015(tmp_path, "testing")
    synthetic = data.SyntheticStereo(3)
    mixed = data.StereoConcat([testing, data.StereoSubset(data.StereoConcat([training, synthetic]), [1, 2, 4])])
    assert [data.pairs_with_ground_truth(d) for d in (training, testing, synthetic, mixed)] == [2, 0, 3, 3]
    assert data.pairs_with_ground_truth(mixed, 3) == 1 and data.pairs_with_ground_truth(mixed, 2) == 0
    assert data.pairs_with_ground_truth(data.StereoSubset(testing, [1])) == 0

    class Procedural(data.StereoDataset):
        def __len__(self):
            return 1

    assert data.pairs_with_ground_truth(Procedural()) is None
    assert data.pairs_with_ground_truth(data.StereoConcat([training, Procedural()])) is None


@pytest.mark.parametrize("image_pass", ["final", "clean"])
def test_sintel_decodes_rgb_disparity_and_joins_both_masks(tmp_path, image_pass):
    base = tmp_path / "training"
    expected = []
    for n, scene in enumerate(("alley_1", "bamboo_2")):
        p = pair(20 + n)
        write_png(base / f"{image_pass}_left" / scene / "frame_0001.png", p["left"])
        write_png(base / f"{image_pass}_right" / scene / "frame_0001.png", p["right"])
        disp = p["disp_left"] + 130.3  # past 4 · 2⁶ = 256: every byte carries part of it
        write_png(base / "disparities" / scene / "frame_0001.png", sintel_png(disp))
        occluded = p["occ_left"]
        leaving = np.zeros_like(occluded)
        leaving[:, :3] = True  # Sintel's own out-of-frame mask, not derived here
        write_png(base / "occlusions" / scene / "frame_0001.png", occluded.astype(np.uint8) * 255)
        write_png(base / "outofframe" / scene / "frame_0001.png", leaving.astype(np.uint8) * 255)
        expected.append((p, disp, occluded | leaving, f"{scene}_frame_0001"))
    ds = data.build_dataset("sintel" if image_pass == "final" else "sintel_clean", tmp_path, train=True)
    assert len(ds) == 2
    for sample, (p, disp, occ, name) in zip((ds[0], ds[1]), expected):
        valid = np.ones(disp.shape, bool)
        assert np.abs(sample["disp"].numpy() - disp).max() <= 2**-14 + 1e-5  # the encoding truncates
        check_sample(sample, p["left"], p["right"], sample["disp"].numpy(), valid, occ, name)
    with pytest.raises(ValueError, match="not an 8-bit RGB Sintel disparity PNG"):
        ds.read_disparity(write_png(tmp_path / "gray.png", np.zeros((4, 4), np.uint16)))


def middlebury_gt(p, seed):
    """disp0GT with inf holes and mask0nocc (255 matched, 128 occluded, 0 no GT)."""
    disp = sparse(p["disp_left"], seed)
    disp[disp == 0] = np.inf
    mask = np.where(p["occ_left"], 128, 255).astype(np.uint8)
    mask[~np.isfinite(disp)] = 0
    return disp, mask


def test_middeval3(tmp_path):
    scenes = ["Adirondack", "Jadeplant"]
    expected = {}
    for i, scene in enumerate(scenes):
        p = pair(20 + i)
        folder = tmp_path / "trainingH" / scene
        write_png(folder / "im0.png", p["left"])
        write_png(folder / "im1.png", p["right"])
        (folder / "calib.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\nbaseline=1\n")
        disp, mask = middlebury_gt(p, i)
        write_pfm(folder / "disp0GT.pfm", disp)
        write_png(folder / "mask0nocc.png", mask)
        expected[scene] = (p, disp, mask)
    ds = data.build_dataset("middlebury_H", tmp_path, train=False)
    for i, scene in enumerate(scenes):
        p, disp, mask = expected[scene]
        valid = np.isfinite(disp) & (mask != 0)
        check_sample(ds[i], p["left"], p["right"], disp, valid, valid & (mask == 128), scene)
    with pytest.raises(ValueError, match="no samples found under .*trainingQ"):
        data.build_dataset("middlebury_Q", tmp_path, train=False)


def test_middlebury2014_derives_occlusion_from_both_views(tmp_path):
    p = pair(30)
    folder = tmp_path / "Motorcycle-perfect"
    write_png(folder / "im0.png", p["left"])
    write_png(folder / "im1.png", p["right"])
    write_png(folder / "im1E.png", 255 - p["right"])
    disp = p["disp_left"].copy()
    disp[:3, :5] = np.inf
    write_pfm(folder / "disp0.pfm", disp)
    write_pfm(folder / "disp1.pfm", p["disp_right"])
    valid = np.isfinite(disp)
    occ = derived_occlusion(np.where(valid, disp, 0), p["disp_right"])
    check_sample(data.Middlebury2014(tmp_path)[0], p["left"], p["right"], disp, valid, occ, "Motorcycle-perfect")
    exposure = data.Middlebury2014(tmp_path, right_image="im1E.png")[0]
    np.testing.assert_array_equal(exposure["right"].permute(1, 2, 0).numpy(), 255 - p["right"])


def test_eth3d_gray_images_and_separate_gt(tmp_path):
    p = pair(40)
    gray_left, gray_right = p["left"][..., 0], p["right"][..., 0]
    write_png(tmp_path / "two_view_training" / "delivery_area_1l" / "im0.png", gray_left)
    write_png(tmp_path / "two_view_training" / "delivery_area_1l" / "im1.png", gray_right)
    disp, mask = middlebury_gt(p, 4)
    write_pfm(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "disp0GT.pfm", disp)
    write_png(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "mask0nocc.png", mask)
    valid = np.isfinite(disp) & (mask != 0)
    check_sample(data.build_dataset("eth3d", tmp_path, train=True)[0], np.repeat(gray_left[..., None], 3, 2),
                 np.repeat(gray_right[..., None], 3, 2), disp, valid, valid & (mask == 128), "delivery_area_1l")
    # A mask that marks occluded pixels 0 instead of 128: as in ETH3D's evaluator, every finite GT
    # pixel is scored ("all") and only 255 counts as not occluded.
    binary = np.where(mask == 255, 255, 0).astype(np.uint8)
    write_png(tmp_path / "two_view_training_gt" / "delivery_area_1l" / "mask0nocc.png", binary)
    valid = np.isfinite(disp)
    check_sample(data.ETH3D(tmp_path)[0], np.repeat(gray_left[..., None], 3, 2), np.repeat(gray_right[..., None], 3, 2),
                 disp, valid, valid & (mask != 255), "delivery_area_1l")


def test_folder_and_file_list(tmp_path):
    pairs = [pair(50 + i) for i in range(3)]
    (tmp_path / "disparity").mkdir()
    for i, p in enumerate(pairs):
        write_png(tmp_path / "left" / f"frame{i}.png", p["left"])
        write_png(tmp_path / "right" / f"frame{i}.png", p["right"])
        np.save(tmp_path / "disparity" / f"frame{i}.npy", p["disp_left"])
        write_png(tmp_path / "occlusion" / f"frame{i}.png", p["occ_left"].astype(np.uint8))
    full = np.ones(pairs[0]["disp_left"].shape, bool)
    ds = data.build_dataset("folder", tmp_path, train=True)
    for i, p in enumerate(pairs):
        check_sample(ds[i], p["left"], p["right"], p["disp_left"], full, p["occ_left"], f"frame{i}")
    listing = tmp_path / "list.txt"
    listing.write_text("# left right disparity\nleft/frame2.png right/frame2.png disparity/frame2.npy\n"
                       "left/frame0.png right/frame0.png disparity/frame0.npy\n")
    ds = data.build_dataset("folder", listing, train=True)
    assert [s["name"] for s in ds] == ["frame2", "frame0"]
    check_sample(ds[0], pairs[2]["left"], pairs[2]["right"], pairs[2]["disp_left"], full,
                 derived_occlusion(pairs[2]["disp_left"]), "frame2")
    (tmp_path / "tiff").mkdir()
    for i, p in enumerate(pairs):  # float TIFF disparities, as in STTR's SCARED layout
        cv2.imwrite(str(tmp_path / "tiff" / f"frame{i}.tiff"), p["disp_left"])
    tiffs = data.FolderStereo(tmp_path / "left", tmp_path / "right", tmp_path / "tiff")
    check_sample(tiffs[1], pairs[1]["left"], pairs[1]["right"], pairs[1]["disp_left"], full,
                 derived_occlusion(pairs[1]["disp_left"]), "frame1")
    globbed = data.FolderStereo(str(tmp_path / "left" / "*.png"), tmp_path / "right")
    assert len(globbed) == 3 and not globbed[0]["valid"].any()
    with pytest.raises(ValueError, match="3 left images but 2 disparity files"):
        data.FolderStereo(tmp_path / "left", tmp_path / "right", [tmp_path / "disparity" / f"frame{i}.npy" for i in (0, 1)])
    listing.write_text("left/frame0.png right/frame0.png a b c\n")
    with pytest.raises(ValueError, match="2 to 4 columns"):
        data.FolderStereo.from_list(listing)


def test_ground_truth_size_mismatch_is_reported(tmp_path):
    p = pair(60)
    write_png(tmp_path / "left" / "a.png", p["left"])
    write_png(tmp_path / "right" / "a.png", p["right"])
    (tmp_path / "disparity").mkdir()
    np.save(tmp_path / "disparity" / "a.npy", p["disp_left"][:, :-1])
    with pytest.raises(ValueError, match=r"a.npy is 39x24 but its images are 40x24"):
        data.build_dataset("folder", tmp_path, train=True)[0]


def test_build_dataset_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown data set 'kitti2099'"):
        data.build_dataset("kitti2099", tmp_path, train=True)
    with pytest.raises(ValueError, match="needs a root folder"):
        data.build_dataset("kitti15", None, train=True)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        data.build_dataset("kitti15", tmp_path / "nope", train=True)


def test_synthetic_dataset_is_exact_and_reproducible():
    ds = data.SyntheticStereo(4, TINY, seed=7)
    p = pair(9)
    check_sample(ds[2], p["left"], p["right"], p["disp_left"], np.ones(p["disp_left"].shape, bool), p["occ_left"],
                 "synthetic_000009")
    eval_ds = data.build_dataset("synthetic", train=False, synthetic=TINY, length=2, seed=7)
    assert not torch.equal(eval_ds[0]["left"], ds[0]["left"])  # evaluation pairs are not training pairs
    augmented = data.SyntheticStereo(4, TINY, seed=7, transform=data.sttr_augmentation(16, 24))
    a, b, c = augmented[(1, 123)], augmented[(1, 123)], augmented[(1, 124)]
    assert a["left"].shape == (3, 16, 24)
    assert all(torch.equal(a[k], b[k]) for k in ("left", "right", "disp", "valid", "occ"))
    assert not torch.equal(a["left"], c["left"])
    with pytest.raises(IndexError):
        ds[4]


def numpy_sample(seed=0):
    p = pair(seed)
    return {"left": p["left"].astype(np.float32), "right": p["right"].astype(np.float32), "disp": p["disp_left"],
            "valid": np.ones(p["disp_left"].shape, bool), "occ": p["occ_left"], "name": "s"}


def test_random_crop_keeps_views_aligned_and_marks_the_new_border():
    sample = numpy_sample(1)
    crop = data.RandomCrop(11, 17)(dict(sample), np.random.default_rng(3))
    replay = np.random.default_rng(3)
    top, left = replay.integers(0, 24 - 11 + 1), replay.integers(0, 40 - 17 + 1)
    window = (slice(top, top + 11), slice(left, left + 17))
    for key in ("left", "right", "disp", "valid"):
        np.testing.assert_array_equal(crop[key], sample[key][window])
    np.testing.assert_array_equal(crop["occ"], sample["occ"][window] | out_of_frame(crop["disp"], crop["valid"]))
    assert crop["occ"][:, 0].all()  # every disparity here is >= 1 px, so column 0 has no match


def test_random_crop_pads_small_images():
    sample = numpy_sample(2)
    crop = data.RandomCrop(30, 40)(dict(sample), np.random.default_rng(0))
    assert crop["left"].shape == (30, 40, 3)
    np.testing.assert_array_equal(crop["left"][:24], sample["left"])
    assert (crop["left"][24:] == 0).all() and not crop["valid"][24:].any() and not crop["occ"][24:].any()


def test_color_jitter_symmetric_and_asymmetric():
    sample = numpy_sample(3)
    sample["right"] = sample["left"].copy()
    same = data.ColorJitter(noise=0.0, asymmetric=0.0)(dict(sample), np.random.default_rng(0))
    np.testing.assert_array_equal(same["left"], same["right"])
    assert not np.array_equal(same["left"], sample["left"])
    assert same["left"].min() >= 0 and same["left"].max() <= 255
    differ = data.ColorJitter(noise=0.0, asymmetric=1.0)(dict(sample), np.random.default_rng(0))
    assert not np.array_equal(differ["left"], differ["right"])
    for key in ("disp", "valid", "occ"):
        np.testing.assert_array_equal(differ[key], sample[key])


def test_right_image_jitter_moves_only_the_right_view():
    sample = numpy_sample(4)
    moved = data.RightImageJitter(max_shift=1.5, max_rotation=0.2, prob=1.0)(dict(sample), np.random.default_rng(1))
    assert not np.array_equal(moved["right"], sample["right"])
    for key in ("left", "disp", "valid", "occ"):
        np.testing.assert_array_equal(moved[key], sample[key])
    still = data.RightImageJitter(max_shift=0.0, max_rotation=0.0, prob=1.0)(dict(sample), np.random.default_rng(1))
    np.testing.assert_allclose(still["right"], sample["right"], atol=1e-3)
    skipped = data.RightImageJitter(prob=0.0)(dict(sample), np.random.default_rng(1))
    assert skipped["right"] is sample["right"]


def test_view_swap_mirrors_both_views_and_takes_the_right_ground_truth():
    config = data.SyntheticConfig(height=40, width=72, min_disparity=2.0, max_disparity=12.0)
    swap = data.ViewSwap(prob=1.0)
    plain = data.SyntheticStereo(3, config)
    swapping = data.SyntheticStereo(3, config, transform=swap)
    assert not plain.right_view and swapping.right_view
    assert "disp_right" not in plain.load(0) and "disp_right" in plain.load(0, right_view=True)
    p = data.synthetic_pair(config, seed=1)
    sample = swapping[1]
    np.testing.assert_array_equal(sample["left"].permute(1, 2, 0).numpy(), p["right"][:, ::-1])
    np.testing.assert_array_equal(sample["right"].permute(1, 2, 0).numpy(), p["left"][:, ::-1])
    np.testing.assert_array_equal(sample["disp"].numpy(), p["disp_right"][:, ::-1])
    mirrored_occ = p["occ_right"][:, ::-1]
    x = np.arange(config.width)[None, :]
    assert not (mirrored_occ ^ (mirrored_occ | (x - p["disp_right"][:, ::-1] < 0))).any()  # ships out-of-frame
    np.testing.assert_array_equal(sample["occ"].numpy(), mirrored_occ)

    # Without a shipped right-view mask the occlusion is derived from both mirrored disparities:
    # it agrees with the exact mask, which it would not if a mirror or a sign were wrong.
    raw = swapping.load(1, right_view=True)
    derived = swap({k: v for k, v in raw.items() if k != "occ_right"}, np.random.default_rng(0))["occ"]
    assert (derived == mirrored_occ).mean() > 0.985 and (derived & mirrored_occ).sum() > 0.95 * mirrored_occ.sum()
    unmirrored = derived_occlusion(np.ascontiguousarray(p["disp_right"][:, ::-1]), p["disp_left"])
    assert (unmirrored == mirrored_occ).mean() < 0.9

    kept = data.ViewSwap(prob=0.0)(raw, np.random.default_rng(0))
    assert "disp_right" not in kept and "occ_right" not in kept
    np.testing.assert_array_equal(kept["left"], raw["left"])
    no_right = plain.load(1)
    assert data.ViewSwap(prob=1.0)(no_right, np.random.default_rng(0))["left"] is no_right["left"]
    assert data.sttr_augmentation(16, 32).needs_right_view
    # A subset's own transform decides: it swaps over a plain base.
    subset = data.StereoSubset(plain, [2, 1], transform=swap)[1]
    np.testing.assert_array_equal(subset["disp"].numpy(), p["disp_right"][:, ::-1])


def test_view_swap_reads_the_right_view_files(tmp_path):
    p = pair(3)
    base = tmp_path / "train"
    write_png(base / "image_clean" / "left" / "0000000.png", p["left"])
    write_png(base / "image_clean" / "right" / "0000000.png", p["right"])
    write_pfm(base / "disparity" / "left" / "0000000.pfm", p["disp_left"])
    write_pfm(base / "disparity" / "right" / "0000000.pfm", p["disp_right"])
    write_png(base / "disparity_occlusions" / "left" / "0000000.png", p["occ_left"].astype(np.uint8) * 255)
    write_png(base / "disparity_occlusions" / "right" / "0000000.png", p["occ_right"].astype(np.uint8) * 255)
    swapped = data.build_dataset("things_subset", tmp_path, train=True, transform=data.ViewSwap(prob=1.0))[0]
    np.testing.assert_array_equal(swapped["left"].permute(1, 2, 0).numpy(), p["right"][:, ::-1])
    np.testing.assert_allclose(swapped["disp"].numpy(), p["disp_right"][:, ::-1])
    np.testing.assert_array_equal(swapped["occ"].numpy(), p["occ_right"][:, ::-1])
    plain = data.build_dataset("things_subset", tmp_path, train=True)
    assert "disp_right" not in plain.load(0)
    # Without a view swap the right-view files are not even read (a broken one does not matter).
    (base / "disparity" / "right" / "0000000.pfm").write_bytes(b"broken")
    with pytest.raises(ValueError):
        data.build_dataset("things_subset", tmp_path, train=True, transform=data.ViewSwap())[0]
    swapping = data.build_dataset("things_subset", tmp_path, train=True, transform=data.ViewSwap())
    np.testing.assert_array_equal(data.StereoSubset(swapping, [0])[0]["disp"].numpy(), plain[0]["disp"].numpy())


SCARED_LAYOUTS = {"sttr": ("left", "right", "disparity", "occlusion", ".tiff"),  # STTR's release (README, sample_data)
                  "img": ("img_left", "img_right", "disp_left", "occ_left", ".pfm")}


def write_float_tiff(path: Path, disp: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), np.asarray(disp, np.float32))
    return path


def write_scared(base: Path, names, layout: str = "sttr", seed: int = 70, ground_truth: bool = True) -> dict:
    """SCARED pairs under ``base`` (a split folder); returns name -> (pair, disparity, mask)."""
    left_dir, right_dir, disp_dir, occ_dir, ext = SCARED_LAYOUTS[layout]
    written = {}
    for n, name in enumerate(names):
        p = pair(seed + n)
        write_png(base / left_dir / f"{name}.png", p["left"])
        write_png(base / right_dir / f"{name}.png", p["right"])
        disp = (p["disp_left"] + np.float32(0.1234567) * (n + 1)).astype(np.float32)  # not representable in 1/256
        disp[0, 5], disp[1, 6], disp[2, 7], disp[3, 8] = np.inf, np.nan, 0.0, -2.5  # no ground truth
        mask = np.where(p["occ_left"], 128, 0).astype(np.uint8)
        mask[10:14, 20:30] = 128   # a block the disparities would not call occluded: the mask is read
        mask[0, 5] = 128           # occluded but without ground truth: not in valid, so not in occ
        mask[20:22, 30:34] = 255   # STTR's test is == 128: other values are not occlusion
        if ground_truth:
            if ext == ".pfm":
                write_pfm(base / disp_dir / f"{name}.pfm", disp)
            else:
                write_float_tiff(base / disp_dir / f"{name}.tiff", disp)
            write_png(base / occ_dir / f"{name}.png", mask)
        written[name] = (p, disp, mask)
    return written


@pytest.mark.parametrize("layout", list(SCARED_LAYOUTS))
def test_scared_pairs_by_name_reads_disparity_exactly_and_128_as_occluded(tmp_path, layout):
    # natural order, as STTR's natsorted: ..._data2 before ..._data10 (plain sorting puts 10 first)
    names = [f"dataset_1_keyframe_2_frame_data{n}" for n in (10, 2, 1)]
    written = write_scared(tmp_path / "train", names, layout)
    test_split = write_scared(tmp_path / "test", ["dataset_8_keyframe_0_frame_data0"], layout, seed=80,
                              ground_truth=False)
    ds = data.build_dataset("scared", tmp_path, train=True)
    assert isinstance(ds, data.Scared)
    order = [names[2], names[1], names[0]]
    assert [s["name"] for s in ds] == order
    for sample, name in zip(ds, order):
        p, disp, mask = written[name]
        valid = np.isfinite(disp) & (disp > 0)
        assert valid.sum() == disp.size - 4
        np.testing.assert_array_equal(sample["valid"].numpy(), valid)
        np.testing.assert_array_equal(sample["disp"].numpy()[valid], disp[valid])  # bit-exact float32
        occ = valid & (mask == 128)
        check_sample(sample, p["left"], p["right"], disp, valid, occ, name)
        got_occ, got_valid = sample["occ"].numpy(), sample["valid"].numpy()
        assert got_occ[10:14, 20:30].all() and not got_occ[20:22, 30:34].any() and not got_occ[0, 5]
        # As for every data set, occluded pixels keep their ground truth ("all") and leave the
        # non-occluded mask that EPE/bad-3 are scored on ("noc" = valid & ~occ).
        assert got_valid[10:14, 20:30].all()
        assert not (got_valid & ~got_occ)[10:14, 20:30].any()
    # STTR scores SCARED's train/ (zero-shot), so that is the default evaluation split too
    assert [s["name"] for s in data.build_dataset("scared", tmp_path, train=False)] == order
    # a split without disparity/ and occlusion/: pairs without ground truth
    test = data.build_dataset("scared", tmp_path, train=False, split="test")
    assert len(test) == 1 and not test[0]["valid"].any() and not test[0]["occ"].any()
    (p, _, _), = test_split.values()
    np.testing.assert_array_equal(test[0]["left"].permute(1, 2, 0).numpy(), p["left"])
    # the root may be the split folder itself
    assert [s["name"] for s in data.build_dataset("scared", tmp_path / "train", train=True, split="test")] == order


def test_scared_trees_that_do_not_pair_up_are_refused(tmp_path):
    names = ["frame1", "frame2", "frame3"]
    base = tmp_path / "train"
    write_scared(base, names)
    assert len(data.build_dataset("scared", tmp_path, train=True)) == 3

    (base / "right" / "frame2.png").unlink()
    with pytest.raises(ValueError, match=r"do not pair up: 1 of 3 left images have no file in right/ \(frame2\)"):
        data.build_dataset("scared", tmp_path, train=True)
    write_png(base / "right" / "frame2.png", pair(0)["right"])

    write_float_tiff(base / "disparity" / "frame4.tiff", np.ones((24, 40), np.float32))
    (base / "disparity" / "frame1.tiff").unlink()
    with pytest.raises(ValueError, match=r"1 of 3 left images have no file in disparity/ \(frame1\); "
                                         r"1 files of disparity/ have no left image \(frame4\)"):
        data.build_dataset("scared", tmp_path, train=True)
    (base / "disparity" / "frame4.tiff").rename(base / "disparity" / "frame1.tiff")

    (base / "occlusion" / "frame3.png").rename(base / "occlusion" / "frame03.png")
    with pytest.raises(ValueError, match=r"no file in occlusion/ \(frame3\); 1 files of occlusion/ have no left "
                                         r"image \(frame03\)"):
        data.build_dataset("scared", tmp_path, train=True)
    (base / "occlusion" / "frame03.png").rename(base / "occlusion" / "frame3.png")

    write_pfm(base / "disparity" / "frame2.pfm", np.ones((24, 40), np.float32))
    with pytest.raises(ValueError, match=r"holds both frame2.pfm and frame2.tiff"):
        data.build_dataset("scared", tmp_path, train=True)
    (base / "disparity" / "frame2.pfm").unlink()

    write_float_tiff(base / "disparity" / "frame2.tiff", np.ones((24, 39), np.float32))
    with pytest.raises(ValueError, match=r"frame2.tiff is 39x24 but its images are 40x24"):
        data.build_dataset("scared", tmp_path, train=True)[1]

    (base / "img_left").mkdir()
    with pytest.raises(ValueError, match=r"holds both left/ and img_left/"):
        data.build_dataset("scared", tmp_path, train=True)
    (base / "img_left").rmdir()

    (base / "right").rename(base / "elsewhere")
    with pytest.raises(ValueError, match=r"right does not exist: .*left holds 3 left images"):
        data.build_dataset("scared", tmp_path, train=True)

    with pytest.raises(ValueError, match=r"Scared: no samples found under .*test \(no left/ or img_left/ folder\)"):
        data.build_dataset("scared", tmp_path, train=False, split="test")
    (tmp_path / "empty" / "train" / "left").mkdir(parents=True)
    with pytest.raises(ValueError, match=r"Scared: no samples found in .*empty.train.left"):
        data.build_dataset("scared", tmp_path / "empty", train=True)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        data.build_dataset("scared", tmp_path / "nope", train=True)


def test_scared_through_evaluate_and_train(tmp_path, capsys):
    write_scared(tmp_path / "train", ["a1", "a2"])
    out = tmp_path / "scared.json"
    assert main(["evaluate", "--dataset", "scared", "--data_root", str(tmp_path), "--method", "sgbm",
                 "--sgbm_disparities", "16", "--json", str(out)]) == 0
    assert capsys.readouterr().out.startswith("scared train (2 images)")
    result = json.loads(out.read_text())
    assert result["split"] == "train" and "occlusion/ == 128" in json.dumps(result)
    run = tmp_path / "run"
    assert main(["train", "--dataset", "scared", "--data_root", str(tmp_path), "--out", str(run), "--set",
                 "embed_dim=16", "--set", "num_heads=1,2,4,8", "--set", "cal_blocks=2", "--stride", "4",
                 "--batch_size", "1", "--workers", "0", "--no_progress", "--steps", "1", "--no_augment"]) == 0
    assert (run / "checkpoints" / "step_0000001.safetensors").is_file()
