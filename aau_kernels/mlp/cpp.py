"""mlp on the CPU: the ``cpp`` backend is the reference (ATen's matmuls), present whenever the
extension is, so that ``auto`` on a CPU machine serves every op from one backend without a
fallback warning."""
import aau_kernels._C  # noqa: F401  (the cpp backend exists only with the extension built)

from .. import dispatch
from . import reference


def unsupported(x, *tensors, eps, dtype, recompute):
    return None if x.device.type == "cpu" else f"the cpp backend runs on CPU tensors, got {x.device.type}"


dispatch.register("mlp", "cpp", reference.mlp, unsupported)
