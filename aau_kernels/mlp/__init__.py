"""The Swin blocks' MLP: Linear → exact (erf) GELU → Linear, plus the residual add, in one op.

Not one of SPEC §1's three ops: each Swin block runs ``x + fc2(gelu(fc1(LN(x))))``, where the
torch path writes and reads the hidden activations (twice the input's channels at the base
ratio) twice more than the input itself, and adds the residual in a pass of its own. The triton
backend computes a tile of tokens × all channels per program: the hidden, a chunk of columns at
a time, goes straight from the first product into the second in registers, and bias, residual
and one store close the tile. Its backward recomputes the hidden from x through ATen's matmuls.
"""
from __future__ import annotations

from typing import Optional

import torch

from .. import checks, dispatch
from . import reference

OP = "mlp"
dispatch.register(OP, "torch", reference.mlp)
dispatch.load_backends(__name__)


def product_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the matmuls run in: autocast's where it is on for x's device and would cast x
    (any floating dtype but float64), as for ``nn.Linear``; else x's."""
    device = x.device.type
    if torch.is_autocast_enabled(device) and x.dtype != torch.float64:
        return torch.get_autocast_dtype(device)
    return x.dtype


def mlp(x: torch.Tensor, w1: torch.Tensor, b1: Optional[torch.Tensor], w2: torch.Tensor, b2: Optional[torch.Tensor],
        *, norm_weight: Optional[torch.Tensor] = None, norm_bias: Optional[torch.Tensor] = None, eps: float = 1e-5,
        residual: Optional[torch.Tensor] = None, recompute: bool = False,
        backend: Optional[str] = None) -> torch.Tensor:
    """``residual + linear(gelu(linear(x, w1, b1)), w2, b2)`` (without ``residual +`` when None).

    With ``norm_weight`` and ``norm_bias`` (``[C]``, both or neither) x is first layer-normalised
    (``aau_kernels.layer_norm``, float32 statistics) into the product dtype, in the kernel's
    prologue on the triton backend: x may then be the float32 stream itself, also the residual.

    x: ``[..., C]``; w1: ``[H, C]``; b1: ``[H]`` or None; w2: ``[O, H]``; b2: ``[O]`` or None,
    these four in one dtype; residual: ``[..., O]`` or None; all on x's device, any floating
    dtypes. The products run in :func:`product_dtype` (the weights and biases cast to it),
    accumulating in float32; the GELU is the exact (erf) one. The result has the product dtype,
    promoted with the residual's. The torch backend rounds the first Linear's output, the GELU's
    and the second Linear's to the product dtype, as ``nn.Linear``s would; the fused one applies
    the GELU to the float32 accumulator, rounds the hidden once for the second product and the
    result once, after the residual add. ``recompute``: under autograd keep only the inputs and
    recompute the hidden in the backward (the torch and cpp backends checkpoint their Linears
    and GELU; the triton backend always does it). Gradients reach every input, in its own dtype.
    """
    checks.rows("x", x, "C")
    checks.tensor("w1", w1, 2, "[H, C]")
    checks.tensor("w2", w2, 2, "[O, H]")
    c, (h, o) = x.shape[-1], (w1.shape[0], w2.shape[0])
    if w1.shape[1] != c:
        raise ValueError(f"w1 must have shape [H, C] = [H, {c}] for x of shape {tuple(x.shape)}, got {tuple(w1.shape)}")
    if w2.shape[1] != h:
        raise ValueError(f"w2 must have shape [O, H] = [O, {h}] (w1's H), got {tuple(w2.shape)}")
    params = {"w1": w1, "w2": w2}
    for name, bias, size in (("b1", b1, h), ("b2", b2, o)):
        if bias is not None:
            params[name] = checks.vector(name, bias, size)
    checks.same_device_dtype(params)  # the parameters of two Linears: one device, one dtype
    checks.norm_prologue(norm_weight, norm_bias, c, eps)
    dtype = product_dtype(x)
    if norm_weight is not None and not torch.is_autocast_enabled(x.device.type):
        dtype = torch.promote_types(x.dtype, norm_weight.dtype)  # the norm's output dtype, as LayerNorm gives it
    if residual is not None:
        checks.exact_shape("residual", residual, (*x.shape[:-1], o), "[..., O]")
    checks.on_device_of("x", x, {"w1": w1, "norm_weight": norm_weight, "norm_bias": norm_bias, "residual": residual})
    if not isinstance(recompute, bool):
        raise TypeError(f"recompute must be a bool, got {type(recompute).__name__}")
    args = (x, w1, b1, w2, b2, norm_weight, norm_bias, residual)
    kwargs = dict(eps=float(eps), dtype=dtype, recompute=recompute)
    return dispatch.resolve(OP, backend, x.device, args, kwargs)(*args, **kwargs)
