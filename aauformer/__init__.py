"""AAUformer stereo matching on fused kernels (see ``aau_kernels``)."""
from .checkpoint import load_checkpoint, save_checkpoint
from .config import AAUformerConfig
from .graphs import CudaGraphForward, CudaGraphTrainStep
from .loss import AAUformerLoss, LossWeights, occlusion_from_disparity
from .model import AAUformer, Prediction, build_model

__all__ = [
    "AAUformer",
    "AAUformerConfig",
    "AAUformerLoss",
    "CudaGraphForward",
    "CudaGraphTrainStep",
    "LossWeights",
    "Prediction",
    "build_model",
    "load_checkpoint",
    "occlusion_from_disparity",
    "save_checkpoint",
]
