// Epipolar row attention and its matching scores on the CPU (SPEC §1.2), forward and backward.
//
// logit_ij = scale·(q_i·k_j + q_i·pk[j−i] + pq[i−j]·k_j). Per image row the keys are stored
// transposed ([channels][Wk]) and the tables transposed as well, pq reversed along the offset
// axis, so that for query i both table terms read one contiguous run of table columns starting
// at o = P−1−i: pk[j−i] = pk_t[·][o + j] and pq[i−j] = pq_rt[·][o + j]. A score row is then
// three fused multiply-adds per channel over a contiguous range of keys (the mask keeps a
// contiguous range [lo, hi)). One query row lives in a [Wk] buffer: no [W, W] tensor is built.
// The backward recomputes each row from the saved log-sum-exp; the table gradients are summed
// per block of image rows (common.h).
#include "common.h"

namespace aau {
namespace {

// Element strides of a [R, heads, W, d] tensor.
struct Rows {
  int64_t r, h, w, c;
  explicit Rows(const at::Tensor& t) : r(t.stride(0)), h(t.stride(1)), w(t.stride(2)), c(t.stride(3)) {}
  int64_t at(int64_t ri, int64_t hi, int64_t wi) const { return ri * r + hi * h + wi * w; }
};

struct RowShape {
  int64_t rows, heads, wq, wk, dim, table_len, p;
  RowShape(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq)
      : rows(q.size(0)), heads(q.size(1)), wq(q.size(2)), wk(k.size(2)), dim(q.size(3)), table_len(pq.size(1)),
        p((pq.size(1) + 1) / 2) {}
  // First table column read by query i (offset j − i = −i ⇒ row P−1−i).
  int64_t offset(int64_t i) const { return p - 1 - i; }
};

// [heads, 2P−1, d] -> [heads][d][2P−1], the offset axis reversed when `reverse`.
template <typename T>
std::vector<T> transpose_table(const at::Tensor& table, bool reverse) {
  const int64_t heads = table.size(0), len = table.size(1), d = table.size(2);
  const T* src = table.data_ptr<T>();
  std::vector<T> out(heads * d * len);
  for (int64_t h = 0; h < heads; ++h)
    for (int64_t t = 0; t < len; ++t)
      for (int64_t c = 0; c < d; ++c)
        out[(h * d + c) * len + (reverse ? len - 1 - t : t)] =
            src[h * table.stride(0) + t * table.stride(1) + c * table.stride(2)];
  return out;
}

// The inverse of transpose_table: dst [heads, 2P−1, d] contiguous.
template <typename T>
void untranspose_table(const T* src, int64_t heads, int64_t len, int64_t d, bool reverse, T* dst) {
  for (int64_t h = 0; h < heads; ++h)
    for (int64_t t = 0; t < len; ++t)
      for (int64_t c = 0; c < d; ++c) dst[(h * len + t) * d + c] = src[(h * d + c) * len + (reverse ? len - 1 - t : t)];
}

// x_t[(h0 + c)][j] = x[r, h, j, c] for the heads [h, h + count): keys transposed, channels of
// consecutive heads stacked (row_logits sums the heads, i.e. treats heads·d as one channel axis).
template <typename T>
void gather_transposed(const T* x, const Rows& s, int64_t r, int64_t h, int64_t count, int64_t w, int64_t d, T* x_t) {
  for (int64_t hh = 0; hh < count; ++hh)
    for (int64_t j = 0; j < w; ++j) {
      const T* src = x + s.at(r, h + hh, j);
      for (int64_t c = 0; c < d; ++c) x_t[(hh * d + c) * w + j] = src[c * s.c];
    }
}

// q_i of heads [h, h + count) stacked: [count·d].
template <typename T>
void gather_query(const T* x, const Rows& s, int64_t r, int64_t h, int64_t count, int64_t i, int64_t d, T* dst) {
  for (int64_t hh = 0; hh < count; ++hh) gather(dst + hh * d, x + s.at(r, h + hh, i), d, s.c);
}

// s[j] = q·(k_j + pk[j−i]) + pq[i−j]·k_j over `len` keys; k_t and the tables are [channels][·]
// with row strides ks and ts, already offset to the first key / table column.
template <typename T>
inline void row_scores(T* __restrict__ s, const T* q, const T* k_t, const T* pk_t, const T* pq_rt, int64_t channels,
                       int64_t len, int64_t ks, int64_t ts) {
  std::fill(s, s + len, T(0));
  for (int64_t c = 0; c < channels; ++c) {
    const T qc = q[c];
    const T *kr = k_t + c * ks, *pkr = pk_t + c * ts, *pqr = pq_rt + c * ts;
#pragma omp simd
    for (int64_t j = 0; j < len; ++j) s[j] += qc * (kr[j] + pkr[j]) + pqr[j] * kr[j];
  }
}

// Given ds[j] = dL/dlogit_ij·scale over the same range as row_scores:
// dq_i = Σ_j ds_j (k_j + pk[j−i]);  dk_j += ds_j (q_i + pq[i−j]);
// dpk[j−i] += ds_j q_i;  dpq[i−j] += ds_j k_j.
template <typename T>
inline void score_grads(const T* ds, const T* q, const T* k_t, const T* pk_t, const T* pq_rt, T* dq, T* dk_t,
                        T* dpk_t, T* dpq_rt, int64_t channels, int64_t len, int64_t ks, int64_t ts) {
  for (int64_t c = 0; c < channels; ++c) {
    const T qc = q[c];
    const T *kr = k_t + c * ks, *pkr = pk_t + c * ts, *pqr = pq_rt + c * ts;
    T* __restrict__ dkr = dk_t + c * ks;
    T* __restrict__ dpkr = dpk_t + c * ts;
    T* __restrict__ dpqr = dpq_rt + c * ts;
    T acc = 0;
#pragma omp simd reduction(+ : acc)
    for (int64_t j = 0; j < len; ++j) {
      acc += ds[j] * (kr[j] + pkr[j]);
      dkr[j] += ds[j] * (qc + pqr[j]);
      dpkr[j] += ds[j] * qc;
      dpqr[j] += ds[j] * kr[j];
    }
    dq[c] = acc;
  }
}

// Per-block partial table gradients in the transposed layouts, then their ordered sum.
template <typename T>
struct TableGrads {
  int64_t size;
  std::vector<T> pk_t, pq_rt;
  TableGrads(const Blocks& blocks, int64_t size) : size(size), pk_t(blocks.count * size), pq_rt(blocks.count * size) {}
  T* pk(int64_t blk) { return pk_t.data() + blk * size; }
  T* pq(int64_t blk) { return pq_rt.data() + blk * size; }
  void write(const Blocks& blocks, const RowShape& sh, const at::Tensor& dpq, const at::Tensor& dpk) const {
    std::vector<T> total(size);
    sum_partials(pk_t, blocks.count, size, total.data());
    untranspose_table(total.data(), sh.heads, sh.table_len, sh.dim, false, dpk.data_ptr<T>());
    sum_partials(pq_rt, blocks.count, size, total.data());
    untranspose_table(total.data(), sh.heads, sh.table_len, sh.dim, true, dpq.data_ptr<T>());
  }
};

constexpr int64_t kMaxBlocks = 32;

template <typename T>
void attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pq,
                       const at::Tensor& pk, const at::Tensor& out, const at::Tensor& lse, double scale, int64_t kv_len,
                       int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t d = sh.dim, wk = sh.wk, tl = sh.table_len;
  const std::vector<T> pk_t = transpose_table<T>(pk, false), pq_rt = transpose_table<T>(pq, true);
  const Rows sq(q), sk(k), sv(v), so(out);
  const T *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>(), *vp = v.data_ptr<T>();
  T *op = out.data_ptr<T>(), *lp = lse.data_ptr<T>();

  at::parallel_for(0, sh.rows * sh.heads, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> k_t(d * wk), v_rows(wk * d), qi(d), s(wk), acc(d);
    for (int64_t task = begin; task < end; ++task) {
      const int64_t r = task / sh.heads, h = task % sh.heads;
      gather_transposed(kp, sk, r, h, 1, wk, d, k_t.data());
      for (int64_t j = 0; j < wk; ++j) gather(v_rows.data() + j * d, vp + sv.at(r, h, j), d, sv.c);
      const T *pkh = pk_t.data() + h * d * tl, *pqh = pq_rt.data() + h * d * tl;
      for (int64_t i = 0; i < sh.wq; ++i) {
        int64_t lo, hi;
        key_range(i, kv_len, mask, &lo, &hi);
        T* o = op + so.at(r, h, i);
        T* l = lp + (r * sh.heads + h) * sh.wq + i;
        if (lo >= hi) {  // no key: output 0 (SPEC decision, docs/design.md)
          std::fill(o, o + d, T(0));
          *l = neg_inf<T>();
          continue;
        }
        const int64_t len = hi - lo, first = sh.offset(i) + lo;
        gather_query(qp, sq, r, h, 1, i, d, qi.data());
        row_scores(s.data(), qi.data(), k_t.data() + lo, pkh + first, pqh + first, d, len, wk, tl);
        for (int64_t j = 0; j < len; ++j) s[j] *= static_cast<T>(scale);
        const T top = max_of(s.data(), len);
        const T sum = exp_shifted_sum(s.data(), len, top);
        std::fill(acc.begin(), acc.end(), T(0));
        for (int64_t j = 0; j < len; ++j) axpy(acc.data(), s[j], v_rows.data() + (lo + j) * d, d);
        const T inv = T(1) / sum;
        for (int64_t c = 0; c < d; ++c) o[c] = acc[c] * inv;
        *l = top + std::log(sum);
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
  const int64_t d = sh.dim, wk = sh.wk, tl = sh.table_len;
  const std::vector<T> pk_t = transpose_table<T>(pk, false), pq_rt = transpose_table<T>(pq, true);
  const Rows sg(grad_out), sq(q), sk(k), sv(v), sdq(dq), sdk(dk), sdv(dv);
  const T *gp = grad_out.data_ptr<T>(), *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>(), *vp = v.data_ptr<T>();
  const T* lp = lse.data_ptr<T>();
  T *dqp = dq.data_ptr<T>(), *dkp = dk.data_ptr<T>(), *dvp = dv.data_ptr<T>();
  const Blocks blocks(sh.rows, 1, kMaxBlocks);
  TableGrads<T> grads(blocks, sh.heads * d * tl);

  at::parallel_for(0, blocks.count, 1, [&](int64_t first_block, int64_t last_block) {
    std::vector<T> k_t(d * wk), v_t(d * wk), dk_t(d * wk), dv_t(d * wk), qi(d), go(d), dqi(d), p(wk), ds(wk);
    for (int64_t blk = first_block; blk < last_block; ++blk) {
      T *dpk_blk = grads.pk(blk), *dpq_blk = grads.pq(blk);
      std::fill(dpk_blk, dpk_blk + grads.size, T(0));
      std::fill(dpq_blk, dpq_blk + grads.size, T(0));
      for (int64_t r = blocks.begin(blk); r < blocks.end(blk, sh.rows); ++r) {
        for (int64_t h = 0; h < sh.heads; ++h) {
          gather_transposed(kp, sk, r, h, 1, wk, d, k_t.data());
          gather_transposed(vp, sv, r, h, 1, wk, d, v_t.data());
          std::fill(dk_t.begin(), dk_t.end(), T(0));
          std::fill(dv_t.begin(), dv_t.end(), T(0));
          const int64_t table_head = h * d * tl;
          const T *pkh = pk_t.data() + table_head, *pqh = pq_rt.data() + table_head;
          for (int64_t i = 0; i < sh.wq; ++i) {
            int64_t lo, hi;
            key_range(i, kv_len, mask, &lo, &hi);
            T* dqa = dqp + sdq.at(r, h, i);
            if (lo >= hi) {
              std::fill(dqa, dqa + d, T(0));
              continue;
            }
            const int64_t len = hi - lo, first = sh.offset(i) + lo;
            gather_query(qp, sq, r, h, 1, i, d, qi.data());
            gather(go.data(), gp + sg.at(r, h, i), d, sg.c);
            // P = exp(logits − lse), recomputed
            row_scores(p.data(), qi.data(), k_t.data() + lo, pkh + first, pqh + first, d, len, wk, tl);
            const T lse_i = lp[(r * sh.heads + h) * sh.wq + i];
            for (int64_t j = 0; j < len; ++j) p[j] = exp_fast(p[j] * static_cast<T>(scale) - lse_i);
            // dP = dO_i·V, dlogit = P ⊙ (dP − Σ_j P dP); dV += P dO_i
            std::fill(ds.begin(), ds.begin() + len, T(0));
            for (int64_t c = 0; c < d; ++c) axpy(ds.data(), go[c], v_t.data() + c * wk + lo, len);
            const T row_dot = dot(p.data(), ds.data(), len);
#pragma omp simd
            for (int64_t j = 0; j < len; ++j) ds[j] = static_cast<T>(scale) * p[j] * (ds[j] - row_dot);
            for (int64_t c = 0; c < d; ++c) axpy(dv_t.data() + c * wk + lo, go[c], p.data(), len);
            score_grads(ds.data(), qi.data(), k_t.data() + lo, pkh + first, pqh + first, dqi.data(),
                        dk_t.data() + lo, dpk_blk + table_head + first, dpq_blk + table_head + first, d, len, wk, tl);
            std::copy_n(dqi.data(), d, dqa);
          }
          for (int64_t j = 0; j < wk; ++j) {
            T *dkj = dkp + sdk.at(r, h, j), *dvj = dvp + sdv.at(r, h, j);
            for (int64_t c = 0; c < d; ++c) {
              dkj[c] = dk_t[c * wk + j];
              dvj[c] = dv_t[c * wk + j];
            }
          }
        }
      }
    }
  });
  grads.write(blocks, sh, dpq, dpk);
}

// Heads summed: channels are heads·d, one task per image row.
template <typename T>
void logits_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk,
                    const at::Tensor& out, double scale, int64_t kv_len, int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t ch = sh.heads * sh.dim, wk = sh.wk, tl = sh.table_len;
  const std::vector<T> pk_t = transpose_table<T>(pk, false), pq_rt = transpose_table<T>(pq, true);
  const Rows sq(q), sk(k);
  const T *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>();
  T* op = out.data_ptr<T>();

  at::parallel_for(0, sh.rows, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> k_t(ch * wk), qi(ch);
    for (int64_t r = begin; r < end; ++r) {
      gather_transposed(kp, sk, r, 0, sh.heads, wk, sh.dim, k_t.data());
      for (int64_t i = 0; i < sh.wq; ++i) {
        int64_t lo, hi;
        key_range(i, kv_len, mask, &lo, &hi);
        T* o = op + (r * sh.wq + i) * wk;
        std::fill(o, o + wk, neg_inf<T>());
        if (lo >= hi) continue;
        const int64_t len = hi - lo, first = sh.offset(i) + lo;
        gather_query(qp, sq, r, 0, sh.heads, i, sh.dim, qi.data());
        row_scores(o + lo, qi.data(), k_t.data() + lo, pk_t.data() + first, pq_rt.data() + first, ch, len, wk, tl);
        for (int64_t j = lo; j < hi; ++j) o[j] *= static_cast<T>(scale);
      }
    }
  });
}

template <typename T>
void logits_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq,
                     const at::Tensor& pk, const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dpq,
                     const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask) {
  const RowShape sh(q, k, pq);
  const int64_t d = sh.dim, ch = sh.heads * d, wk = sh.wk, tl = sh.table_len;
  const std::vector<T> pk_t = transpose_table<T>(pk, false), pq_rt = transpose_table<T>(pq, true);
  const Rows sq(q), sk(k), sdq(dq), sdk(dk);
  const T *gp = grad_out.data_ptr<T>(), *qp = q.data_ptr<T>(), *kp = k.data_ptr<T>();
  const int64_t g_r = grad_out.stride(0), g_i = grad_out.stride(1), g_j = grad_out.stride(2);
  T *dqp = dq.data_ptr<T>(), *dkp = dk.data_ptr<T>();
  const Blocks blocks(sh.rows, 1, kMaxBlocks);
  TableGrads<T> grads(blocks, ch * tl);

  at::parallel_for(0, blocks.count, 1, [&](int64_t first_block, int64_t last_block) {
    std::vector<T> k_t(ch * wk), dk_t(ch * wk), qi(ch), dqi(ch), ds(wk);
    for (int64_t blk = first_block; blk < last_block; ++blk) {
      T *dpk_blk = grads.pk(blk), *dpq_blk = grads.pq(blk);
      std::fill(dpk_blk, dpk_blk + grads.size, T(0));
      std::fill(dpq_blk, dpq_blk + grads.size, T(0));
      for (int64_t r = blocks.begin(blk); r < blocks.end(blk, sh.rows); ++r) {
        gather_transposed(kp, sk, r, 0, sh.heads, wk, d, k_t.data());
        std::fill(dk_t.begin(), dk_t.end(), T(0));
        for (int64_t i = 0; i < sh.wq; ++i) {
          int64_t lo, hi;
          key_range(i, kv_len, mask, &lo, &hi);
          std::fill(dqi.begin(), dqi.end(), T(0));
          if (lo < hi) {
            const int64_t len = hi - lo, first = sh.offset(i) + lo;
            gather(ds.data(), gp + r * g_r + i * g_i + lo * g_j, len, g_j);
            for (int64_t j = 0; j < len; ++j) ds[j] *= static_cast<T>(scale);
            gather_query(qp, sq, r, 0, sh.heads, i, d, qi.data());
            score_grads(ds.data(), qi.data(), k_t.data() + lo, pk_t.data() + first, pq_rt.data() + first, dqi.data(),
                        dk_t.data() + lo, dpk_blk + first, dpq_blk + first, ch, len, wk, tl);
          }
          for (int64_t h = 0; h < sh.heads; ++h) std::copy_n(dqi.data() + h * d, d, dqp + sdq.at(r, h, i));
        }
        for (int64_t h = 0; h < sh.heads; ++h)
          for (int64_t j = 0; j < wk; ++j) {
            T* dkj = dkp + sdk.at(r, h, j);
            for (int64_t c = 0; c < d; ++c) dkj[c] = dk_t[(h * d + c) * wk + j];
          }
      }
    }
  });
  grads.write(blocks, sh, dpq, dpk);
}

void check_inputs(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk) {
  const auto dtype = q.scalar_type();
  check_cpu(q, "q", dtype);
  check_cpu(k, "k", dtype);
  check_cpu(pq, "pq", dtype);
  check_cpu(pk, "pk", dtype);
  TORCH_CHECK(q.dim() == 4 && k.dim() == 4 && pq.dim() == 3 && pk.sizes() == pq.sizes(), "bad row attention shapes");
  TORCH_CHECK((pq.size(1) + 1) / 2 >= std::max(q.size(2), k.size(2)), "tables shorter than 2·max(Wq, Wk) − 1");
}

}  // namespace

void row_attention_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, const at::Tensor& pq,
                           const at::Tensor& pk, const at::Tensor& out, const at::Tensor& lse, double scale,
                           int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk);
  check_cpu(v, "v", q.scalar_type());
  TORCH_CHECK(lse.is_contiguous(), "lse must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_attention_forward", [&] {
    attention_forward<scalar_t>(q, k, v, pq, pk, out, lse, scale, kv_len, mask);
  });
}

void row_attention_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k,
                            const at::Tensor& v, const at::Tensor& pq, const at::Tensor& pk, const at::Tensor& lse,
                            const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dv, const at::Tensor& dpq,
                            const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk);
  check_cpu(v, "v", q.scalar_type());
  check_cpu(grad_out, "grad_out", q.scalar_type());
  TORCH_CHECK(lse.is_contiguous() && dpq.is_contiguous() && dpk.is_contiguous(), "lse, dpq, dpk must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_attention_backward", [&] {
    attention_backward<scalar_t>(grad_out, q, k, v, pq, pk, lse, dq, dk, dv, dpq, dpk, scale, kv_len, mask);
  });
}

void row_logits_forward(const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq, const at::Tensor& pk,
                        const at::Tensor& out, double scale, int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk);
  TORCH_CHECK(out.is_contiguous(), "out must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_logits_forward",
                             [&] { logits_forward<scalar_t>(q, k, pq, pk, out, scale, kv_len, mask); });
}

void row_logits_backward(const at::Tensor& grad_out, const at::Tensor& q, const at::Tensor& k, const at::Tensor& pq,
                         const at::Tensor& pk, const at::Tensor& dq, const at::Tensor& dk, const at::Tensor& dpq,
                         const at::Tensor& dpk, double scale, int64_t kv_len, int64_t mask) {
  check_inputs(q, k, pq, pk);
  check_cpu(grad_out, "grad_out", q.scalar_type());
  TORCH_CHECK(dpq.is_contiguous() && dpk.is_contiguous(), "dpq, dpk must be contiguous");
  AT_DISPATCH_FLOATING_TYPES(q.scalar_type(), "row_logits_backward", [&] {
    logits_backward<scalar_t>(grad_out, q, k, pq, pk, dq, dk, dpq, dpk, scale, kv_len, mask);
  });
}

}  // namespace aau
