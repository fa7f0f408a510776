"""Fused kernels of AAUformer: window attention, row attention and Sinkhorn (SPEC §1), and the
layer norm the model runs between them (alone or fused with the residual add before it), the
linear with its layer norm before it and residual add after it, the Swin blocks' MLP with its
residual add, and the 3×3 convolution of the context adjustment layer with its ReLU or
residual add.

Each op has a pure-PyTorch ``torch`` backend (the definition) and fused backends
registered in :mod:`aau_kernels.dispatch`.
"""
from .conv3x3 import conv3x3, tap_major as conv3x3_tap_major
from .dispatch import available_backends, get_backend, set_backend, use_backend
from .layer_norm import add_layer_norm, layer_norm
from .linear import linear
from .mlp import mlp
from .row_attention import row_attention, row_logits
from .sinkhorn import sinkhorn, sinkhorn_
from .window_attention import window_attention

__all__ = [
    "window_attention",
    "row_attention",
    "row_logits",
    "sinkhorn",
    "sinkhorn_",
    "layer_norm",
    "add_layer_norm",
    "conv3x3",
    "conv3x3_tap_major",
    "linear",
    "mlp",
    "available_backends",
    "set_backend",
    "get_backend",
    "use_backend",
]
