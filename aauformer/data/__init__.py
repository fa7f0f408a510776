"""Stereo data: data sets over public layouts, your own folders, procedural synthetic pairs,
and training augmentations. Every data set returns ``left``, ``right``, ``disp``, ``valid``,
``occ`` and ``name`` (see :mod:`aauformer.data.datasets`)."""
from .augment import (ColorJitter, Compose, RandomCrop, RightImageJitter, ViewSwap, mark_out_of_frame,
                      sttr_augmentation)
from .datasets import (DATASETS, ETH3D, FileStereoDataset, FlyingThings3D, FlyingThings3DSubset, FolderStereo,
                       Kitti2012, Kitti2015, MiddEval3, Middlebury2014, PairFiles, Scared, SceneFlowFrames, Sintel,
                       StereoConcat, StereoDataset, StereoSubset, SyntheticStereo, build_dataset, expand_paths,
                       holdout_indices, pairs_with_ground_truth)
from .synthetic import SyntheticConfig, synthetic_pair

__all__ = [
    "DATASETS", "ETH3D", "ColorJitter", "Compose", "FileStereoDataset", "FlyingThings3D", "FlyingThings3DSubset",
    "FolderStereo", "Kitti2012", "Kitti2015", "MiddEval3", "Middlebury2014", "PairFiles", "RandomCrop",
    "RightImageJitter", "Scared", "SceneFlowFrames", "Sintel", "StereoConcat", "StereoDataset", "StereoSubset",
    "SyntheticConfig", "SyntheticStereo", "ViewSwap", "build_dataset", "expand_paths", "holdout_indices",
    "mark_out_of_frame", "pairs_with_ground_truth", "sttr_augmentation", "synthetic_pair",
]
