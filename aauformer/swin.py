"""Single-view layers: patch embedding, Swin blocks, RSTB, patch merging and expanding.

Feature maps are channels-last ``[B, H, W, C]`` throughout, the layout the window
attention op reads directly.
"""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
import torch.nn.functional as F

import aau_kernels as ak

from .recompute import recomputed
from .config import STRIDES
from .conv import aligned_conv, alignment, round_up
from .norm import LayerNorm, fused_linear, prologue


def _resize_matrix(source: int, target: int) -> torch.Tensor:
    """Matrix B with vec(resize_{source→target}(x)) = B · vec(x) (bilinear, antialiased)."""
    basis = torch.eye(source * source, dtype=torch.float64).reshape(-1, 1, source, source)
    resized = F.interpolate(basis, size=(target, target), mode="bilinear", align_corners=False, antialias=True)
    return resized.reshape(source * source, target * target).T


class PatchEmbed(nn.Module):
    """Non-overlapping s×s patches -> Linear -> LayerNorm, for any run-time stride s.

    The kernel is stored at the training stride ``kernel``. For another stride it is mapped
    with FlexiViT's pseudo-inverse resize (w_s = w · pinv(B), B the bilinear patch resize),
    so that a patch and its resized version give the same embedding where that is possible.
    """

    def __init__(self, in_channels: int, dim: int, kernel: int, backend: Optional[str] = None):
        super().__init__()
        self.kernel = kernel
        self.weight = nn.Parameter(torch.empty(dim, in_channels, kernel * kernel))
        self.bias = nn.Parameter(torch.zeros(dim))
        nn.init.kaiming_uniform_(self.weight.view(dim, -1), a=5**0.5)
        self.norm = LayerNorm(dim, backend)
        for s in STRIDES:
            pinv = torch.linalg.pinv(_resize_matrix(kernel, s))  # [kernel², s²]
            self.register_buffer(f"resize_{s}", pinv.float(), persistent=False)

    def forward(self, image: torch.Tensor, stride: int) -> torch.Tensor:
        weight = self.weight if stride == self.kernel else self.weight @ getattr(self, f"resize_{stride}")
        # The patches as rows [N, H/s, W/s, C·s²] in (channel, row, column) order, the weight's:
        # the product is channels-last, the layout of the norm and of every layer after it (a
        # strided convolution would give channels-first, and a copy to undo it).
        n, c, h, w = image.shape
        if h % stride or w % stride:
            raise ValueError(f"image size {h}×{w} is not a multiple of the stride {stride}")
        patches = image.view(n, c, h // stride, stride, w // stride, stride).permute(0, 2, 4, 1, 3, 5)
        patches = patches.reshape(n, h // stride, w // stride, c * stride * stride)
        return self.norm(F.linear(patches, weight.reshape(weight.shape[0], -1), self.bias))


class WindowAttention(nn.Module):
    """(Shifted) window multi-head self-attention with a learnable relative-position bias."""

    def __init__(self, dim: int, heads: int, window: int, backend: Optional[str] = None):
        super().__init__()
        self.heads, self.window, self.backend = heads, window, backend
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.table = nn.Parameter(torch.empty((2 * window - 1) ** 2, heads))
        nn.init.trunc_normal_(self.table, std=0.02)

    def forward(self, x: torch.Tensor, shift: int, norm: LayerNorm) -> torch.Tensor:
        """``x + WSA(norm(x))``: the norm runs in the qkv product's prologue, the residual add in
        the projection's epilogue (``aau_kernels.linear``)."""
        b, h, w, c = x.shape
        qkv = fused_linear(self.qkv, x, norm=norm, backend=self.backend).view(b, h, w, 3, self.heads, c // self.heads)
        q, k, v = qkv.unbind(dim=3)
        out = ak.window_attention(q, k, v, self.table, window=self.window, shift=shift, backend=self.backend)
        return fused_linear(self.proj, out.reshape(b, h, w, c), residual=x, backend=self.backend)


class Mlp(nn.Sequential):
    """Linear → GELU → Linear, and the residual add after it: one ``aau_kernels.mlp`` call on the
    model's backend (the modules hold the parameters and give them their state-dict names; the
    GELU is the op's exact one). ``recompute``: under autograd only the input is kept (the
    caller's norm output, which the first Linear would keep anyway); the hidden activations
    (``hidden`` channels a token, twice the input's at the default ratio, in the autocast dtype)
    are recomputed in the backward, the first Linear included. The triton backend always works
    that way; the torch and cpp backends checkpoint their Linears and GELU."""

    def __init__(self, dim: int, hidden: int, backend: Optional[str] = None, recompute: bool = False):
        super().__init__(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))
        self.backend, self.recompute = backend, recompute

    def forward(self, x: torch.Tensor, norm: Optional[LayerNorm] = None,
                residual: Optional[torch.Tensor] = None) -> torch.Tensor:
        """``residual + MLP(norm(x))`` (without ``norm``: of x), the norm in the op's prologue."""
        fc1, _, fc2 = self
        return ak.mlp(x, fc1.weight, fc1.bias, fc2.weight, fc2.bias, **prologue(norm), residual=residual,
                      recompute=self.recompute, backend=self.backend)


class SwinBlock(nn.Module):
    """Pre-LN Swin block: x + WSA(LN(x)), then x + MLP(LN(x)), the first norm in the qkv
    product's prologue and, without autograd, the second in the MLP's. ``recompute``: under
    autograd the attention branch keeps only its input x (which its first norm keeps anyway) and
    runs again in the backward; so does the MLP."""

    def __init__(self, dim: int, heads: int, window: int, shift: int, mlp_ratio: float, backend=None,
                 recompute: bool = False):
        super().__init__()
        self.shift, self.recompute = shift, recompute
        self.norm1 = LayerNorm(dim, backend)  # runs in the qkv product's prologue (WindowAttention)
        self.attn = WindowAttention(dim, heads, window, backend)
        self.norm2 = LayerNorm(dim, backend, to_autocast=True)
        self.mlp = Mlp(dim, int(round(dim * mlp_ratio)), backend, recompute)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.is_grad_enabled():  # the second norm in the MLP's prologue: the stream read once
            x = self.attn(x, self.shift, self.norm1)
            return self.mlp(x, self.norm2, residual=x)
        # Under autograd the norm runs alone, so that the MLP's checkpoint keeps its half-precision
        # output rather than the float32 stream.
        x, normed = recomputed(self._attention, x, recompute=self.recompute)
        return self.mlp(normed, residual=x)  # x + MLP(normed), the add fused on the triton backend

    def _attention(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x + WSA(LN(x)), the second norm of that sum)."""
        x = self.attn(x, self.shift, self.norm1)
        return x, self.norm2(x)


class ConvBottleneck(nn.Sequential):
    """SwinIR's light RSTB convolution: 3×3 (C → C/4), LeakyReLU, 1×1, LeakyReLU, 3×3 (C/4 → C).

    ``channel_multiple`` (default: 8 on CUDA, 1 elsewhere): the C/4 channels are carried
    zero-padded to a multiple of it (aauformer.conv) — C/4 = 12 at the first level would put
    two of the three convolutions on cuDNN's direct kernels."""

    def __init__(self, dim: int):
        super().__init__(
            nn.Conv2d(dim, dim // 4, 3, padding=1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(dim // 4, dim // 4, 1),
            nn.LeakyReLU(0.2, inplace=True),
            nn.Conv2d(dim // 4, dim, 3, padding=1),
        )

    def forward(self, x: torch.Tensor, channel_multiple: Optional[int] = None) -> torch.Tensor:
        mid = round_up(self[0].out_channels, alignment(x, channel_multiple))
        y = self[1](aligned_conv(x, self[0], mid))
        y = self[3](aligned_conv(y, self[2], mid))
        return aligned_conv(y, self[4], self[4].out_channels)


def rstb_conv(dim: int, kind: str) -> nn.Module:
    """SwinIR's convolution at the end of an RSTB: one 3×3, or the light 3×3-1×1-3×3 bottleneck."""
    return nn.Conv2d(dim, dim, 3, padding=1) if kind == "1conv" else ConvBottleneck(dim)


class RSTB(nn.Module):
    """Residual Swin transformer block: Swin blocks alternating shift 0 and M//2, a conv, a residual."""

    def __init__(self, dim, heads, depth, window, mlp_ratio, conv: str, backend=None, recompute: bool = False):
        super().__init__()
        self.blocks = nn.ModuleList(
            SwinBlock(dim, heads, window, 0 if i % 2 == 0 else window // 2, mlp_ratio, backend, recompute)
            for i in range(depth)
        )
        self.conv = rstb_conv(dim, conv)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x
        for block in self.blocks:
            y = block(y)
        y = self.conv(y.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
        return x + y


class PatchMerging(nn.Module):
    """2×2 neighbourhood -> LayerNorm(4C) -> Linear(4C → 2C): half resolution, twice the channels."""

    def __init__(self, dim: int, backend: Optional[str] = None):
        super().__init__()
        self.backend = backend
        self.norm = LayerNorm(4 * dim, backend)  # runs in the reduction's prologue
        self.reduction = nn.Linear(4 * dim, 2 * dim, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = torch.cat([x[:, 0::2, 0::2], x[:, 1::2, 0::2], x[:, 0::2, 1::2], x[:, 1::2, 1::2]], dim=-1)
        return fused_linear(self.reduction, x, norm=self.norm, backend=self.backend)


class PatchExpand(nn.Module):
    """Linear(C → 2C) -> 2×2 pixel split -> LayerNorm(C/2): twice the resolution, half the channels."""

    def __init__(self, dim: int, backend: Optional[str] = None):
        super().__init__()
        self.expand = nn.Linear(dim, 2 * dim, bias=False)
        self.norm = LayerNorm(dim // 2, backend)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, h, w, c = x.shape
        x = self.expand(x).view(b, h, w, 2, 2, c // 2)
        x = x.permute(0, 1, 3, 2, 4, 5).reshape(b, 2 * h, 2 * w, c // 2)
        return self.norm(x)
