"""File formats of stereo data: images, disparity maps (PFM, KITTI PNG, TIFF, numpy), calibration,
depth and point clouds."""
from .calib import (Calibration, depth_to_points, disparity_to_depth, read_calibration, read_intrinsics_file,
                    read_middlebury_calib, read_ply, write_ply)
from .disparity import (KITTI_SCALE, read_disparity, read_disparity_png, read_disparity_tiff, read_sintel_disparity,
                        write_disparity, write_disparity_png)
from .images import IMAGE_EXTENSIONS, read_image, read_stereo_pair, write_image
from .pfm import read_pfm, write_pfm

__all__ = [
    "Calibration", "IMAGE_EXTENSIONS", "KITTI_SCALE", "depth_to_points", "disparity_to_depth",
    "read_calibration", "read_disparity", "read_disparity_png", "read_disparity_tiff", "read_image", "read_intrinsics_file",
    "read_middlebury_calib", "read_pfm", "read_ply", "read_sintel_disparity", "read_stereo_pair", "write_disparity",
    "write_disparity_png", "write_image", "write_pfm", "write_ply",
]
