// Swin window attention on the CPU (SPEC §1.1), forward and backward.
//
// One task per window (all heads): the window's tokens are found by index arithmetic on the
// padded, rolled grid (no padded, rolled or partitioned tensor exists), q, k, v of one head are
// gathered into per-thread buffers padded to whole vectors, and the scores S = Q·Kᵀ, the softmax
// (bias and region mask added row by row, on 16-lane vectors) and O = P·V are computed there
// (small_gemm register tiles, one [M²][64] score buffer for M = 7). While a window computes, the
// next window's rows are prefetched a token per softmax row; output rows are streamed. The
// backward recomputes P from the saved per-query log-sum-exp, gets dP = dO·Vᵀ, then P, δ and
// dS in one row sweep; the bias-table gradient is summed per block of windows (common.h).
#include "common.h"

namespace aau {
namespace {

// Element strides of a [B, H, W, heads, d] tensor.
struct Image {
  int64_t b, y, x, h, c;
  explicit Image(const at::Tensor& t)
      : b(t.stride(0)), y(t.stride(1)), x(t.stride(2)), h(t.stride(3)), c(t.stride(4)) {}
  int64_t at(int64_t bi, int64_t yi, int64_t xi, int64_t hi) const { return bi * b + yi * y + xi * x + hi * h; }
};

// The padded (and rolled) window grid of one call.
struct WindowGrid {
  int64_t batch, height, width, heads, dim, m, hp, wp, rows, cols, sigma;

  WindowGrid(const at::Tensor& q, int64_t window, int64_t shift)
      : batch(q.size(0)), height(q.size(1)), width(q.size(2)), heads(q.size(3)), dim(q.size(4)), m(window) {
    hp = (height + m - 1) / m * m;
    wp = (width + m - 1) / m * m;
    rows = hp / m;
    cols = wp / m;
    sigma = (shift > 0 && (hp > m || wp > m)) ? shift : 0;  // SPEC §1.1 step 2
  }
  int64_t windows() const { return batch * rows * cols; }
  int64_t tokens() const { return m * m; }
  int64_t padded_tokens() const { return round_up(tokens(), kLanes); }  // score row length
  // Swin region along one axis of the rolled grid: [0, n−M) → 0, [n−M, n−σ) → 1, [n−σ, n) → 2.
  int64_t part(int64_t pos, int64_t n) const { return (pos >= n - m) + (pos >= n - sigma); }
};

// Tokens of one window: region label (−1: padded; −2: the slots beyond M² that pad score rows to
// whole vectors, never attended), pixel index in [B, H, W] and element offset (head 0, channel 0)
// in each tensor the kernel touches, computed once per window for all heads. Token t = ya·M + xa
// sits at rolled position (py, px) = (wy·M + ya, wx·M + xa), i.e. at original
// ((py + σ) mod Hp, (px + σ) mod Wp).
struct WindowTokens {
  std::vector<int32_t> label;
  std::vector<int64_t> pixel, offsets;  // offsets: [tensor][token]
  std::vector<Image> images;

  WindowTokens(const WindowGrid& g, std::vector<Image> tensors)
      : label(g.padded_tokens(), -2), pixel(g.tokens()), offsets(tensors.size() * g.tokens()),
        images(std::move(tensors)) {}

  void locate(const WindowGrid& g, int64_t window) {
    const int64_t n = g.tokens(), batch_index = window / (g.rows * g.cols);
    const int64_t wy = window / g.cols % g.rows, wx = window % g.cols;
    for (int64_t ya = 0; ya < g.m; ++ya) {
      const int64_t py = wy * g.m + ya, yo = (py + g.sigma) % g.hp;
      const int64_t row_part = g.sigma > 0 ? g.part(py, g.hp) * 3 : 0;
      for (int64_t xa = 0; xa < g.m; ++xa) {
        const int64_t px = wx * g.m + xa, xo = (px + g.sigma) % g.wp, t = ya * g.m + xa;
        const bool valid = yo < g.height && xo < g.width;
        label[t] = valid ? static_cast<int32_t>(row_part + (g.sigma > 0 ? g.part(px, g.wp) : 0)) : -1;
        if (!valid) continue;
        pixel[t] = (batch_index * g.height + yo) * g.width + xo;
        for (size_t i = 0; i < images.size(); ++i) offsets[i * n + t] = images[i].at(batch_index, yo, xo, 0);
      }
    }
  }
  bool valid(int64_t t) const { return t < static_cast<int64_t>(pixel.size()) && label[t] >= 0; }
  // Offset of valid token t, head h, in tensor i.
  int64_t offset(size_t i, int64_t t, int64_t h) const { return offsets[i * pixel.size() + t] + h * images[i].h; }
  // Index of valid token t in a contiguous [B, H, W, heads] tensor (the saved log-sum-exp).
  int64_t flat(const WindowGrid& g, int64_t t, int64_t h) const { return pixel[t] * g.heads + h; }
};

// [a][b] -> table row of the offset between tokens a = (ya, xa) and b = (yb, xb) of an M×M window.
std::vector<int32_t> relative_index(int64_t m) {
  std::vector<int32_t> index(m * m * m * m);
  for (int64_t a = 0; a < m * m; ++a)
    for (int64_t b = 0; b < m * m; ++b)
      index[a * m * m + b] = static_cast<int32_t>((a / m - b / m + m - 1) * (2 * m - 1) + (a % m - b % m + m - 1));
  return index;
}

// bias[h][a][b] = table[relative_index(a, b), h], rows padded to np.
template <typename T>
std::vector<T> expand_bias(const at::Tensor& table, const WindowGrid& g, const std::vector<int32_t>& rel) {
  const int64_t n = g.tokens(), np = g.padded_tokens();
  const T* tp = table.data_ptr<T>();
  std::vector<T> bias(g.heads * n * np, T(0));
  for (int64_t h = 0; h < g.heads; ++h)
    for (int64_t a = 0; a < n; ++a)
      for (int64_t b = 0; b < n; ++b)
        bias[(h * n + a) * np + b] = tp[rel[a * n + b] * table.stride(0) + h * table.stride(1)];
  return bias;
}

// Per-thread buffers of one window and head. Token rows are padded to nr (a multiple of
// kRowTile; np for keys and values) and channels to dp (a multiple of kLanes), with zeros, as
// small_gemm needs: row-major [nr][dp] token rows, transposed [dp][np] keys/values, [nr][np] score
// rows (P) and their gradients; `result` holds O in the forward and dQ in the backward; the key
// labels as T (compared lane-wise with a query's label). The backward also keeps the bias
// gradient summed over the windows of a block, dense [heads][M²][np].
template <typename T>
struct WindowBuffers {
  int64_t nr, np, dp;
  std::vector<T> q, k, v, go, k_t, v_t, scores, grads, result, dk, dv, key_label, dbias;
  WindowBuffers(const WindowGrid& g, bool backward)
      : nr(round_up(g.tokens(), kRowTile)), np(g.padded_tokens()), dp(round_up(g.dim, kLanes)),
        q(nr * dp), k(np * dp), v(np * dp), k_t(dp * np), scores(nr * np), result(nr * dp), key_label(np) {
    if (backward) {
      go.resize(nr * dp);
      v_t.resize(dp * np);
      grads.resize(nr * np);
      dk.resize(nr * dp);
      dv.resize(nr * dp);
      dbias.resize(g.heads * g.tokens() * np);
    }
  }
  void set_labels(const WindowTokens& tok) {
    for (int64_t b = 0; b < np; ++b) key_label[b] = static_cast<T>(tok.label[b]);
  }
};

// rows[t][c] = tensor i (data src)'s row of token t, head h, times factor for valid tokens, 0
// otherwise (rows of stride ld, a multiple of kLanes; the channels beyond d stay zero); with
// `transposed`, also transposed[c][t] (rows of stride np).
template <typename T>
void gather_tokens(const WindowGrid& g, const WindowTokens& tok, size_t i, const T* src, int64_t h, T factor,
                   T* rows, int64_t ld, T* transposed = nullptr) {
  for (int64_t t = 0; t < g.tokens(); ++t) {
    T* r = rows + t * ld;
    if (!tok.valid(t)) {
      std::fill(r, r + g.dim, T(0));
      continue;
    }
    gather(r, src + tok.offset(i, t, h), g.dim, tok.images[i].c);
    if (factor != T(1))
      for (int64_t c = 0; c < ld; c += kLanes) store_lanes(r + c, load_lanes(r + c) * factor);
  }
  if (transposed) transpose(rows, ld, transposed, g.padded_tokens(), g.padded_tokens(), ld);
}

// Requests the cache lines of token t's head-h row in the first N tensors of tok, into L2, if t
// is valid. A window's rows are short strided runs that the hardware prefetchers do not follow,
// so the kernels ask for the next window's rows while they compute on this one, a token at a
// time inside the row loops: a burst of prefetches would stall on the core's few outstanding
// misses instead of overlapping the arithmetic. (Outputs are not prefetched: stream_row writes
// them without reading.) Always inlined: GCC deduces that a function which only prefetches is
// const and deletes its calls.
template <typename T, size_t N>
__attribute__((always_inline)) inline void prefetch_token(const WindowTokens& tok, int64_t t, int64_t h, int64_t dim,
                                                          const T* const (&tensors)[N]) {
  constexpr uintptr_t kLine = 64;
  if (!tok.valid(t)) return;
  for (size_t i = 0; i < N; ++i) {
    const int64_t stride = tok.images[i].c;
    const T* row = tensors[i] + tok.offset(i, t, h);
    // the lines from the row's first to its last element; channel by channel if not contiguous
    const uintptr_t first = reinterpret_cast<uintptr_t>(row), last = reinterpret_cast<uintptr_t>(row + (dim - 1) * stride);
    const uintptr_t step = stride == 1 ? kLine : std::max<uintptr_t>(1, stride * sizeof(T));  // stride 0: one element
    for (uintptr_t address = stride == 1 ? first & ~(kLine - 1) : first; address <= last; address += step)
      __builtin_prefetch(reinterpret_cast<const void*>(address), 0, 2);
  }
}

// Logits of keys j..j+kLanes of row a: S + bias where the key is in a's region, −inf elsewhere.
template <typename T>
inline Lanes<T> masked_logits(const T* s, const T* bias_row, const T* key_label, const Lanes<T>& query_label,
                              int64_t j) {
  const Lanes<T> logits = load_lanes(s + j) + load_lanes(bias_row + j);
  return load_lanes(key_label + j) == query_label ? logits : splat(neg_inf<T>());
}

// Row a of the forward's softmax, in place: s = q_a·K (scaled) -> P_a = softmax(S + bias) over the
// keys of a's region. Returns the log-sum-exp. Three sweeps over the row, in L1: logits and their
// max; exp and its sum; scaling by 1/sum.
template <typename T>
T softmax_forward_row(T* s, const T* bias_row, const T* key_label, T label, int64_t np) {
  const Lanes<T> query_label = splat(label);
  Lanes<T> top_lanes = splat(neg_inf<T>());
  for (int64_t j = 0; j < np; j += kLanes) {
    const Lanes<T> logits = masked_logits(s, bias_row, key_label, query_label, j);
    store_lanes(s + j, logits);
    top_lanes = top_lanes > logits ? top_lanes : logits;
  }
  const T top = lane_max<T>(top_lanes);
  Lanes<T> sum_lanes = {};
  for (int64_t j = 0; j < np; j += kLanes) {
    const Lanes<T> p = exp_fast(load_lanes(s + j) - top);
    store_lanes(s + j, p);
    sum_lanes += p;
  }
  const T sum = lane_sum<T>(sum_lanes), inv = T(1) / sum;
  for (int64_t j = 0; j < np; j += kLanes) store_lanes(s + j, load_lanes(s + j) * inv);
  return top + std::log(sum);
}

template <typename T>
void forward_impl(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& table,
                  const at::Tensor& out, const at::Tensor& lse, int64_t window, int64_t shift, double scale) {
  const WindowGrid g(q, window, shift);
  const int64_t n = g.tokens(), np = g.padded_tokens(), d = g.dim;
  const std::vector<int32_t> rel = relative_index(g.m);
  const std::vector<T> bias = expand_bias<T>(table, g, rel);
  const Image sq(q), sk(k), sv(v), so(out);
  const T *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>(), *vp = v.data_ptr<T>();
  T *op = out.data_ptr<T>(), *lp = lse.data_ptr<T>();

  const T* const inputs[] = {qp, kp, vp};  // tensors 0..2 of WindowTokens, then out

  at::parallel_for(0, g.windows(), 1, [&](int64_t begin, int64_t end) {
    WindowTokens tok(g, {sq, sk, sv, so}), next = tok;
    WindowBuffers<T> buf(g, false);
    const int64_t dp = buf.dp, nr = buf.nr;
    next.locate(g, begin);
    for (int64_t w = begin; w < end; ++w) {
      std::swap(tok, next);
      const bool prefetch = w + 1 < end;
      if (prefetch) next.locate(g, w + 1);
      buf.set_labels(tok);
      for (int64_t h = 0; h < g.heads; ++h) {
        const T* bias_head = bias.data() + h * n * np;
        gather_tokens(g, tok, 0, qp, h, static_cast<T>(scale), buf.q.data(), dp);
        gather_tokens(g, tok, 1, kp, h, T(1), buf.k.data(), dp, buf.k_t.data());
        gather_tokens(g, tok, 2, vp, h, T(1), buf.v.data(), dp);
        // S = Q·Kᵀ, then softmax rows in place (bias added there); padded queries get zero rows
        small_gemm(nr, np, d, buf.q.data(), dp, int64_t(1), buf.k_t.data(), np, buf.scores.data(), np, false);
        for (int64_t a = 0; a < nr; ++a) {
          if (prefetch) prefetch_token(next, a, h, d, inputs);
          T* p = buf.scores.data() + a * np;
          if (!tok.valid(a)) {
            std::fill(p, p + np, T(0));
            continue;
          }
          lp[tok.flat(g, a, h)] = softmax_forward_row(p, bias_head + a * np, buf.key_label.data(), buf.key_label[a], np);
        }
        // O = P·V
        small_gemm(nr, dp, n, buf.scores.data(), np, int64_t(1), buf.v.data(), dp, buf.result.data(), dp, false);
        for (int64_t a = 0; a < n; ++a)
          if (tok.valid(a))
            stream_row(op + tok.offset(3, a, h), buf.result.data() + a * dp, d, so.c);
      }
    }
    stream_fence();
  });
}

// Row a of the backward's softmax step. In: s = q_a·K (scaled), g = dO_a·Vᵀ; out: s = P_a, g = dS_a,
// and dS_a added to the row's bias gradient. P = exp(S + bias − lse) on the keys of a's region (0
// elsewhere) and dS = P ⊙ (dP − δ) with δ = Σ_b P dP: one pass computes P and δ, a second dS,
// both over a row that stays in L1.
template <typename T>
void softmax_backward_row(T* s, T* g, const T* bias_row, const T* key_label, T label, T lse, T* dbias_row,
                          int64_t np) {
  const Lanes<T> query_label = splat(label);
  Lanes<T> delta_lanes = {};
  for (int64_t j = 0; j < np; j += kLanes) {
    const Lanes<T> p = exp_fast(masked_logits(s, bias_row, key_label, query_label, j) - lse);
    store_lanes(s + j, p);
    delta_lanes += p * load_lanes(g + j);
  }
  const T delta = lane_sum<T>(delta_lanes);
  for (int64_t j = 0; j < np; j += kLanes) {
    const Lanes<T> ds = load_lanes(s + j) * (load_lanes(g + j) - delta);
    store_lanes(g + j, ds);
    store_lanes(dbias_row + j, load_lanes(dbias_row + j) + ds);
  }
}

template <typename T>
void backward_impl(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                   const at::Tensor& table, const at::Tensor& lse, const at::Tensor& dq, const at::Tensor& dk,
                   const at::Tensor& dv, const at::Tensor& dtable, int64_t window, int64_t shift, double scale) {
  const WindowGrid g(q, window, shift);
  const int64_t n = g.tokens(), np = g.padded_tokens(), d = g.dim;
  const std::vector<int32_t> rel = relative_index(g.m);
  const std::vector<T> bias = expand_bias<T>(table, g, rel);
  const Image sg(grad_out), sq(q), sk(k), sv(v), sdq(dq), sdk(dk), sdv(dv);
  const T *gp = grad_out.data_ptr<T>(), *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>(), *vp = v.data_ptr<T>();
  const T* lp = lse.data_ptr<T>();
  T *dqp = dq.data_ptr<T>(), *dkp = dk.data_ptr<T>(), *dvp = dv.data_ptr<T>();
  const T scale_t = static_cast<T>(scale);

  // Bias gradient: per block of windows, the d logits are summed as a dense [heads][M²][np] array
  // (vector adds), then folded into the block's [(2M−1)², heads] partial table; the partials are
  // added in block order at the end. At least 8 windows per block: the fold (M⁴ scalar adds per
  // head) costs about a third of a window's work.
  const Blocks blocks(g.windows(), 8, 32);
  const int64_t table_size = dtable.numel();
  std::vector<T> partials(blocks.count * table_size, T(0));

  const T* const inputs[] = {qp, kp, vp, gp};  // tensors 0..3 of WindowTokens, then dq, dk, dv

  at::parallel_for(0, blocks.count, 1, [&](int64_t first, int64_t last) {
    WindowTokens tok(g, {sq, sk, sv, sg, sdq, sdk, sdv}), next = tok;
    WindowBuffers<T> buf(g, true);
    const int64_t dp = buf.dp, nr = buf.nr, end = blocks.end(last - 1, g.windows());
    next.locate(g, blocks.begin(first));
    for (int64_t blk = first; blk < last; ++blk) {
      for (int64_t w = blocks.begin(blk); w < blocks.end(blk, g.windows()); ++w) {
        std::swap(tok, next);
        const bool prefetch = w + 1 < end;
        if (prefetch) next.locate(g, w + 1);
        buf.set_labels(tok);
        for (int64_t h = 0; h < g.heads; ++h) {
          const T* bias_head = bias.data() + h * n * np;
          T* dbias_head = buf.dbias.data() + h * n * np;
          gather_tokens(g, tok, 0, qp, h, scale_t, buf.q.data(), dp);
          gather_tokens(g, tok, 1, kp, h, T(1), buf.k.data(), dp, buf.k_t.data());
          gather_tokens(g, tok, 2, vp, h, T(1), buf.v.data(), dp, buf.v_t.data());
          gather_tokens(g, tok, 3, gp, h, T(1), buf.go.data(), dp);
          // S = Q·Kᵀ (bias added per row below), dP = dO·Vᵀ
          small_gemm(nr, np, d, buf.q.data(), dp, int64_t(1), buf.k_t.data(), np, buf.scores.data(), np, false);
          small_gemm(nr, np, d, buf.go.data(), dp, int64_t(1), buf.v_t.data(), np, buf.grads.data(), np, false);
          // scores -> P, grads -> dS; padded queries get zero rows
          for (int64_t a = 0; a < nr; ++a) {
            if (prefetch) prefetch_token(next, a, h, d, inputs);
            T* p = buf.scores.data() + a * np;
            T* ds = buf.grads.data() + a * np;
            if (!tok.valid(a)) {
              std::fill(p, p + np, T(0));
              std::fill(ds, ds + np, T(0));
              continue;
            }
            softmax_backward_row(p, ds, bias_head + a * np, buf.key_label.data(), buf.key_label[a],
                                 lp[tok.flat(g, a, h)], dbias_head + a * np, np);
          }
          // dQ = scale·dS·K, dK = dSᵀ·(scale·Q), dV = Pᵀ·dO
          small_gemm(nr, dp, n, buf.grads.data(), np, int64_t(1), buf.k.data(), dp, buf.result.data(), dp, false);
          small_gemm(nr, dp, n, buf.grads.data(), int64_t(1), np, buf.q.data(), dp, buf.dk.data(), dp, false);
          small_gemm(nr, dp, n, buf.scores.data(), int64_t(1), np, buf.go.data(), dp, buf.dv.data(), dp, false);
          for (int64_t t = 0; t < n; ++t) {
            if (!tok.valid(t)) continue;
            T* dqt = buf.result.data() + t * dp;
            for (int64_t c = 0; c < d; ++c) dqt[c] *= scale_t;
            stream_row(dqp + tok.offset(4, t, h), dqt, d, sdq.c);
            stream_row(dkp + tok.offset(5, t, h), buf.dk.data() + t * dp, d, sdk.c);
            stream_row(dvp + tok.offset(6, t, h), buf.dv.data() + t * dp, d, sdv.c);
          }
        }
      }
      // fold the block's dense bias gradient into its table partial, then clear it
      T* partial = partials.data() + blk * table_size;
      for (int64_t h = 0; h < g.heads; ++h)
        for (int64_t a = 0; a < n; ++a) {
          const T* row = buf.dbias.data() + (h * n + a) * np;
          const int32_t* rel_row = rel.data() + a * n;
          for (int64_t b = 0; b < n; ++b) partial[rel_row[b] * g.heads + h] += row[b];
        }
      std::fill(buf.dbias.begin(), buf.dbias.end(), T(0));
    }
    stream_fence();
  });

  sum_partials(partials.data(), blocks.count, table_size, dtable.data_ptr<T>());
}

void check_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& table,
                  int64_t window, int64_t shift) {
  TORCH_CHECK(q.dim() == 5, "q must be [B, H, W, heads, d]");
  TORCH_CHECK(window >= 1 && shift >= 0 && shift < window, "need window >= 1 and 0 <= shift < window");
  const auto dtype = q.scalar_type();
  check(q, "q", dtype, q.sizes());
  check(k, "k", dtype, q.sizes());
  check(v, "v", dtype, q.sizes());
  check(table, "table", dtype, {(2 * window - 1) * (2 * window - 1), q.size(3)});
}

}  // namespace

void window_attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& table,
                              const at::Tensor& out, const at::Tensor& lse, int64_t window, int64_t shift,
                              double scale) {
  check_inputs(q, k, v, table, window, shift);
  check(out, "out", q.scalar_type(), q.sizes());
  check(lse, "lse", q.scalar_type(), q.sizes().slice(0, 4), true);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "window_attention_forward",
                             [&] { forward_impl<scalar_t>(q, k, v, table, out, lse, window, shift, scale); });
}

void window_attention_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k,
                               const at::Tensor& v, const at::Tensor& table, const at::Tensor& lse,
                               const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dv,
                               const at::Tensor& dtable, int64_t window, int64_t shift, double scale) {
  check_inputs(q, k, v, table, window, shift);
  const auto dtype = q.scalar_type();
  check(grad_out, "grad_out", dtype, q.sizes());
  check(lse, "lse", dtype, q.sizes().slice(0, 4), true);
  check(dq, "dq", dtype, q.sizes());
  check(dk, "dk", dtype, q.sizes());
  check(dv, "dv", dtype, q.sizes());
  check(dtable, "dtable", dtype, table.sizes(), true);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "window_attention_backward", [&] {
    backward_impl<scalar_t>(grad_out, q, k, v, table, lse, dq, dk, dv, dtable, window, shift, scale);
  });
}

}  // namespace aau
