// Batched log-domain Sinkhorn with a dustbin on the CPU (SPEC §1.3), forward and backward.
//
// One task per problem r: Z [n+1][m+1] (scores plus the phi row and column) is copied once into
// a per-thread buffer (it stays in L2 for the CPU sizes of the model). Each iteration is a
// single pass over the rows: row i gets its new u_i from the current v (a row log-sum-exp), and
// while the row is in L1 it is folded into running column statistics (max, sum) that give the
// next v, so the two half-steps share one read of Z. The dustbin row goes first: it is always
// finite and makes the running column maxima finite, so −inf scores need no special case.
//
// The backward replays the unrolled loop in reverse from the saved potentials (iters × (n+m+2)
// numbers per problem, no stored matrices), again one pass over the rows per iteration: the
// u-step of iteration k−1 and the v-step of iteration k touch row i back to back.
#include "common.h"

namespace aau {
namespace {

template <typename T>
struct Marginals {
  T log_total, log_mu, log_mu_dustbin, log_nu, log_nu_dustbin;
  Marginals(int64_t n, int64_t m)
      : log_total(std::log(T(n + m))),
        log_mu(-log_total),
        log_mu_dustbin(std::log(T(m)) - log_total),
        log_nu(-log_total),
        log_nu_dustbin(std::log(T(n)) - log_total) {}
};

// z [n+1][m+1] of problem r: scores, then phi in the last column and the last row.
template <typename T>
void load_z(const at::Tensor& scores, int64_t r, T phi, T* z) {
  const int64_t n = scores.size(1), m = scores.size(2), m1 = m + 1;
  const T* src = scores.data_ptr<T>() + r * scores.stride(0);
  for (int64_t i = 0; i < n; ++i) {
    gather(z + i * m1, src + i * scores.stride(1), m, scores.stride(2));
    z[i * m1 + m] = phi;
  }
  std::fill(z + n * m1, z + (n + 1) * m1, phi);
}

// log Σ_j exp(z_j + v_j)
template <typename T>
inline T row_lse(const T* z, const T* v, int64_t len) {
  const T top = max_over<T>(0, len, [z, v](int64_t j) { return z[j] + v[j]; });
  T sum = 0;
#pragma omp simd reduction(+ : sum)
  for (int64_t j = 0; j < len; ++j) sum += exp_fast(z[j] + v[j] - top);
  return top + std::log(sum);
}

// Running column log-sum-exp of z + u over rows, as (max, sum of exp(· − max)); one exp per
// element: exp(−|x − max|) either rescales the old sum or is the new term.
template <typename T>
inline void column_start(const T* z, T u, T* col_max, T* col_sum, int64_t len) {
  for (int64_t j = 0; j < len; ++j) {
    col_max[j] = z[j] + u;
    col_sum[j] = T(1);
  }
}

template <typename T>
inline void column_add(const T* z, T u, T* __restrict__ col_max, T* __restrict__ col_sum, int64_t len) {
#pragma omp simd
  for (int64_t j = 0; j < len; ++j) {
    const T x = z[j] + u;
    const T gap = x - col_max[j];  // −inf for a −inf score; col_max is always finite
    const T e = exp_fast(-std::abs(gap));
    const bool bigger = gap > T(0);
    col_sum[j] = bigger ? col_sum[j] * e + T(1) : col_sum[j] + e;
    col_max[j] = bigger ? x : col_max[j];
  }
}

template <typename T>
void forward_impl(const at::Tensor& scores, const at::Tensor& phi, const at::Tensor& out, const at::Tensor& u_hist,
                  const at::Tensor& v_hist, int64_t iters) {
  const int64_t problems = scores.size(0), n = scores.size(1), m = scores.size(2), n1 = n + 1, m1 = m + 1;
  const Marginals<T> mg(n, m);
  const T phi_value = phi.data_ptr<T>()[0];
  T *op = out.data_ptr<T>(), *uh = u_hist.data_ptr<T>(), *vh = v_hist.data_ptr<T>();

  at::parallel_for(0, problems, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> z(n1 * m1), col_max(m1), col_sum(m1);
    for (int64_t r = begin; r < end; ++r) {
      load_z(scores, r, phi_value, z.data());
      T* o = op + r * n1 * m1;
      if (iters == 0) {
        for (int64_t e = 0; e < n1 * m1; ++e) o[e] = z[e] + mg.log_total;
        continue;
      }
      // column statistics of Z + u for u = 0
      column_start(z.data() + n * m1, T(0), col_max.data(), col_sum.data(), m1);
      for (int64_t i = 0; i < n; ++i) column_add(z.data() + i * m1, T(0), col_max.data(), col_sum.data(), m1);
      for (int64_t it = 0; it < iters; ++it) {
        T* u = uh + (r * iters + it) * n1;
        T* v = vh + (r * iters + it) * m1;
        // v_j = log ν_j − logsumexp_i(Z_ij + u_i)
        for (int64_t j = 0; j < m1; ++j) v[j] = (j < m ? mg.log_nu : mg.log_nu_dustbin) - col_max[j] - std::log(col_sum[j]);
        const bool last = it + 1 == iters;
        // u_i = log μ_i − logsumexp_j(Z_ij + v_j), dustbin row first; then either the next
        // column statistics or, after the last iteration, the output row.
        for (int64_t step = 0; step < n1; ++step) {
          const int64_t i = step == 0 ? n : step - 1;
          const T* zi = z.data() + i * m1;
          u[i] = (i < n ? mg.log_mu : mg.log_mu_dustbin) - row_lse(zi, v, m1);
          if (last) {
            T* oi = o + i * m1;
            const T ui = u[i] + mg.log_total;
#pragma omp simd
            for (int64_t j = 0; j < m1; ++j) oi[j] = zi[j] + ui + v[j];
          } else if (step == 0) {
            column_start(zi, u[i], col_max.data(), col_sum.data(), m1);
          } else {
            column_add(zi, u[i], col_max.data(), col_sum.data(), m1);
          }
        }
      }
    }
  });
}

// Reverse of the unrolled loop. With Q^k_ij = exp(Z_ij + v^k_j + u^k_i − log μ_i) (the softmax of
// the u-step) and P^k_ij = exp(Z_ij + u^{k−1}_i + v^k_j − log ν_j) (that of the v-step):
//   u-step k:  dZ −= gu_i Q,  gv^k_j −= Σ_i gu^k_i Q_ij
//   v-step k:  dZ −= gv_j P,  gu^{k−1}_i = −Σ_j gv^k_j P_ij      (u^0 = 0)
// starting from dZ = G, gu^K = G·1, gv^K = Gᵀ1 (log T = Z + u^K + v^K + const).
template <typename T>
void backward_impl(const at::Tensor& grad_out, const at::Tensor& scores, const at::Tensor& phi,
                   const at::Tensor& u_hist, const at::Tensor& v_hist, const at::Tensor& dscores,
                   const at::Tensor& dphi, int64_t iters) {
  const int64_t problems = scores.size(0), n = scores.size(1), m = scores.size(2), n1 = n + 1, m1 = m + 1;
  const Marginals<T> mg(n, m);
  const T phi_value = phi.data_ptr<T>()[0];
  const T *uh = u_hist.data_ptr<T>(), *vh = v_hist.data_ptr<T>(), *gp = grad_out.data_ptr<T>();
  T* dsp = dscores.data_ptr<T>();
  std::vector<T> dphi_per_problem(problems);

  at::parallel_for(0, problems, 1, [&](int64_t begin, int64_t end) {
    std::vector<T> z(n1 * m1), dz(n1 * m1), gv(m1), gv_next(m1), v_shift(m1), zeros(n1, T(0));
    for (int64_t r = begin; r < end; ++r) {
      load_z(scores, r, phi_value, z.data());
      for (int64_t i = 0; i < n1; ++i)
        gather(dz.data() + i * m1, gp + r * grad_out.stride(0) + i * grad_out.stride(1), m1, grad_out.stride(2));
      const auto log_mu = [&](int64_t i) { return i < n ? mg.log_mu : mg.log_mu_dustbin; };
      if (iters > 0) {
        const T *u_last = uh + (r * iters + iters - 1) * n1, *v_last = vh + (r * iters + iters - 1) * m1;
        // output and u-step K: gu^K = G·1, gv^K = Gᵀ1 − Σ_i gu_i Q^K_ij
        std::fill(gv.begin(), gv.end(), T(0));
        for (int64_t i = 0; i < n1; ++i) {
          T* dzi = dz.data() + i * m1;
          const T* zi = z.data() + i * m1;
          T gu = 0;
#pragma omp simd reduction(+ : gu)
          for (int64_t j = 0; j < m1; ++j) gu += dzi[j];
          const T shift = u_last[i] - log_mu(i);
#pragma omp simd
          for (int64_t j = 0; j < m1; ++j) {
            const T g = dzi[j] - gu * exp_fast(zi[j] + v_last[j] + shift);
            dzi[j] = g;
            gv[j] += g;
          }
        }
        for (int64_t k = iters; k >= 1; --k) {
          const T* v_k = vh + (r * iters + k - 1) * m1;
          const T* u_prev = k > 1 ? uh + (r * iters + k - 2) * n1 : zeros.data();
          const T* v_prev = k > 1 ? vh + (r * iters + k - 2) * m1 : nullptr;
          for (int64_t j = 0; j < m1; ++j) v_shift[j] = v_k[j] - (j < m ? mg.log_nu : mg.log_nu_dustbin);
          std::fill(gv_next.begin(), gv_next.end(), T(0));
          for (int64_t i = 0; i < n1; ++i) {
            T* dzi = dz.data() + i * m1;
            const T* zi = z.data() + i * m1;
            // v-step k on row i: gu^{k−1}_i
            T acc = 0;
            const T ui = u_prev[i];
#pragma omp simd reduction(+ : acc)
            for (int64_t j = 0; j < m1; ++j) {
              const T t = gv[j] * exp_fast(zi[j] + ui + v_shift[j]);
              dzi[j] -= t;
              acc += t;
            }
            if (k == 1) continue;
            // u-step k−1 on row i
            const T gu = -acc, shift = ui - log_mu(i);
#pragma omp simd
            for (int64_t j = 0; j < m1; ++j) {
              const T t = gu * exp_fast(zi[j] + v_prev[j] + shift);
              dzi[j] -= t;
              gv_next[j] -= t;
            }
          }
          std::swap(gv, gv_next);
        }
      }
      // dS = dZ[:n, :m]; dphi = sum over the dustbin row and column
      T dphi_r = 0;
      for (int64_t i = 0; i < n; ++i) {
        std::copy_n(dz.data() + i * m1, m, dsp + (r * n + i) * m);
        dphi_r += dz[i * m1 + m];
      }
      for (int64_t j = 0; j < m1; ++j) dphi_r += dz[n * m1 + j];
      dphi_per_problem[r] = dphi_r;
    }
  });
  T total = 0;
  for (const T x : dphi_per_problem) total += x;  // fixed order: deterministic
  dphi.data_ptr<T>()[0] = total;
}

// scores [R, n, m], phi one element; the log plan [R, n+1, m+1] and potentials [R, iters, ·].
void check_inputs(const at::Tensor& scores, const at::Tensor& phi, const at::Tensor& u_hist, const at::Tensor& v_hist,
                  int64_t iters) {
  TORCH_CHECK(scores.dim() == 3 && phi.numel() == 1 && iters >= 0, "scores must be [R, n, m], phi a scalar, iters >= 0");
  const auto dtype = scores.scalar_type();
  const int64_t r = scores.size(0), n = scores.size(1), m = scores.size(2);
  check(scores, "scores", dtype, scores.sizes());
  check(phi, "phi", dtype, phi.sizes());
  check(u_hist, "u_hist", dtype, {r, iters, n + 1}, true);
  check(v_hist, "v_hist", dtype, {r, iters, m + 1}, true);
}

}  // namespace

void sinkhorn_forward(const at::Tensor& scores, const at::Tensor& phi, const at::Tensor& out,
                      const at::Tensor& u_hist, const at::Tensor& v_hist, int64_t iters) {
  check_inputs(scores, phi, u_hist, v_hist, iters);
  const auto dtype = scores.scalar_type();
  check(out, "out", dtype, {scores.size(0), scores.size(1) + 1, scores.size(2) + 1}, true);
  AT_DISPATCH_FLOATING_TYPES(dtype, "sinkhorn_forward",
                             [&] { forward_impl<scalar_t>(scores, phi, out, u_hist, v_hist, iters); });
}

void sinkhorn_backward(const at::Tensor& grad_out, const at::Tensor& scores, const at::Tensor& phi,
                       const at::Tensor& u_hist, const at::Tensor& v_hist, const at::Tensor& dscores,
                       const at::Tensor& dphi, int64_t iters) {
  check_inputs(scores, phi, u_hist, v_hist, iters);
  const auto dtype = scores.scalar_type();
  check(grad_out, "grad_out", dtype, {scores.size(0), scores.size(1) + 1, scores.size(2) + 1});
  check(dscores, "dscores", dtype, scores.sizes(), true);
  check(dphi, "dphi", dtype, dphi.sizes(), true);
  TORCH_CHECK(dphi.numel() == 1, "dphi must have one element");
  AT_DISPATCH_FLOATING_TYPES(dtype, "sinkhorn_backward", [&] {
    backward_impl<scalar_t>(grad_out, scores, phi, u_hist, v_hist, dscores, dphi, iters);
  });
}

}  // namespace aau
