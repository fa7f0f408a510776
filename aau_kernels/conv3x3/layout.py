"""The weight layout of the fused kernel: the tap GEMMs' B operands, [3, 3, C, O] contiguous."""
import torch


def tap_rows(weight: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``weight`` [O, C, 3, 3] as [3, 3, C, O] contiguous in ``dtype``: a view where it already is
    (``conv3x3.tap_major``'s result), else one copy."""
    rows = weight.permute(2, 3, 1, 0)
    if rows.dtype == dtype:  # (to() with the same dtype ignores memory_format)
        return rows.contiguous()
    return rows.to(dtype, memory_format=torch.contiguous_format)
