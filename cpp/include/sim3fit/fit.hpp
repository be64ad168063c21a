// End-to-end fits of one problem: Method 3 (the ML similarity by LM, §5) and Method 1 (the closed
// form of §6 with J and its first-order covariance), checks and frame included; and the batch.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "cost.hpp"
#include "frame.hpp"
#include "lm.hpp"
#include "method1.hpp"
#include "method2.hpp"
#include "parallel.hpp"

namespace sim3fit {

// The estimate in the user's units with its a-priori covariance over (ω, t, s) (H⁻¹, leading
// npar block; inf where H is singular) and the gradient of J over (ω, t, s).
struct FitResult {
  FitInfo info;
  double R[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  double t[3] = {0, 0, 0};
  double s = 1.0;
  double cost = std::numeric_limits<double>::infinity();
  double cov[49];
  double grad[7] = {0, 0, 0, 0, 0, 0, 0};
  FitResult() {
    for (double& v : cov) v = std::numeric_limits<double>::infinity();
  }
};

// J, gradient and H (accumulator row) at (R, τ, σ) in `frame`, over all points.
inline void evaluate(const Problem& p, const Frame& frame, const double R[3][3], const double tau[3], double sigma,
                     Passes& passes, double* row) {
  passes.sum(acc::SIZE,
             [&](int64_t s, int64_t e, double* out) { accumulate_range(p, frame, R, tau, sigma, s, e, out); }, row);
}

// The LM of §5 on the problem in `frame` from (R0, τ0, σ0), its outcome recorded in info; false
// (info.code = kSingularStart) when a weight is singular at the start itself.
inline bool run_lm(const Problem& p, const Frame& frame, Passes& passes, const double R0[3][3], const double tau0[3],
                   double sigma0, int nfree, int max_iter, double gtol, FitInfo& info, LmState& st,
                   int rotation_axis = -1) {
  LmOptions opt;
  opt.nfree = nfree;
  opt.rotation_axis = rotation_axis;
  opt.max_iter = max_iter;
  opt.gtol = gtol;
  lm_minimise([&](const double R[3][3], const double tau[3], double sigma,
                  double* row) { evaluate(p, frame, R, tau, sigma, passes, row); },
              R0, tau0, sigma0, opt, st);
  info.iterations = st.iterations;
  info.status = st.status;
  info.nbad = st.acc[acc::NBAD];
  if (st.status == kSingularWeight && st.iterations == 0) {
    info.code = kSingularStart;
    return false;
  }
  return true;
}

// A starting similarity for the LM instead of Method 1's (user frame).
struct Start {
  double R[3][3];
  double t[3];
  double s;
};

// The rotation about e_k nearest Method 1's in the least-squares sense: the 2-D Procrustes of the
// components across the axis of the centred cross moment K = Σ(r' − c')(r − c)ᵀ, θ = atan2(B, A)
// with A = K_ii + K_jj, B = K_ji − K_ij ((i, j, k) cyclic), maximising Σ(r' − c')ᵀR(θ)(r − c).
inline void axis_start(const double K[3][3], int k, double R[3][3]) {
  const int i = (k + 1) % 3, j = (k + 2) % 3;
  const double th = std::atan2(K[j][i] - K[i][j], K[i][i] + K[j][j]);
  const double c = std::cos(th), s = std::sin(th);
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) R[r][q] = r == q ? 1.0 : 0.0;
  R[i][i] = c; R[i][j] = -s;
  R[j][i] = s; R[j][j] = c;
}

// The LM's end state (frame u = (r − c)/a, u' = (r' − c')/b) in the user's units: R, t, s, J,
// the a-priori covariance Jm·H⁻¹·Jmᵀ over (ω, t, s) and the gradient (Jmᵀ g_user = g_frame).
// Out of line, as fit_ml: every caller (a single fit, the robust fit's final one, the batch) runs
// the same instructions, so their results agree to the bit (FMA contraction follows inlining).
SIM3FIT_NOINLINE inline void to_user_frame(const LmState& st, const double c[3], const double cp[3], double a, double b, int npar,
                          int rotation_axis, FitResult& res) {
  reorthonormalise(st.R, res.R);
  const double s = npar == 6 ? 1.0 : st.sigma * b / a;
  double Rc[3];
  matvec3(res.R, c, Rc);
  for (int j = 0; j < 3; ++j) res.t[j] = b * st.tau[j] - s * Rc[j] + cp[j];
  res.s = s;
  res.cost = st.acc[acc::J];
  double Jm[49];
  frame_jacobian(res.R, s, c, a, b, npar, Jm);
  if (!transformed_inverse(st.acc + acc::H, Jm, npar, res.cov, rotation_axis)) res.info.singular_h = true;
  // solved block by block (Jm = [[I, 0, 0], [A, bI, c], [0, 0, b/a]])
  const double* g = st.acc + acc::G;
  for (int i = 0; i < 3; ++i) res.grad[3 + i] = g[3 + i] / b;
  if (npar == 7) {
    double a3 = 0.0;
    for (int i = 0; i < 3; ++i) a3 += Jm[7 * (3 + i) + 6] * res.grad[3 + i];
    res.grad[6] = (g[6] - a3) * a / b;
  }
  for (int i = 0; i < 3; ++i) {
    double a3 = 0.0;
    for (int k = 0; k < 3; ++k) a3 += Jm[7 * (3 + k) + i] * res.grad[3 + k];
    res.grad[i] = g[i] - a3;
  }
}

// Method 3 for one problem; npar 7 (similarity) or 6 (rigid); from Method 1, or from `start`.
// rotation_axis k (0, 1, 2): R turns about e_k only (from axis_start, or from `start`, whose R
// must be such a rotation).
SIM3FIT_NOINLINE inline void fit_ml(const Problem& p, int npar, int max_iter, double gtol, int threads, FitResult& res,
                   const Start* start = nullptr, int rotation_axis = -1) {
  Passes passes(p.n, threads);
  Prepared pr;
  if (!prepare(p, passes, res.info, pr, true, rotation_axis)) return;
  const double a = pr.a, b = pr.b;
  const Frame frame{{pr.c[0], pr.c[1], pr.c[2]}, {pr.cp[0], pr.cp[1], pr.cp[2]}, 1.0 / a, 1.0 / b};
  double s1 = npar == 6 ? 1.0 : b / a;
  double tau0[3] = {0, 0, 0};  // Method 1: t = r'_c − sRr_c, τ = 0
  if (start) {  // τ = (s·R·c + t − c')/b, σ = s·a/b
    s1 = npar == 6 ? 1.0 : start->s;
    mat3_copy(start->R, pr.R1);
    double Rc[3];
    matvec3(start->R, pr.c, Rc);
    for (int j = 0; j < 3; ++j) tau0[j] = (s1 * Rc[j] + start->t[j] - pr.cp[j]) / b;
  } else if (rotation_axis >= 0) {
    axis_start(pr.K, rotation_axis, pr.R1);
  }
  LmState st;
  if (!run_lm(p, frame, passes, pr.R1, tau0, s1 * a / b, npar, max_iter, gtol, res.info, st, rotation_axis))
    return;
  to_user_frame(st, pr.c, pr.cp, a, b, npar, rotation_axis, res);
}

// The estimate of the methods that take the centroids and the RMS scale (Methods 1 and 2): R, s,
// t = r'_c − s·R·r_c, and J (9) there (τ = 0 in the frame). False, with the problem code, when a
// weight is singular there.
inline bool centroid_estimate(const Problem& p, const Prepared& pr, const double R[3][3], double s, Passes& passes,
                              FitResult& res) {
  mat3_copy(R, res.R);
  double Rc[3];
  matvec3(res.R, pr.c, Rc);
  for (int j = 0; j < 3; ++j) res.t[j] = pr.cp[j] - s * Rc[j];
  const Frame frame{{pr.c[0], pr.c[1], pr.c[2]}, {pr.cp[0], pr.cp[1], pr.cp[2]}, 1.0 / pr.a, 1.0 / pr.b};
  const double tau0[3] = {0, 0, 0}, sigma = s * pr.a / pr.b;
  double row[3];  // acc::J, acc::JSCALE, acc::NBAD: J alone (no gradient or H)
  passes.sum(3, [&](int64_t st, int64_t e, double* out) { cost_range(p, frame, res.R, tau0, sigma, st, e, out); },
             row);
  if (row[acc::NBAD] > 0) {
    res.info.code = kSingularStart;
    res.info.nbad = row[acc::NBAD];
    return false;
  }
  res.s = s;
  res.cost = row[acc::J];
  return true;
}

// Method 1 for one problem: the closed form, J (9) at it and its first-order covariance.
inline void fit_isotropic(const Problem& p, int npar, int threads, FitResult& res) {
  Passes passes(p.n, threads);
  Prepared pr;
  if (!prepare(p, passes, res.info, pr)) return;
  const double s = npar == 6 ? 1.0 : pr.b / pr.a;
  if (!centroid_estimate(p, pr, pr.R1, s, passes, res)) return;
  method1_covariance(p, pr, res.R, s, npar, passes, res.cov);
}

// Method 2 for one problem: Method 1's t and s with the FNS rotation, J (9) at the estimate and
// its first-order covariance. `fns` receives the FNS run (for its message).
inline void fit_ml_rotation(const Problem& p, int npar, int max_iter, int threads, FitResult& res, FnsResult& fns) {
  Passes passes(p.n, threads);
  Prepared pr;
  if (!prepare(p, passes, res.info, pr)) return;
  const double a = pr.a, b = pr.b;
  const double s = npar == 6 ? 1.0 : b / a;
  const double sa = s * a;  // x = ũ/a, y = ũ'/(s·a), V/a², V'/(s·a)²: O(1) data
  FnsOptions opt;
  opt.max_iter = max_iter;
  fns = fns_normalised(p, pr.c, pr.cp, a, sa, opt);
  double R[3][3];
  fns_chosen_rotation(fns, R);
  res.info.iterations = fns.iterations;
  if (!centroid_estimate(p, pr, R, s, passes, res)) return;
  method2_covariance(p, pr, res.R, s, npar, passes, res.cov);
}

// The rotation only, dst ≈ R·src, by the LM (nfree = 3) from the SVD rotation of the uncentred
// points (solver 0) or by FNS (solver 1, `fns` receives the run). cov is H⁻¹ over ω (3×3 block).
inline void fit_rotation(const Problem& p, int solver, int max_iter, double gtol, int threads, FitResult& res,
                         FnsResult& fns) {
  Passes passes(p.n, threads);
  Prepared pr;
  if (!prepare(p, passes, res.info, pr, false)) return;
  const double a = std::sqrt(0.5 * (pr.a * pr.a + pr.b * pr.b));  // one scale for both: σ stays 1
  const Frame frame{{0, 0, 0}, {0, 0, 0}, 1.0 / a, 1.0 / a};
  const double tau0[3] = {0, 0, 0};
  double H[49];
  if (solver == 0) {
    LmState st;
    if (!run_lm(p, frame, passes, pr.R1, tau0, 1.0, 3, max_iter, gtol, res.info, st)) return;
    reorthonormalise(st.R, res.R);
    res.cost = st.acc[acc::J];
    std::copy(st.acc + acc::H, st.acc + acc::H + 49, H);
  } else {
    FnsOptions opt;
    opt.max_iter = max_iter;
    const double origin[3] = {0, 0, 0};
    fns = fns_normalised(p, origin, origin, a, a, opt);
    fns_chosen_rotation(fns, res.R);
    double row[acc::SIZE];
    evaluate(p, frame, res.R, tau0, 1.0, passes, row);
    if (row[acc::NBAD] > 0) {
      res.info.code = kSingularStart;
      res.info.nbad = row[acc::NBAD];
      return;
    }
    res.cost = row[acc::J];
    res.info.iterations = fns.iterations;
    std::copy(row + acc::H, row + acc::H + 49, H);
  }
  if (!inverse_jacobi(H, 3, res.cov)) res.info.singular_h = true;
}

// The KCR lower bound H̄⁻¹ over (ω, t, s) (per unit ε²): the Gauss–Newton Hessian (30) at the true
// points src and dst = T(src) and the true (R, t, s), where it is the Fisher information. Checks
// as for a fit; info.singular_h when H̄ is singular.
inline void kcr_bound(const Problem& p, const Start& truth, int npar, FitResult& res, int rotation_axis = -1) {
  Passes passes(p.n, 1);
  Prepared pr;
  if (!prepare(p, passes, res.info, pr, true, rotation_axis)) return;
  const double a = pr.a, b = pr.b;
  const Frame frame{{pr.c[0], pr.c[1], pr.c[2]}, {pr.cp[0], pr.cp[1], pr.cp[2]}, 1.0 / a, 1.0 / b};
  double Rc[3], tau[3];
  matvec3(truth.R, pr.c, Rc);
  for (int j = 0; j < 3; ++j) tau[j] = (truth.s * Rc[j] + truth.t[j] - pr.cp[j]) / b;
  double row[acc::SIZE];
  evaluate(p, frame, truth.R, tau, truth.s * a / b, passes, row);
  if (row[acc::NBAD] > 0) {
    res.info.code = kSingularStart;
    res.info.nbad = row[acc::NBAD];
    return;
  }
  mat3_copy(truth.R, res.R);
  std::copy(truth.t, truth.t + 3, res.t);
  res.s = truth.s;
  res.cost = row[acc::J];
  double Jm[49];
  frame_jacobian(truth.R, truth.s, pr.c, a, b, npar, Jm);
  if (!transformed_inverse(row + acc::H, Jm, npar, res.cov, rotation_axis)) res.info.singular_h = true;
}

// Many problems, one per thread: src, dst (B, N, 3); covariances (Bv, Nv, 3, 3) with Bv, Nv in
// {1, B}, {1, N} (strides given in doubles per problem and per point). With `counts`, problem b
// is its first counts[b] points (a ragged batch padded to N; the padding is never read).
struct BatchInput {
  const double* src;
  const double* dst;
  const double* Vs;
  const double* Vd;
  int64_t B, N;
  int64_t vs_problem_stride, vs_point_stride;
  int64_t vd_problem_stride, vd_point_stride;
  const int64_t* counts = nullptr;
};

inline Problem batch_problem(const BatchInput& in, int64_t b) {
  const int64_t n = in.counts ? in.counts[b] : in.N;
  return Problem{in.src + b * 3 * in.N, in.dst + b * 3 * in.N, in.Vs + b * in.vs_problem_stride,
                 in.Vd + b * in.vd_problem_stride, n, in.vs_point_stride, in.vd_point_stride};
}

// The estimators of §6 by number: Method 3 (ML similarity), 1 (isotropic), 2 (ML rotation).
enum BatchMethod : int { kMethodMl = 0, kMethodIsotropic = 1, kMethodMlRotation = 2 };

// B problems in parallel, one per thread; store(b, result, fns) receives each (fns is the FNS run
// of Method 2, empty for the others).
template <class Store>
void fit_batch(const BatchInput& in, int method, int npar, int max_iter, double gtol, int threads, Store&& store) {
  parallel_for(in.B, threads, [&](int64_t b) {
    FitResult res;
    FnsResult fns{};
    const Problem p = batch_problem(in, b);
    if (method == kMethodIsotropic)
      fit_isotropic(p, npar, 1, res);
    else if (method == kMethodMlRotation)
      fit_ml_rotation(p, npar, max_iter, 1, res, fns);
    else
      fit_ml(p, npar, max_iter, gtol, 1, res);
    store(b, res, fns);
  });
}

}  // namespace sim3fit
