// Shared pieces of the CPU kernels: the vectorisable exp, 16-lane vector values (Lanes) with
// their reductions, the register-tiled small_gemm, strided gathers, streaming row stores and
// register transposes, the fixed blocking used for deterministic reductions, and the kernel
// entry points that bindings.cpp registers as torch ops.
//
// Every kernel is templated on the compute type (float, or double for the float64 tests) and
// reads its inputs through their strides; outputs are preallocated contiguous tensors that the
// kernel overwrites completely.
#pragma once

#include <ATen/Dispatch.h>
#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>

#if defined(__AVX512F__)
#include <immintrin.h>
#endif

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <limits>
#include <type_traits>
#include <utility>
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

// Cephes' expf: x = k·ln2 + r, |r| <= ln2/2, a degree-6 polynomial for e^r (about 2 ulp), 2^k assembled
// in the exponent bits; inputs below -87 (the float range, -inf included) give exactly 0. Plain C, so
// that GCC vectorises loops that call it (std::exp does not vectorise without -ffast-math, which would
// also break the -inf handling); exp_fast(Lanes<float>) below is the same computation on a vector.
namespace cephes {
constexpr float kLog2e = 1.44269504088896341f;
constexpr float kLn2Hi = 0.693359375f;
constexpr float kLn2Lo = -2.12194440e-4f;
constexpr float kRound = 12582912.0f;  // 1.5·2^23: adding and subtracting rounds to an integer
constexpr float kLow = -87.0f, kHigh = 88.0f;
constexpr float kP0 = 1.9875691500e-4f, kP1 = 1.3981999507e-3f, kP2 = 8.3334519073e-3f, kP3 = 4.1665795894e-2f,
                kP4 = 1.6666665459e-1f, kP5 = 5.0000001201e-1f;  // e^r ≈ 1 + r + r²·(kP5 + r·(kP4 + ... r·kP0))
}  // namespace cephes

inline float exp_fast(float x) {
  using namespace cephes;
  const float clamped = std::min(std::max(x, kLow), kHigh);
  const float k = (clamped * kLog2e + kRound) - kRound;
  const float r = (clamped - k * kLn2Hi) - k * kLn2Lo;
  float p = kP0;
  p = p * r + kP1;
  p = p * r + kP2;
  p = p * r + kP3;
  p = p * r + kP4;
  p = p * r + kP5;
  p = p * r * r + r + 1.0f;
  const int32_t bits = (static_cast<int32_t>(k) + 127) << 23;
  float two_k;
  std::memcpy(&two_k, &bits, sizeof(two_k));
  return x < kLow ? 0.0f : p * two_k;
}

// float64 is the test path: exactness over speed.
inline double exp_fast(double x) {
  return std::exp(x);
}

// kLanes consecutive elements as one GCC vector value: a single AVX-512 register for float (the
// compiler splits it where the target has narrower vectors). Used where the auto-vectoriser's
// choices are not good enough: register tiles (GCC's default tuning on this class of CPU prefers
// 256-bit vectors for auto-vectorised loops) and the exp of whole score rows.
template <typename T>
struct LaneVector;
template <>
struct LaneVector<float> {
  typedef float type __attribute__((vector_size(kLanes * sizeof(float))));
  typedef int32_t bits __attribute__((vector_size(kLanes * sizeof(float))));
};
template <>
struct LaneVector<double> {
  typedef double type __attribute__((vector_size(kLanes * sizeof(double))));
  typedef int64_t bits __attribute__((vector_size(kLanes * sizeof(double))));
};
template <typename T>
using Lanes = typename LaneVector<T>::type;
// Without AVX-512, GCC warns that passing or returning a 64-byte vector changes the ABI. Every
// function taking or returning Lanes is inline, so no such call crosses a translation unit.
#pragma GCC diagnostic ignored "-Wpsabi"

template <typename T>
inline Lanes<T> load_lanes(const T* p) {
  Lanes<T> v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
template <typename T>
inline void store_lanes(T* p, const Lanes<T>& v) {
  std::memcpy(p, &v, sizeof(v));
}
// x in every lane (x − 0 is exact, −0 and ±inf included, and compiles to a broadcast).
template <typename T>
inline Lanes<T> splat(T x) {
  return x - Lanes<T>{};
}

// Lane shuffles with their indices fixed at compile time (a pack over the lane numbers J), so
// that each is a single permute instruction.
using LaneNumbers = std::make_integer_sequence<int64_t, kLanes>;

// v rotated down by `Width` lanes.
template <int64_t Width, typename V, int64_t... J>
inline V rotated(const V& v, std::integer_sequence<int64_t, J...>) {
  return __builtin_shufflevector(v, v, ((J + Width) % kLanes)...);
}

// Σ and max of the lanes, as fixed trees (4 dependent steps instead of 16; the same bits on every
// call).
template <typename T>
inline T lane_sum(const Lanes<T>& lanes) {
  Lanes<T> v = lanes;
  v += rotated<8>(v, LaneNumbers{});
  v += rotated<4>(v, LaneNumbers{});
  v += rotated<2>(v, LaneNumbers{});
  v += rotated<1>(v, LaneNumbers{});
  return v[0];
}
template <typename T>
inline T lane_max(const Lanes<T>& lanes) {
  Lanes<T> v = lanes;
  Lanes<T> r = rotated<8>(v, LaneNumbers{});
  v = v > r ? v : r;
  r = rotated<4>(v, LaneNumbers{});
  v = v > r ? v : r;
  r = rotated<2>(v, LaneNumbers{});
  v = v > r ? v : r;
  r = rotated<1>(v, LaneNumbers{});
  v = v > r ? v : r;
  return v[0];
}

// exp_fast(float) on every lane (the same results).
inline Lanes<float> exp_fast(const Lanes<float>& x) {
  using namespace cephes;
  using Bits = LaneVector<float>::bits;
  const Lanes<float> low = splat(kLow), high = splat(kHigh);
  // No clamp at kLow: the inputs it would change give 0 through the final select anyway (what the
  // polynomial makes of them is discarded); NaN passes through as in the scalar version.
  const Lanes<float> clamped = x > high ? high : x;
  const Lanes<float> k = (clamped * kLog2e + kRound) - kRound;
  const Lanes<float> r = (clamped - k * kLn2Hi) - k * kLn2Lo;
  Lanes<float> p = splat(kP0);
  p = p * r + kP1;
  p = p * r + kP2;
  p = p * r + kP3;
  p = p * r + kP4;
  p = p * r + kP5;
  p = p * r * r + r + 1.0f;
  const Bits bits = (__builtin_convertvector(k, Bits) + 127) << 23;
  Lanes<float> two_k;
  std::memcpy(&two_k, &bits, sizeof(two_k));
  return x < low ? splat(0.0f) : p * two_k;
}

inline Lanes<double> exp_fast(const Lanes<double>& x) {
  Lanes<double> e;
  for (int64_t i = 0; i < kLanes; ++i) e[i] = std::exp(x[i]);
  return e;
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

// One R × V·kLanes tile of C (+)= A·B with A(i, l) = a[i·a_row + l·a_col]: R·V vector
// accumulators held in registers over the whole depth loop, each step one broadcast of A per row
// and V vector loads of B.
template <int R, int V, typename T>
inline void gemm_tile(int64_t depth, const T* a, int64_t a_row, int64_t a_col, const T* b, int64_t ldb, T* c,
                      int64_t ldc, bool accumulate) {
  Lanes<T> acc[R][V];
#pragma GCC unroll 8
  for (int i = 0; i < R; ++i)
#pragma GCC unroll 4
    for (int j = 0; j < V; ++j) acc[i][j] = accumulate ? load_lanes(c + i * ldc + j * kLanes) : Lanes<T>{};
  for (int64_t l = 0; l < depth; ++l) {
    Lanes<T> bl[V];
#pragma GCC unroll 4
    for (int j = 0; j < V; ++j) bl[j] = load_lanes(b + l * ldb + j * kLanes);
#pragma GCC unroll 8
    for (int i = 0; i < R; ++i) {
      const T ail = a[i * a_row + l * a_col];
#pragma GCC unroll 4
      for (int j = 0; j < V; ++j) acc[i][j] += ail * bl[j];
    }
  }
#pragma GCC unroll 8
  for (int i = 0; i < R; ++i)
#pragma GCC unroll 4
    for (int j = 0; j < V; ++j) store_lanes(c + i * ldc + j * kLanes, acc[i][j]);
}

// C[i][j] (+)= Σ_l A(i, l)·B[l][j] for i < rows, j < cols, where A(i, l) = a[i·a_row + l·a_col]
// (a_row = 1 reads A transposed). rows must be a multiple of kRowTile and cols of kLanes (the
// callers pad their buffers with zeros). This is the building block of the attention kernels:
// scores, weighted sums and all their gradients are such products of per-thread buffers. Wide
// products (score rows) go in 4 × 64 tiles, narrow ones (channel rows) in 8 × 16 tiles: 16 or 8
// independent accumulators hide the FMA latency, and the loads per FMA stay within what the core
// issues. Each element of C is summed over l in order, whatever the tile.
template <typename T>
inline void small_gemm(int64_t rows, int64_t cols, int64_t depth, const T* a, int64_t a_row, int64_t a_col,
                       const T* b, int64_t ldb, T* c, int64_t ldc, bool accumulate) {
  constexpr int64_t kWide = 4 * kLanes;
  int64_t j0 = 0;
  for (; j0 + kWide <= cols; j0 += kWide)
    for (int64_t i0 = 0; i0 < rows; i0 += kRowTile)
      gemm_tile<kRowTile, 4>(depth, a + i0 * a_row, a_row, a_col, b + j0, ldb, c + i0 * ldc + j0, ldc, accumulate);
  for (; j0 < cols; j0 += kLanes) {
    int64_t i0 = 0;
    for (; i0 + 2 * kRowTile <= rows; i0 += 2 * kRowTile)
      gemm_tile<2 * kRowTile, 1>(depth, a + i0 * a_row, a_row, a_col, b + j0, ldb, c + i0 * ldc + j0, ldc,
                                 accumulate);
    for (; i0 < rows; i0 += kRowTile)
      gemm_tile<kRowTile, 1>(depth, a + i0 * a_row, a_row, a_col, b + j0, ldb, c + i0 * ldc + j0, ldc, accumulate);
  }
}

// dst[j] = src[j·stride], j < n; whole vectors where the row is contiguous (the rows are a vector
// or two long: a call to memcpy, which GCC makes of a plain copy loop, costs more than the copy).
template <typename T>
inline void gather(T* __restrict__ dst, const T* __restrict__ src, int64_t n, int64_t stride) {
  int64_t j = 0;
  if (stride == 1)
    for (; j + kLanes <= n; j += kLanes) store_lanes(dst + j, load_lanes(src + j));
  for (; j < n; ++j) dst[j] = src[j * stride];
}

// dst[j·stride] = src[j], j < n (as gather).
template <typename T>
inline void scatter(T* __restrict__ dst, const T* __restrict__ src, int64_t n, int64_t stride) {
  int64_t j = 0;
  if (stride == 1)
    for (; j + kLanes <= n; j += kLanes) store_lanes(dst + j, load_lanes(src + j));
  for (; j < n; ++j) dst[j * stride] = src[j];
}

// An output row written once and not read back: where it is one aligned 64-byte line of float
// (d = 16), a non-temporal store (AVX-512), which writes the line without first reading it from
// memory; otherwise as scatter. stream_fence() orders these stores before the kernel returns.
template <typename T>
inline void stream_row(T* dst, const T* src, int64_t n, int64_t stride) {
#if defined(__AVX512F__)
  if constexpr (std::is_same_v<T, float>) {
    if (n == kLanes && stride == 1 && reinterpret_cast<uintptr_t>(dst) % 64 == 0) {
      _mm512_stream_ps(dst, _mm512_loadu_ps(src));
      return;
    }
  }
#endif
  scatter(dst, src, n, stride);
}

inline void stream_fence() {
#if defined(__AVX512F__)
  _mm_sfence();
#endif
}

// One stage of the block transpose below: exchanges bit `Bit` of the row index with the same bit
// of the column index between rows a (bit clear) and b (bit set).
template <int64_t Bit, typename V, int64_t... J>
inline void exchange_bit(V& a, V& b, std::integer_sequence<int64_t, J...>) {
  const V low = __builtin_shufflevector(a, b, ((J & Bit) ? kLanes + (J ^ Bit) : J)...);
  const V high = __builtin_shufflevector(a, b, ((J & Bit) ? kLanes + J : (J ^ Bit))...);
  a = low;
  b = high;
}

template <int64_t Bit, typename V>
inline void exchange_bit_all_rows(V (&r)[kLanes]) {
#pragma GCC unroll 16
  for (int64_t i = 0; i < kLanes; ++i)
    if (!(i & Bit)) exchange_bit<Bit>(r[i], r[i | Bit], LaneNumbers{});
}

// dst[j][i] = src[i][j] for one kLanes × kLanes block (rows of stride lds and ldd), in registers:
// four stages of two-source lane shuffles.
template <typename T>
inline void transpose_block(const T* src, int64_t lds, T* dst, int64_t ldd) {
  Lanes<T> r[kLanes];
#pragma GCC unroll 16
  for (int64_t i = 0; i < kLanes; ++i) r[i] = load_lanes(src + i * lds);
  exchange_bit_all_rows<1>(r);
  exchange_bit_all_rows<2>(r);
  exchange_bit_all_rows<4>(r);
  exchange_bit_all_rows<8>(r);
#pragma GCC unroll 16
  for (int64_t i = 0; i < kLanes; ++i) store_lanes(dst + i * ldd, r[i]);
}

// dst[c][t] = src[t][c] for t < rows, c < cols (multiples of kLanes; rows of stride lds and ldd).
template <typename T>
inline void transpose(const T* src, int64_t lds, T* dst, int64_t ldd, int64_t rows, int64_t cols) {
  for (int64_t t0 = 0; t0 < rows; t0 += kLanes)
    for (int64_t c0 = 0; c0 < cols; c0 += kLanes) transpose_block(src + t0 * lds + c0, lds, dst + c0 * ldd + t0, ldd);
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
