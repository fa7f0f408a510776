"""Regression head (STTR's design, SPEC §2): optimal transport, raw regression, context adjustment."""
from __future__ import annotations

from typing import Optional

import torch
import torch.nn as nn
from torch.nn.utils.parametrizations import weight_norm

import aau_kernels as ak

from .conv import ReLUBeforeConv, aligned_cat, aligned_conv, alignment, fused_conv3x3, round_up
from .recompute import recomputed

MASS_EPS = 1e-6


def raw_regression(log_plan: torch.Tensor, stride: int,
                   best: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Disparity and occlusion per left pixel from a log transport plan log T [..., n+1, m+1].

    Takes the 3 columns around argmax_j T[i, j<m] (``best`` [..., n] if the transport found
    it), renormalises their mass m_i (guarded by ``MASS_EPS``), and returns
    d = stride · Σ_J T_ij/m_i · max(i − j, 0) and occlusion 1 − m_i.
    Only the taps are exponentiated: T itself (as large as the scores) is never formed.
    """
    match = log_plan[..., :-1, :-1]
    n, m = match.shape[-2:]
    best = match.argmax(dim=-1, keepdim=True) if best is None else best.unsqueeze(-1)
    cols = best + torch.arange(-1, 2, device=log_plan.device)  # [..., n, 3]
    inside = (cols >= 0) & (cols < m)
    taps = match.gather(-1, cols.clamp(0, m - 1)).exp() * inside
    mass = taps.sum(dim=-1)
    rows = torch.arange(n, device=log_plan.device)[:, None]
    offset = (rows - cols).clamp(min=0).to(log_plan.dtype)
    disparity = (taps * offset).sum(dim=-1) / mass.clamp(min=MASS_EPS) * stride
    return disparity, (1.0 - mass).clamp(0.0, 1.0)


class PlanGradients(torch.autograd.Function):
    """Identity on the log plan where its two consumers' gradients meet: the head's raw
    regression (dense, computed last, after the context adjustment's backward) and the loss
    (which may send a sparse one, three entries per pixel, :func:`sparse_plan_gradient_ok`).
    Autograd sums them here, the sparse into the dense in place, and the backward hands on a
    dense gradient whatever arrived."""

    @staticmethod
    def forward(ctx, log_plan):
        return log_plan.view_as(log_plan)

    @staticmethod
    def backward(ctx, grad):
        if torch.compiler.is_compiling():  # the loss sends a dense one there
            return grad
        return grad.to_dense() if grad.is_sparse else grad


def sparse_plan_gradient_ok(log_plan: torch.Tensor) -> bool:
    """Whether a consumer of ``log_plan`` (the head's output) may give it a sparse gradient:
    it passed through :class:`PlanGradients`, in an eager step (not under torch.compile or a
    CUDA-graph capture)."""
    if torch.compiler.is_compiling() or (log_plan.is_cuda and torch.cuda.is_current_stream_capturing()):
        return False
    return isinstance(log_plan.grad_fn, PlanGradients._backward_cls)


class ResBlock(nn.Module):
    """WDSR-style residual block that sees the normalised disparity at its input."""

    def __init__(self, features: int, expansion: int, backend: Optional[str] = None):
        super().__init__()
        self.backend = backend
        self.conv1 = weight_norm(nn.Conv2d(features + 1, features * expansion, 3, padding=1))
        self.conv2 = weight_norm(nn.Conv2d(features * expansion, features, 3, padding=1))
        self.act = ReLUBeforeConv()

    def forward(self, x: torch.Tensor, d: torch.Tensor, multiple: int, fused: bool = False) -> torch.Tensor:
        """x [N, F', H, W]: the features, zero-padded to F' = a multiple of ``multiple``
        channels; d [N, 1, H, W]: the normalised disparity. conv1 reads [d, x, ones] built here
        and folds its bias into the ones, so that only x (not that wider tensor) is the
        residual stream: recomputation keeps one x per block, not one of its conv1 inputs.
        ``fused``: the ReLU and the residual add run in the convolutions' own kernels
        (``aau_kernels.conv3x3``; d and x in the convolutions' dtype), and conv1 reads d and x
        where they lie (d as the op's lead channel, the bias in its epilogue: no [d, x, ones])."""
        if fused:
            hidden = fused_conv3x3(x, self.conv1, self.conv1.out_channels, relu=True, lead=d, backend=self.backend)
            return fused_conv3x3(hidden, self.conv2, x.shape[1], residual=x, backend=self.backend)
        inputs = aligned_cat([d, x[:, : self.conv2.out_channels]], multiple, ones=True)
        hidden = self.act(aligned_conv(inputs, self.conv1, self.conv1.out_channels, fold_bias=True))
        return x + aligned_conv(hidden, self.conv2, x.shape[1])


class ContextAdjustmentLayer(nn.Module):
    """Refines the upsampled raw disparity with the left image; predicts occlusion probability.

    Disparity is normalised by the mean and std of each sample (not of the whole batch).
    ``recompute``: under autograd, the residual blocks and the occlusion branch keep only their
    inputs and run again in the backward pass (their full-resolution activations are most of a
    training step's memory: 8 blocks × 64 channels).
    Without autograd, on the triton backend, every convolution runs through
    ``aau_kernels.conv3x3`` with the ReLUs and the blocks' residual adds in its epilogue (cuDNN
    reaches about a fifth of these layers' bytes floor, and leaves those to passes of their
    own); training keeps cuDNN and the in-place ReLU backward (:class:`ReLUBeforeConv`).
    """

    def __init__(self, blocks: int = 8, features: int = 16, expansion: int = 4, recompute: bool = False,
                 backend: Optional[str] = None):
        super().__init__()
        self.features, self.recompute, self.backend = features, recompute, backend
        self.disp_in = nn.Conv2d(4, features, 3, padding=1)
        self.disp_blocks = nn.ModuleList(ResBlock(features, expansion, backend) for _ in range(blocks))
        self.disp_out = nn.Conv2d(features, 1, 3, padding=1)

        def wn(cin, cout):
            return weight_norm(nn.Conv2d(cin, cout, 3, padding=1))

        self.occ = nn.Sequential(
            wn(4, features), wn(features, features), ReLUBeforeConv(),
            wn(features, features), wn(features, features), ReLUBeforeConv(),
            nn.Conv2d(features, 1, 3, padding=1),
        )

    def forward(self, disparity, occlusion, image, channel_multiple: Optional[int] = None):
        """disparity, occlusion: [N, 1, H, W]; image: normalised left [N, 3, H, W]. Outputs in
        the disparity's dtype; the convolutions run channels-last in the ambient autocast dtype.

        ``channel_multiple`` (default: 8 on CUDA, where cuDNN's tensor-core convolutions need
        16-byte channel rows and otherwise pad or fall back to direct kernels; 1 elsewhere): the
        4-channel inputs, the 1-channel outputs, the features and each block's conv1 input
        [disparity, features, ones, zeros] are zero-padded to a multiple of it (the default 16
        and 64 feature channels already are). The inputs of disp_in, of the blocks' conv1 and
        of the occlusion branch carry a channel of ones into which those convolutions fold
        their biases (aauformer.conv)."""
        multiple = alignment(image, channel_multiple)
        fused = not torch.is_grad_enabled() and ak.dispatch.backend_for(image.device, self.backend) == "triton"
        mean = disparity.mean(dim=(1, 2, 3), keepdim=True)
        std = disparity.std(dim=(1, 2, 3), keepdim=True, correction=0)
        d = (disparity - mean) / (std + 1e-6)
        image = image.to(d.dtype)
        device = image.device.type
        # The fused convolutions run in their input's dtype: give them autocast's.
        conv_dtype = torch.get_autocast_dtype(device) if fused and torch.is_autocast_enabled(device) else None
        x = self._conv(aligned_cat([d, image], multiple, ones=True, dtype=conv_dtype), self.disp_in,
                       round_up(self.features, multiple), fused, fold_bias=True)
        d_x = d.to(x.dtype)
        for block in self.disp_blocks:
            x = recomputed(block, x, d_x, multiple, fused, recompute=self.recompute)
        residual = self._conv(x, self.disp_out, round_up(1, multiple), fused)[:, :1]
        refined = (d + residual.to(d.dtype)) * std + mean
        y = aligned_cat([(occlusion - 0.5) / 0.5, image], multiple, ones=True, dtype=conv_dtype)
        y = recomputed(self._occlusion_logits, y, multiple, fused, recompute=self.recompute)
        occ = torch.sigmoid(y[:, :1].to(d.dtype))
        return refined.contiguous(), occ.contiguous()

    def _conv(self, x: torch.Tensor, conv: nn.Conv2d, out_channels: int, fused: bool, fold_bias: bool = False,
              relu: bool = False) -> torch.Tensor:
        """``conv`` on x (aauformer.conv's placed weights), then ``relu`` when ``fused`` (the
        unfused path rectifies with its :class:`ReLUBeforeConv` layers)."""
        if fused:
            return fused_conv3x3(x, conv, out_channels, fold_bias=fold_bias, relu=relu, backend=self.backend)
        return aligned_conv(x, conv, out_channels, fold_bias=fold_bias)

    def _occlusion_logits(self, y: torch.Tensor, multiple: int, fused: bool = False) -> torch.Tensor:
        """The occlusion branch on [occlusion, image, ones, zeros]; the first convolution folds
        its bias into the ones. ``fused``: each ReLU runs in the convolution before it."""
        layers = list(self.occ)
        for index, layer in enumerate(layers):
            if isinstance(layer, ReLUBeforeConv):
                y = y if fused else layer(y)
                continue
            relu = index + 1 < len(layers) and isinstance(layers[index + 1], ReLUBeforeConv)
            y = self._conv(y, layer, round_up(layer.out_channels, multiple), fused, fold_bias=index == 0, relu=relu)
        return y


class RegressionHead(nn.Module):
    def __init__(self, iters: int, cal_blocks: int, cal_features: int, cal_expansion: int, backend=None,
                 recompute: bool = False):
        super().__init__()
        self.iters, self.backend = iters, backend
        self.phi = nn.Parameter(torch.zeros(()))
        self.cal = ContextAdjustmentLayer(cal_blocks, cal_features, cal_expansion, recompute, backend)

    def transport(self, scores: torch.Tensor) -> torch.Tensor:
        """Log transport plan [R, w+1, w+1] of matching scores [R, w, w], at the parameters'
        precision (float32 under autocast too)."""
        return ak.sinkhorn(scores.to(self.phi.dtype), self.phi, iters=self.iters, backend=self.backend)

    def transport_(self, plan: torch.Tensor, best: Optional[torch.Tensor] = None) -> torch.Tensor:
        """:meth:`transport` without autograd, in place: ``plan`` [R, w+1, w+1] holds the scores
        in ``plan[:, :w, :w]`` and is overwritten with the log plan, ``best`` [R, w] with the
        argmax of its rows (see ``aau_kernels.sinkhorn_``)."""
        return ak.sinkhorn_(plan, self.phi, iters=self.iters, best=best, backend=self.backend)

    def forward(self, log_plan: torch.Tensor, image: torch.Tensor, stride: int,
                best: Optional[torch.Tensor] = None) -> dict:
        """log_plan: [N, h, w+1, w+1] of the valid low-res grid; image: [N, 3, H, W]; best:
        [N, h, w] argmax of the plan's rows if known. The raw regression runs at the plan's
        precision, the context adjustment under the caller's autocast (its full-resolution
        convolutions are the head's main cost)."""
        if log_plan.requires_grad:
            log_plan = PlanGradients.apply(log_plan)
        n, h, w = log_plan.shape[0], log_plan.shape[1], log_plan.shape[2] - 1
        big_h, big_w = image.shape[-2:]
        dtype = self.phi.dtype
        with torch.autocast(device_type=log_plan.device.type, enabled=False):
            # On the 4-D plan itself (no flattened view): the head's plan gradient is then a
            # tensor of its own, into which autograd adds the loss's sparse one in place.
            disp_low, occ_low = raw_regression(log_plan, stride, best)
        disp_low, occ_low = disp_low.unsqueeze(1), occ_low.unsqueeze(1)

        def upsample(t):
            t = t.repeat_interleave(stride, dim=2).repeat_interleave(stride, dim=3)
            return t[:, :, :big_h, :big_w]

        disp, occ = self.cal(upsample(disp_low), upsample(occ_low), image.to(dtype))
        return {
            "disp": disp[:, 0],
            "occ": occ[:, 0],
            "disp_low": disp_low[:, 0],
            "occ_low": occ_low[:, 0],
            "log_plan": log_plan,
            "stride": stride,
        }
