// The extension module aau_kernels._C: registers the CPU kernels as torch ops in the
// `aau_kernels_C` namespace (torch.ops.aau_kernels_C.<name>). Each kernel fills preallocated
// outputs (the `(a!)` arguments); the functional custom ops `aau_kernels::<op>_cpp_fwd/_bwd`
// with their fake implementations and autograd live in aau_kernels/<op>/cpp.py.
//
// Importing the module only loads this library (which runs the registrations); it needs no
// pybind11, which keeps the build to a few light translation units.
#include <Python.h>
#include <torch/library.h>

#include "common.h"

namespace aau {

void check(const at::Tensor& t, const char* name, at::ScalarType dtype, at::IntArrayRef sizes, bool contiguous) {
  TORCH_CHECK(t.device().is_cpu(), name, " must be a CPU tensor, got ", t.device());
  TORCH_CHECK(t.scalar_type() == dtype, name, " must have dtype ", dtype, ", got ", t.scalar_type());
  TORCH_CHECK(t.sizes() == sizes, name, " must have shape ", sizes, ", got ", t.sizes());
  TORCH_CHECK(!contiguous || t.is_contiguous(), name, " must be contiguous");
}

}  // namespace aau

TORCH_LIBRARY(aau_kernels_C, m) {
  m.def(
      "window_attention_fwd(Tensor q, Tensor k, Tensor v, Tensor table, Tensor(a!) out, Tensor(b!) lse, "
      "int window, int shift, float scale) -> ()");
  m.def(
      "window_attention_bwd(Tensor grad_out, Tensor q, Tensor k, Tensor v, Tensor table, Tensor lse, "
      "Tensor(a!) dq, Tensor(b!) dk, Tensor(c!) dv, Tensor(d!) dtable, int window, int shift, float scale) -> ()");
  m.def(
      "row_attention_fwd(Tensor q, Tensor k, Tensor v, Tensor pq, Tensor pk, Tensor(a!) out, Tensor(b!) lse, "
      "float scale, int kv_len, int mask) -> ()");
  m.def(
      "row_attention_bwd(Tensor grad_out, Tensor q, Tensor k, Tensor v, Tensor pq, Tensor pk, Tensor lse, "
      "Tensor(a!) dq, Tensor(b!) dk, Tensor(c!) dv, Tensor(d!) dpq, Tensor(e!) dpk, float scale, int kv_len, "
      "int mask) -> ()");
  m.def(
      "row_logits_fwd(Tensor q, Tensor k, Tensor pq, Tensor pk, Tensor(a!) out, float scale, int kv_len, "
      "int mask) -> ()");
  m.def(
      "row_logits_bwd(Tensor grad_out, Tensor q, Tensor k, Tensor pq, Tensor pk, Tensor(a!) dq, Tensor(b!) dk, "
      "Tensor(c!) dpq, Tensor(d!) dpk, float scale, int kv_len, int mask) -> ()");
  m.def(
      "sinkhorn_fwd(Tensor scores, Tensor phi, Tensor(a!) out, Tensor(b!) u_hist, Tensor(c!) v_hist, "
      "int iters) -> ()");
  m.def(
      "sinkhorn_bwd(Tensor grad_out, Tensor scores, Tensor phi, Tensor u_hist, Tensor v_hist, "
      "Tensor(a!) dscores, Tensor(b!) dphi, int iters) -> ()");
}

TORCH_LIBRARY_IMPL(aau_kernels_C, CPU, m) {
  m.impl("window_attention_fwd", &aau::window_attention_forward);
  m.impl("window_attention_bwd", &aau::window_attention_backward);
  m.impl("row_attention_fwd", &aau::row_attention_forward);
  m.impl("row_attention_bwd", &aau::row_attention_backward);
  m.impl("row_logits_fwd", &aau::row_logits_forward);
  m.impl("row_logits_bwd", &aau::row_logits_backward);
  m.impl("sinkhorn_fwd", &aau::sinkhorn_forward);
  m.impl("sinkhorn_bwd", &aau::sinkhorn_backward);
}

extern "C" PyMODINIT_FUNC PyInit__C(void) {
  static PyModuleDef module = {PyModuleDef_HEAD_INIT, "_C", "CPU kernels of aau_kernels (torch.ops.aau_kernels_C)",
                               -1, nullptr};
  return PyModule_Create(&module);
}
