// Shared pieces of the CPU kernels: the vectorisable exp, row reductions, strided gathers,
// the fixed blocking used for deterministic reductions, and the kernel entry points that
// bindings.cpp registers as torch ops.
//
// Every kernel is templated on the compute type (float, or double for the float64 tests) and
// reads its inputs through their strides; outputs are preallocated contiguous tensors that the
// kernel overwrites completely.
#pragma once

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <vector>

namespace aau {

template <typename T>
constexpr T neg_inf() {
  return -std::numeric_limits<T>::infinity();
}

inline int64_t round_up(int64_t x, int64_t multiple) {
  return (x + multiple - 1) / multiple * multiple;
}

constexpr int64_t kLanes = 16;   // column tile: one AVX-512 (two AVX2) float vectors
constexpr int64_t kRowTile = 4;  // rows per tile: four independent accumulator chains

// exp for float written so that GCC vectorises loops that call it (std::exp does not vectorise
// without -ffast-math, which would also break the -inf handling). Cephes' expf: x = k·ln2 + r,
// |r| <= ln2/2, a degree-6 polynomial for e^r (about 2 ulp), 2^k assembled in the exponent bits.
// Inputs below -87 (the float range, -inf included) give exactly 0.
inline float exp_fast(float x) {
  constexpr float kLog2e = 1.44269504088896341f;
  constexpr float kLn2Hi = 0.693359375f;
  constexpr float kLn2Lo = -2.12194440e-4f;
  constexpr float kRound = 12582912.0f;  // 1.5·2^23: adding and subtracting rounds to an integer
  const float clamped = std::min(std::max(x, -87.0f), 88.0f);
  const float k = (clamped * kLog2e + kRound) - kRound;
  const float r = (clamped - k * kLn2Hi) - k * kLn2Lo;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  float two_k;
  std::memcpy(&two_k, &bits, sizeof(two_k));
  return x < -87.0f ? 0.0f : p * two_k;
}

// float64 is the test path: exactness over speed.
inline double exp_fast(double x) {
  return std::exp(x);
}

// max over j in [begin, end) of value(j). Written as a select (GCC vectorises the reduction in
// this form; with std::max, or a hand-made lane array, it stays scalar).
template <typename T, typename Value>
inline T max_over(int64_t begin, int64_t end, const Value& value) {
  T m = neg_inf<T>();
#pragma omp simd reduction(max : m)
  for (int64_t j = begin; j < end; ++j) {
    const T x = value(j);
    m = m > x ? m : x;
  }
  return m;
}

template <typename T>
inline T max_of(const T* x, int64_t n) {
  return max_over<T>(0, n, [x](int64_t j) { return x[j]; });
}

// x[j] <- exp(x[j] - shift); returns the sum (x may hold -inf, which becomes 0).
template <typename T>
inline T exp_shifted_sum(T* x, int64_t n, T shift) {
  T sum = 0;
#pragma omp simd reduction(+ : sum)
  for (int64_t j = 0; j < n; ++j) {
    x[j] = exp_fast(x[j] - shift);
    sum += x[j];
  }
  return sum;
}

template <typename T>
inline T dot(const T* a, const T* b, int64_t n) {
  T sum = 0;
#pragma omp simd reduction(+ : sum)
  for (int64_t j = 0; j < n; ++j) sum += a[j] * b[j];
  return sum;
}

// y[j] += a · x[j]
template <typename T>
inline void axpy(T* __restrict__ y, T a, const T* __restrict__ x, int64_t n) {
#pragma omp simd
  for (int64_t j = 0; j < n; ++j) y[j] += a * x[j];
}

// C[i][j] (+)= Σ_l A(i, l)·B[l][j] for i < rows, j < cols, where A(i, l) = a[i·a_row + l·a_col]
// (a_row = 1 reads A transposed). rows must be a multiple of kRowTile and cols of kLanes (the
// callers pad their buffers with zeros); each kRowTile × kLanes tile of C is accumulated in
// registers over the whole depth loop. This is the building block of the attention kernels:
// scores, weighted sums and all their gradients are such products of per-thread buffers.
template <typename T>
inline void small_gemm(int64_t rows, int64_t cols, int64_t depth, const T* a, int64_t a_row, int64_t a_col,
                       const T* b, int64_t ldb, T* c, int64_t ldc, bool accumulate) {
  for (int64_t i0 = 0; i0 < rows; i0 += kRowTile) {
    for (int64_t j0 = 0; j0 < cols; j0 += kLanes) {
      T acc[kRowTile][kLanes];
      for (int64_t ii = 0; ii < kRowTile; ++ii)
        for (int64_t jj = 0; jj < kLanes; ++jj) acc[ii][jj] = accumulate ? c[(i0 + ii) * ldc + j0 + jj] : T(0);
      for (int64_t l = 0; l < depth; ++l) {
        const T* bl = b + l * ldb + j0;
        for (int64_t ii = 0; ii < kRowTile; ++ii) {
          const T ail = a[(i0 + ii) * a_row + l * a_col];
#pragma omp simd
          for (int64_t jj = 0; jj < kLanes; ++jj) acc[ii][jj] += ail * bl[jj];
        }
      }
      for (int64_t ii = 0; ii < kRowTile; ++ii)
        for (int64_t jj = 0; jj < kLanes; ++jj) c[(i0 + ii) * ldc + j0 + jj] = acc[ii][jj];
    }
  }
}

// dst[j] = src[j·stride], j < n (contiguous fast path for stride 1).
template <typename T>
inline void gather(T* __restrict__ dst, const T* __restrict__ src, int64_t n, int64_t stride) {
  if (stride == 1) {
    std::memcpy(dst, src, n * sizeof(T));
  } else {
    for (int64_t j = 0; j < n; ++j) dst[j] = src[j * stride];
  }
}

// Deterministic reductions into small shared parameters (bias tables, position tables, phi):
// the work items are cut into a number of blocks that depends only on the problem size, never
// on the thread count; each block sums into its own partial buffer, and the partials are added
// in block order afterwards. Two runs give identical bits for any number of threads.
struct Blocks {
  int64_t count;     // number of blocks
  int64_t per_block; // work items per block (the last block may hold fewer)

  // Blocks of at least `min_items` items, at most `max_blocks` of them.
  Blocks(int64_t items, int64_t min_items, int64_t max_blocks) {
    per_block = std::max(min_items, (items + max_blocks - 1) / max_blocks);
    count = (items + per_block - 1) / per_block;
  }
  int64_t begin(int64_t block) const { return block * per_block; }
  int64_t end(int64_t block, int64_t items) const { return std::min(items, (block + 1) * per_block); }
};

// partials[0..count) each of `size` elements -> out[i] = sum over blocks in order.
template <typename T>
inline void sum_partials(const T* partials, int64_t count, int64_t size, T* out) {
  std::fill(out, out + size, T(0));
  for (int64_t blk = 0; blk < count; ++blk) axpy(out, T(1), partials + blk * size, size);
}

// Mask codes shared with the Python side (row attention / row_logits).
enum Mask : int64_t { kNoMask = 0, kLower = 1, kUpper = 2 };

// Keys [lo, hi) that query i may attend (the mask keeps a contiguous range of keys).
inline void key_range(int64_t i, int64_t kv_len, int64_t mask, int64_t* lo, int64_t* hi) {
  *lo = mask == kUpper ? i : 0;
  *hi = mask == kLower ? std::min(i + 1, kv_len) : kv_len;
}

// The kernels trust shapes: every entry point checks device, dtype, sizes (and contiguity where a
// tensor is indexed flat) of all its tensors first.
void check(const at::Tensor& t, const char* name, at::ScalarType dtype, at::IntArrayRef sizes,
           bool contiguous = false);

// ---- kernel entry points (registered in bindings.cpp) ----

void window_attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& table,
                              const at::Tensor& out, const at::Tensor& lse, int64_t window, int64_t shift,
                              double scale);
void window_attention_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k,
                               const at::Tensor& v, const at::Tensor& table, const at::Tensor& lse,
                               const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dv,
                               const at::Tensor& dtable, int64_t window, int64_t shift, double scale);

void row_attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pq,
                           const at::Tensor& pk, const at::Tensor& out, const at::Tensor& lse, double scale,
                           int64_t kv_len, int64_t mask);
void row_attention_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k,
                            const at::Tensor& v, const at::Tensor& pq, const at::Tensor& pk, const at::Tensor& lse,
                            const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dv, const at::Tensor& dpq,
                            const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask);
void row_logits_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk,
                        const at::Tensor& out, double scale, int64_t kv_len, int64_t mask);
void row_logits_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq,
                         const at::Tensor& pk, const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dpq,
                         const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask);

void sinkhorn_forward(const at::Tensor& scores, const at::Tensor& phi, const at::Tensor& out,
                      const at::Tensor& u_hist, const at::Tensor& v_hist, int64_t iters);
void sinkhorn_backward(const at::Tensor& grad_out, const at::Tensor& scores, const at::Tensor& phi,
                       const at::Tensor& u_hist, const at::Tensor& v_hist, const at::Tensor& dscores,
                       const at::Tensor& dphi, int64_t iters);

}  // namespace aau
