// Epipolar row attention and its matching scores on the CPU (SPEC §1.2), forward and backward.
//
// logit_ij = scale·(q_i·k_j + q_i·pk[j−i] + pq[i−j]·k_j). Per image row and head the keys are
// stored transposed ([channels][keys]) and the tables transposed too, pq reversed along the
// offset axis, so that both table terms of query i read one contiguous run of table columns
// that advances with j: pk[j−i] and pq[i−j] sit at column first_column(i) + j. Queries go in
// tiles of kRowTile: a tile's scores over its keys (the masks keep a contiguous range per
// query) are kRowTile × kLanes register tiles of three multiply-adds per channel, query ii
// reading the tables ii columns to the left. Each query row lives in a [keys] buffer: no
// [W, W] tensor is built. The backward recomputes each tile from the saved log-sum-exp; the
// table gradients are summed per (head, block of image rows) and added in block order (common.h).
#include "common.h"

namespace aau {
namespace {

// Element strides of a [R, heads, W, d] tensor.
struct Rows {
  int64_t r, h, w, c;
  explicit Rows(const at::Tensor& t) : r(t.stride(0)), h(t.stride(1)), w(t.stride(2)), c(t.stride(3)) {}
  int64_t at(int64_t ri, int64_t hi, int64_t wi) const { return ri * r + hi * h + wi * w; }
};

// Key-axis rows (keys, values, scores and their gradients) and transposed table rows carry
// kLanes zero columns on both sides: the tiles read up to kLanes columns past either end of
// the data, where the products are zero or discarded.
constexpr int64_t kPad = kLanes;

struct RowShape {
  int64_t rows, heads, wq, wk, dim, table_len, p;
  int64_t wk_pad;        // keys rounded up to whole vectors
  int64_t key_stride;    // row length of key-axis buffers; key j at column kPad + j
  int64_t table_stride;  // row length of transposed tables; offset row t at column kPad + t
  RowShape(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq)
      : rows(q.size(0)), heads(q.size(1)), wq(q.size(2)), wk(k.size(2)), dim(q.size(3)), table_len(pq.size(1)),
        p((pq.size(1) + 1) / 2), wk_pad(round_up(k.size(2), kLanes)), key_stride(kPad + wk_pad + kPad),
        table_stride(kPad + pq.size(1) + kPad) {}
  // Transposed-table column of query i for key 0 (offset row j − i + P − 1 at j = 0).
  int64_t first_column(int64_t i) const { return kPad + p - 1 - i; }
};

// [heads, 2P−1, d] -> [heads][d][table_stride] with offset row t at column kPad + t, or at
// kPad + 2P−2 − t when `reverse` (then pq[i−j] moves right with j like pk[j−i]).
template <typename T>
std::vector<T> transpose_table(const at::Tensor& table, const RowShape& sh, bool reverse) {
  const int64_t len = sh.table_len, d = sh.dim, ts = sh.table_stride;
  const T* src = table.data_ptr<T>();
  std::vector<T> out(sh.heads * d * ts, T(0));
  for (int64_t h = 0; h < sh.heads; ++h)
    for (int64_t t = 0; t < len; ++t)
      for (int64_t c = 0; c < d; ++c)
        out[(h * d + c) * ts + kPad + (reverse ? len - 1 - t : t)] =
            src[h * table.stride(0) + t * table.stride(1) + c * table.stride(2)];
  return out;
}

// The inverse of transpose_table into a contiguous [heads, 2P−1, d] tensor.
template <typename T>
void untranspose_table(const T* src, const RowShape& sh, bool reverse, T* dst) {
  const int64_t len = sh.table_len, d = sh.dim, ts = sh.table_stride;
  for (int64_t h = 0; h < sh.heads; ++h)
    for (int64_t t = 0; t < len; ++t)
      for (int64_t c = 0; c < d; ++c)
        dst[(h * len + t) * d + c] = src[(h * d + c) * ts + kPad + (reverse ? len - 1 - t : t)];
}

// x_t[(hh·d + c)·key_stride + j] = x[r, h + hh, j, c] for hh < count (x_t points at key 0):
// channels of consecutive heads stacked, as row_logits sums the heads (heads·d channels).
template <typename T>
void gather_keys_transposed(const T* x, const Rows& s, const RowShape& sh, int64_t r, int64_t h, int64_t count,
                            T* x_t) {
  for (int64_t hh = 0; hh < count; ++hh)
    for (int64_t j = 0; j < sh.wk; ++j) {
      const T* src = x + s.at(r, h + hh, j);
      for (int64_t c = 0; c < sh.dim; ++c) x_t[(hh * sh.dim + c) * sh.key_stride + j] = src[c * s.c];
    }
}

// rows[j·ld + hh·d + c] = x[r, h + hh, first + j, c] for j < count, hh < heads.
template <typename T>
void gather_rows(const T* x, const Rows& s, const RowShape& sh, int64_t r, int64_t h, int64_t heads, int64_t first,
                 int64_t count, T* rows, int64_t ld) {
  for (int64_t j = 0; j < count; ++j)
    for (int64_t hh = 0; hh < heads; ++hh) gather(rows + j * ld + hh * sh.dim, x + s.at(r, h + hh, first + j), sh.dim, s.c);
}

// A tile of kRowTile consecutive queries i0.. : query ii keeps keys [lo, hi); the tile works on
// [jb, je) ⊇ their union, rounded out to whole vectors.
struct QueryTile {
  int64_t i0, jb, je, count;  // count: queries of the tile that exist (i < Wq)
  int64_t lo[kRowTile], hi[kRowTile];
  QueryTile(const RowShape& sh, int64_t i0, int64_t kv_len, int64_t mask) : i0(i0) {
    count = std::min(kRowTile, sh.wq - i0);
    int64_t first = sh.wk, last = 0;
    for (int64_t ii = 0; ii < kRowTile; ++ii) {
      lo[ii] = hi[ii] = 0;
      if (ii < count) key_range(i0 + ii, kv_len, mask, &lo[ii], &hi[ii]);
      if (lo[ii] < hi[ii]) {
        first = std::min(first, lo[ii]);
        last = std::max(last, hi[ii]);
      }
    }
    jb = first < last ? first / kLanes * kLanes : 0;
    je = first < last ? round_up(last, kLanes) : 0;
  }
  bool has_keys(int64_t ii) const { return lo[ii] < hi[ii]; }
  int64_t width() const { return je - jb; }
};

// s[ii·key_stride + j] = q_ii·(k_j + pk[j−i]) + pq[i−j]·k_j for j in [jb, je), unscaled;
// q is [kRowTile][ldq] (channels used), k_t and s point at key 0 of their first row.
template <typename T>
void score_tile(const QueryTile& tile, const RowShape& sh, const T* q, int64_t ldq, int64_t channels, const T* k_t,
                const T* pk_t, const T* pq_rt, T* s) {
  const int64_t ks = sh.key_stride, ts = sh.table_stride, col0 = sh.first_column(tile.i0);
  for (int64_t j0 = tile.jb; j0 < tile.je; j0 += kLanes) {
    T acc[kRowTile][kLanes] = {};
    for (int64_t c = 0; c < channels; ++c) {
      const T* kr = k_t + c * ks + j0;
      const T* pkr = pk_t + c * ts + col0 + j0;
      const T* pqr = pq_rt + c * ts + col0 + j0;
#pragma GCC unroll 4
      for (int64_t ii = 0; ii < kRowTile; ++ii) {
        const T qc = q[ii * ldq + c];
#pragma omp simd
        for (int64_t jj = 0; jj < kLanes; ++jj) acc[ii][jj] += qc * (kr[jj] + pkr[jj - ii]) + pqr[jj - ii] * kr[jj];
      }
    }
    for (int64_t ii = 0; ii < kRowTile; ++ii) std::copy_n(acc[ii], kLanes, s + ii * ks + j0);
  }
}

// The adjoint of score_tile. Given g[ii·key_stride + j] = scale·dL/dlogit on [jb, je), zero
// outside each query's keys and on the kLanes columns either side of [jb, je):
//   dq_ii = Σ_j g (k_j + pk[j−i]),   dk_j += Σ_ii g (q_ii + pq[i−j]),
//   dpk[j−i] += g·q_ii,              dpq[i−j] += g·k_j.
// The table gradients are accumulated per table-column chunk (column u = j − ii relative to
// query 0), each summing the kRowTile queries in registers before one read-modify-write.
template <typename T>
void score_tile_grads(const QueryTile& tile, const RowShape& sh, const T* g, const T* q, int64_t ldq,
                      int64_t channels, const T* k_t, const T* pk_t, const T* pq_rt, T* dq, T* dk_t, T* dpk_t,
                      T* dpq_rt) {
  const int64_t ks = sh.key_stride, ts = sh.table_stride, col0 = sh.first_column(tile.i0);
  for (int64_t c = 0; c < channels; ++c) {
    const T* kr = k_t + c * ks;
    const T* pkr = pk_t + c * ts + col0;
    const T* pqr = pq_rt + c * ts + col0;
    T* dkr = dk_t + c * ks;
    T* dpkr = dpk_t + c * ts + col0;
    T* dpqr = dpq_rt + c * ts + col0;
    T qc[kRowTile];
    for (int64_t ii = 0; ii < kRowTile; ++ii) qc[ii] = q[ii * ldq + c];

    T dq_acc[kRowTile][kLanes] = {};
    for (int64_t j0 = tile.jb; j0 < tile.je; j0 += kLanes) {
      T dk_acc[kLanes];
      std::copy_n(dkr + j0, kLanes, dk_acc);
#pragma GCC unroll 4
      for (int64_t ii = 0; ii < kRowTile; ++ii) {
        const T* gi = g + ii * ks + j0;
#pragma omp simd
        for (int64_t jj = 0; jj < kLanes; ++jj) {
          dq_acc[ii][jj] += gi[jj] * (kr[j0 + jj] + pkr[j0 + jj - ii]);
          dk_acc[jj] += gi[jj] * (qc[ii] + pqr[j0 + jj - ii]);
        }
      }
      std::copy_n(dk_acc, kLanes, dkr + j0);
    }
    for (int64_t ii = 0; ii < kRowTile; ++ii) {
      T sum = 0;
      for (int64_t jj = 0; jj < kLanes; ++jj) sum += dq_acc[ii][jj];
      dq[ii * ldq + c] = sum;
    }

    for (int64_t u0 = tile.jb - kLanes; u0 < tile.je; u0 += kLanes) {
      T dpk_acc[kLanes], dpq_acc[kLanes];
      std::copy_n(dpkr + u0, kLanes, dpk_acc);
      std::copy_n(dpqr + u0, kLanes, dpq_acc);
#pragma GCC unroll 4
      for (int64_t ii = 0; ii < kRowTile; ++ii) {
        const T* gi = g + ii * ks + u0 + ii;
        const T* ki = kr + u0 + ii;
#pragma omp simd
        for (int64_t jj = 0; jj < kLanes; ++jj) {
          dpk_acc[jj] += gi[jj] * qc[ii];
          dpq_acc[jj] += gi[jj] * ki[jj];
        }
      }
      std::copy_n(dpk_acc, kLanes, dpkr + u0);
      std::copy_n(dpq_acc, kLanes, dpqr + u0);
    }
  }
}

// max over the query's keys of scale·s (scale may be negative)
template <typename T>
T scaled_max(const T* s, const QueryTile& tile, int64_t ii, T scale) {
  return max_over<T>(tile.lo[ii], tile.hi[ii], [s, scale](int64_t j) { return s[j] * scale; });
}

// In place on a score row over [jb, je): p = exp(scale·s − shift) on the query's keys, 0
// elsewhere. shift is the row maximum (forward) or the saved log-sum-exp (backward).
template <typename T>
T tile_row_exp(T* s, const QueryTile& tile, int64_t ii, T scale, T shift) {
  std::fill(s + tile.jb, s + tile.lo[ii], T(0));
  std::fill(s + tile.hi[ii], s + tile.je, T(0));
  T sum = 0;
#pragma omp simd reduction(+ : sum)
  for (int64_t j = tile.lo[ii]; j < tile.hi[ii]; ++j) {
    s[j] = exp_fast(s[j] * scale - shift);
    sum += s[j];
  }
  return sum;
}

// Partial table gradients in the transposed layouts: `groups` independent table slices of
// `size` elements (one per head for row_attention, one covering all heads for row_logits), each
// with one partial per block of image rows; then their ordered sums.
template <typename T>
struct TableGrads {
  int64_t groups, blocks, size;
  std::vector<T> pk_t, pq_rt;  // [groups][blocks][size], zero-initialised
  TableGrads(int64_t groups, int64_t blocks, int64_t size)
      : groups(groups), blocks(blocks), size(size), pk_t(groups * blocks * size), pq_rt(groups * blocks * size) {}
  T* pk(int64_t group, int64_t blk) { return pk_t.data() + (group * blocks + blk) * size; }
  T* pq(int64_t group, int64_t blk) { return pq_rt.data() + (group * blocks + blk) * size; }
  void write(const RowShape& sh, const at::Tensor& dpq, const at::Tensor& dpk) const {
    std::vector<T> total(groups * size);
    sum_groups(pk_t, total.data());
    untranspose_table(total.data(), sh, false, dpk.data_ptr<T>());
    sum_groups(pq_rt, total.data());
    untranspose_table(total.data(), sh, true, dpq.data_ptr<T>());
  }

 private:
  void sum_groups(const std::vector<T>& partials, T* total) const {
    for (int64_t g = 0; g < groups; ++g) sum_partials(partials.data() + g * blocks * size, blocks, size, total + g * size);
  }
};

// Parallel tasks of a backward: enough for load balance, few enough that the partial table
// gradients stay small.
constexpr int64_t kBackwardTasks = 32;

// Per-thread buffers of one image row (and head): key-axis rows, zero-padded (keys transposed,
// score rows of a query tile and their gradients), values row-major [wk_pad][dp], and query
// tile rows [kRowTile][dp] (channels rounded up to dp).
template <typename T>
struct RowBuffers {
  int64_t dp;
  std::vector<T> k_t, v_t, dk_t, scores, grads, v_rows, dv_rows, q, go, out;
  RowBuffers(const RowShape& sh, int64_t channels)
      : dp(round_up(channels, kLanes)),
        k_t(channels * sh.key_stride),
        v_t(channels * sh.key_stride),
        dk_t(channels * sh.key_stride),
        scores(kRowTile * sh.key_stride),
        grads(kRowTile * sh.key_stride),
        v_rows(sh.wk_pad * dp),
        dv_rows(sh.wk_pad * dp),
        q(kRowTile * dp),
        go(kRowTile * dp),
        out(kRowTile * dp) {}
  // key 0 of the first row of a key-axis buffer
  static T* keys(std::vector<T>& b) { return b.data() + kPad; }
};

template <typename T>
void attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pq,
                       const at::Tensor& pk, const at::Tensor& out, const at::Tensor& lse, double scale, int64_t kv_len,
                       int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t d = sh.dim, ks = sh.key_stride, table_head = d * sh.table_stride;
  const std::vector<T> pk_t = transpose_table<T>(pk, sh, false), pq_rt = transpose_table<T>(pq, sh, true);
  const Rows sq(q), sk(k), sv(v), so(out);
  const T *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>(), *vp = v.data_ptr<T>();
  T *op = out.data_ptr<T>(), *lp = lse.data_ptr<T>();
  const T sc = static_cast<T>(scale);

  at::parallel_for(0, sh.rows * sh.heads, 1, [&](int64_t begin, int64_t end) {
    RowBuffers<T> buf(sh, d);
    const int64_t dp = buf.dp;
    T *k_t = buf.keys(buf.k_t), *s = buf.keys(buf.scores);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t r = task / sh.heads, h = task % sh.heads;
      gather_keys_transposed(kp, sk, sh, r, h, 1, k_t);
      gather_rows(vp, sv, sh, r, h, 1, 0, sh.wk, buf.v_rows.data(), dp);
      for (int64_t i0 = 0; i0 < sh.wq; i0 += kRowTile) {
        const QueryTile tile(sh, i0, kv_len, mask);
        gather_rows(qp, sq, sh, r, h, 1, i0, tile.count, buf.q.data(), dp);
        score_tile(tile, sh, buf.q.data(), dp, d, k_t, pk_t.data() + h * table_head, pq_rt.data() + h * table_head, s);
        // softmax per query; a query with no key gets a zero row, output 0 (docs/design.md)
        for (int64_t ii = 0; ii < kRowTile; ++ii) {
          T* p = s + ii * ks;
          T* l = lp + (r * sh.heads + h) * sh.wq + i0 + ii;
          if (!tile.has_keys(ii)) {
            std::fill(p + tile.jb, p + tile.je, T(0));
            if (ii < tile.count) *l = neg_inf<T>();
            continue;
          }
          const T top = scaled_max(p, tile, ii, sc);
          const T sum = tile_row_exp(p, tile, ii, sc, top);
          const T inv = T(1) / sum;
          for (int64_t j = tile.jb; j < tile.je; ++j) p[j] *= inv;
          *l = top + std::log(sum);
        }
        small_gemm(kRowTile, dp, tile.width(), s + tile.jb, ks, int64_t(1), buf.v_rows.data() + tile.jb * dp, dp,
                   buf.out.data(), dp, false);
        for (int64_t ii = 0; ii < tile.count; ++ii) std::copy_n(buf.out.data() + ii * dp, d, op + so.at(r, h, i0 + ii));
      }
    }
  });
}

template <typename T>
void attention_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& v,
                        const at::Tensor& pq, const at::Tensor& pk, const at::Tensor& lse, const at::Tensor& dq,
                        const at::Tensor& dk, const at::Tensor& dv, const at::Tensor& dpq, const at::Tensor& dpk,
                        double scale, int64_t kv_len, int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t d = sh.dim, ks = sh.key_stride, table_head = d * sh.table_stride;
  const std::vector<T> pk_t = transpose_table<T>(pk, sh, false), pq_rt = transpose_table<T>(pq, sh, true);
  const Rows sg(grad_out), sq(q), sk(k), sv(v), sdq(dq), sdk(dk), sdv(dv);
  const T *gp = grad_out.data_ptr<T>(), *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>(), *vp = v.data_ptr<T>();
  const T* lp = lse.data_ptr<T>();
  T *dqp = dq.data_ptr<T>(), *dkp = dk.data_ptr<T>(), *dvp = dv.data_ptr<T>();
  const T sc = static_cast<T>(scale);
  // One task per (head, block of image rows), each with its own partial of that head's tables.
  const Blocks blocks(sh.rows, 1, (kBackwardTasks + sh.heads - 1) / sh.heads);
  TableGrads<T> grads(sh.heads, blocks.count, table_head);

  at::parallel_for(0, sh.heads * blocks.count, 1, [&](int64_t first_task, int64_t last_task) {
    RowBuffers<T> buf(sh, d);
    const int64_t dp = buf.dp;
    T *k_t = buf.keys(buf.k_t), *v_t = buf.keys(buf.v_t), *dk_t = buf.keys(buf.dk_t);
    T *p_rows = buf.keys(buf.scores), *g_rows = buf.keys(buf.grads);
    for (int64_t task = first_task; task < last_task; ++task) {
      const int64_t h = task / blocks.count, blk = task % blocks.count;
      for (int64_t r = blocks.begin(blk); r < blocks.end(blk, sh.rows); ++r) {
        gather_keys_transposed(kp, sk, sh, r, h, 1, k_t);
        gather_keys_transposed(vp, sv, sh, r, h, 1, v_t);
        std::fill(buf.dk_t.begin(), buf.dk_t.end(), T(0));
        std::fill(buf.dv_rows.begin(), buf.dv_rows.end(), T(0));
        const T *pkh = pk_t.data() + h * table_head, *pqh = pq_rt.data() + h * table_head;
        for (int64_t i0 = 0; i0 < sh.wq; i0 += kRowTile) {
          const QueryTile tile(sh, i0, kv_len, mask);
          gather_rows(qp, sq, sh, r, h, 1, i0, tile.count, buf.q.data(), dp);
          gather_rows(gp, sg, sh, r, h, 1, i0, tile.count, buf.go.data(), dp);
          std::fill(buf.go.begin() + tile.count * dp, buf.go.end(), T(0));
          // P = exp(scale·S − lse), recomputed; dP = dO·Vᵀ
          score_tile(tile, sh, buf.q.data(), dp, d, k_t, pkh, pqh, p_rows);
          small_gemm(kRowTile, tile.width(), d, buf.go.data(), dp, int64_t(1), v_t + tile.jb, ks, g_rows + tile.jb, ks,
                     false);
          // g = scale·P ⊙ (dP − Σ_j P dP): the gradient of the unscaled scores
          for (int64_t ii = 0; ii < kRowTile; ++ii) {
            T* prow = p_rows + ii * ks;
            T* grow = g_rows + ii * ks;
            std::fill(grow + tile.jb - kLanes, grow + tile.jb, T(0));
            std::fill(grow + tile.je, grow + tile.je + kLanes, T(0));
            if (!tile.has_keys(ii)) {
              std::fill(prow + tile.jb, prow + tile.je, T(0));
              std::fill(grow + tile.jb, grow + tile.je, T(0));
              continue;
            }
            tile_row_exp(prow, tile, ii, sc, lp[(r * sh.heads + h) * sh.wq + i0 + ii]);
            const T row_dot = dot(prow + tile.jb, grow + tile.jb, tile.width());
#pragma omp simd
            for (int64_t j = tile.jb; j < tile.je; ++j) grow[j] = sc * prow[j] * (grow[j] - row_dot);
          }
          // dV += Pᵀ·dO, then the score inputs through the adjoint of score_tile
          small_gemm(tile.width(), dp, kRowTile, p_rows + tile.jb, int64_t(1), ks, buf.go.data(), dp,
                     buf.dv_rows.data() + tile.jb * dp, dp, true);
          score_tile_grads(tile, sh, g_rows, buf.q.data(), dp, d, k_t, pkh, pqh, buf.out.data(), dk_t,
                           grads.pk(h, blk), grads.pq(h, blk));
          for (int64_t ii = 0; ii < tile.count; ++ii) std::copy_n(buf.out.data() + ii * dp, d, dqp + sdq.at(r, h, i0 + ii));
        }
        for (int64_t j = 0; j < sh.wk; ++j) {
          T *dkj = dkp + sdk.at(r, h, j), *dvj = dvp + sdv.at(r, h, j);
          for (int64_t c = 0; c < d; ++c) dkj[c] = dk_t[c * ks + j];
          std::copy_n(buf.dv_rows.data() + j * dp, d, dvj);
        }
      }
    }
  });
  grads.write(sh, dpq, dpk);
}

// Heads summed: heads·d channels, one task per image row.
template <typename T>
void logits_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk,
                    const at::Tensor& out, double scale, int64_t kv_len, int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t ch = sh.heads * sh.dim, wk = sh.wk, ks = sh.key_stride;
  const std::vector<T> pk_t = transpose_table<T>(pk, sh, false), pq_rt = transpose_table<T>(pq, sh, true);
  const Rows sq(q), sk(k);
  const T *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>();
  T* op = out.data_ptr<T>();
  const T sc = static_cast<T>(scale);

  at::parallel_for(0, sh.rows, 1, [&](int64_t begin, int64_t end) {
    RowBuffers<T> buf(sh, ch);
    T *k_t = buf.keys(buf.k_t), *s = buf.keys(buf.scores);
    for (int64_t r = begin; r < end; ++r) {
      gather_keys_transposed(kp, sk, sh, r, 0, sh.heads, k_t);
      for (int64_t i0 = 0; i0 < sh.wq; i0 += kRowTile) {
        const QueryTile tile(sh, i0, kv_len, mask);
        gather_rows(qp, sq, sh, r, 0, sh.heads, i0, tile.count, buf.q.data(), ch);
        score_tile(tile, sh, buf.q.data(), ch, ch, k_t, pk_t.data(), pq_rt.data(), s);
        for (int64_t ii = 0; ii < tile.count; ++ii) {
          T* o = op + (r * sh.wq + i0 + ii) * wk;
          const T* srow = s + ii * ks;
          std::fill(o, o + wk, neg_inf<T>());
          for (int64_t j = tile.lo[ii]; j < tile.hi[ii]; ++j) o[j] = srow[j] * sc;
        }
      }
    }
  });
}

template <typename T>
void logits_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq,
                     const at::Tensor& pk, const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dpq,
                     const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t d = sh.dim, ch = sh.heads * d, wk = sh.wk, ks = sh.key_stride;
  const std::vector<T> pk_t = transpose_table<T>(pk, sh, false), pq_rt = transpose_table<T>(pq, sh, true);
  const Rows sq(q), sk(k), sdq(dq), sdk(dk);
  const T *gp = grad_out.data_ptr<T>(), *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>();
  const int64_t g_r = grad_out.stride(0), g_i = grad_out.stride(1), g_j = grad_out.stride(2);
  T *dqp = dq.data_ptr<T>(), *dkp = dk.data_ptr<T>();
  const T sc = static_cast<T>(scale);
  const Blocks blocks(sh.rows, 1, kBackwardTasks);
  TableGrads<T> grads(1, blocks.count, ch * sh.table_stride);

  at::parallel_for(0, blocks.count, 1, [&](int64_t first_block, int64_t last_block) {
    RowBuffers<T> buf(sh, ch);
    T *k_t = buf.keys(buf.k_t), *dk_t = buf.keys(buf.dk_t), *g_rows = buf.keys(buf.grads);
    for (int64_t blk = first_block; blk < last_block; ++blk) {
      for (int64_t r = blocks.begin(blk); r < blocks.end(blk, sh.rows); ++r) {
        gather_keys_transposed(kp, sk, sh, r, 0, sh.heads, k_t);
        std::fill(buf.dk_t.begin(), buf.dk_t.end(), T(0));
        for (int64_t i0 = 0; i0 < sh.wq; i0 += kRowTile) {
          const QueryTile tile(sh, i0, kv_len, mask);
          gather_rows(qp, sq, sh, r, 0, sh.heads, i0, tile.count, buf.q.data(), ch);
          std::fill(buf.grads.begin(), buf.grads.end(), T(0));
          for (int64_t ii = 0; ii < tile.count; ++ii) {
            T* grow = g_rows + ii * ks;
            const T* g = gp + r * g_r + (i0 + ii) * g_i;
            for (int64_t j = tile.lo[ii]; j < tile.hi[ii]; ++j) grow[j] = g[j * g_j] * sc;
          }
          score_tile_grads(tile, sh, g_rows, buf.q.data(), ch, ch, k_t, pk_t.data(), pq_rt.data(), buf.out.data(), dk_t,
                           grads.pk(0, blk), grads.pq(0, blk));
          for (int64_t ii = 0; ii < tile.count; ++ii)
            for (int64_t h = 0; h < sh.heads; ++h)
              std::copy_n(buf.out.data() + ii * ch + h * d, d, dqp + sdq.at(r, h, i0 + ii));
        }
        for (int64_t h = 0; h < sh.heads; ++h)
          for (int64_t j = 0; j < wk; ++j) {
            T* dkj = dkp + sdk.at(r, h, j);
            for (int64_t c = 0; c < d; ++c) dkj[c] = dk_t[(h * d + c) * ks + j];
          }
      }
    }
  });
  grads.write(sh, dpq, dpk);
}

// q [R, heads, Wq, d], k [R, heads, Wk, d], tables [heads, 2P−1, d] with P >= max(Wq, Wk).
void check_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk,
                  int64_t kv_len, int64_t mask) {
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && pq.dim() == 3, "q, k must be [R, heads, W, d], pq [heads, 2P-1, d]");
  const auto dtype = q.scalar_type();
  const int64_t len = pq.size(1);
  check(q, "q", dtype, q.sizes());
  check(k, "k", dtype, {q.size(0), q.size(1), k.size(2), q.size(3)});
  check(pq, "pq", dtype, {q.size(1), len, q.size(3)});
  check(pk, "pk", dtype, pq.sizes());
  TORCH_CHECK(len % 2 == 1 && (len + 1) / 2 >= std::max(q.size(2), k.size(2)), "tables need 2P-1 rows, P >= max(Wq, Wk)");
  TORCH_CHECK(kv_len >= 1 && kv_len <= k.size(2), "need 1 <= kv_len <= Wk");
  TORCH_CHECK(mask == kNoMask || mask == kLower || mask == kUpper, "mask code must be 0, 1 or 2");
}

}  // namespace

void row_attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pq,
                           const at::Tensor& pk, const at::Tensor& out, const at::Tensor& lse, double scale,
                           int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk, kv_len, mask);
  check(v, "v", q.scalar_type(), k.sizes());
  check(out, "out", q.scalar_type(), q.sizes());
  check(lse, "lse", q.scalar_type(), q.sizes().slice(0, 3), true);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_attention_forward", [&] {
    attention_forward<scalar_t>(q, k, v, pq, pk, out, lse, scale, kv_len, mask);
  });
}

void row_attention_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k,
                            const at::Tensor& v, const at::Tensor& pq, const at::Tensor& pk, const at::Tensor& lse,
                            const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dv, const at::Tensor& dpq,
                            const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk, kv_len, mask);
  const auto dtype = q.scalar_type();
  check(v, "v", dtype, k.sizes());
  check(grad_out, "grad_out", dtype, q.sizes());
  check(lse, "lse", dtype, q.sizes().slice(0, 3), true);
  check(dq, "dq", dtype, q.sizes());
  check(dk, "dk", dtype, k.sizes());
  check(dv, "dv", dtype, k.sizes());
  check(dpq, "dpq", dtype, pq.sizes(), true);
  check(dpk, "dpk", dtype, pq.sizes(), true);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_attention_backward", [&] {
    attention_backward<scalar_t>(grad_out, q, k, v, pq, pk, lse, dq, dk, dv, dpq, dpk, scale, kv_len, mask);
  });
}

void row_logits_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk,
                        const at::Tensor& out, double scale, int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk, kv_len, mask);
  check(out, "out", q.scalar_type(), {q.size(0), q.size(2), k.size(2)}, true);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_logits_forward",
                             [&] { logits_forward<scalar_t>(q, k, pq, pk, out, scale, kv_len, mask); });
}

void row_logits_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq,
                         const at::Tensor& pk, const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dpq,
                         const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk, kv_len, mask);
  const auto dtype = q.scalar_type();
  check(grad_out, "grad_out", dtype, {q.size(0), q.size(2), k.size(2)});
  check(dq, "dq", dtype, q.sizes());
  check(dk, "dk", dtype, k.sizes());
  check(dpq, "dpq", dtype, pq.sizes(), true);
  check(dpk, "dpk", dtype, pq.sizes(), true);
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_logits_backward", [&] {
    logits_backward<scalar_t>(grad_out, q, k, pq, pk, dq, dk, dpq, dpk, scale, kv_len, mask);
  });
}

}  // namespace aau
