"""layer_norm on the CPU: the ``cpp`` backend is ATen's own layer norm, already one fused C++
loop over rows, present whenever the extension is (so that ``auto`` on a CPU machine with the
extension serves every op from one backend without a fallback warning); ``add_layer_norm`` is
likewise the reference's add followed by that layer norm."""
import aau_kernels._C  # noqa: F401  (the cpp backend exists only with the extension built)

from .. import dispatch
from . import reference


def unsupported(x, *tensors, eps, out_dtype):
    return None if x.device.type == "cpu" else f"the cpp backend runs on CPU tensors, got {x.device.type}"


dispatch.register("layer_norm", "cpp", reference.layer_norm, unsupported)
dispatch.register("add_layer_norm", "cpp", reference.add_layer_norm, unsupported)
