// Method 1 of §6 — centroids, RMS scale s = sqrt(Σ‖r̃'‖² / Σ‖r̃‖²), SVD rotation — and its
// first-order covariance, propagated from every point's V0[r_α], V0[r'_α].
//
// With ũ_α = r_α − c, ũ'_α = r'_α − c', K = Σ ũ'ũᵀ, B = K Rᵀ (symmetric at the SVD rotation),
// G = tr B·I − B and S = Σ‖ũ_α‖²:
//   ∂ω/∂r_α = −G⁻¹[ũ'_α]×R,   ∂ω/∂r'_α = G⁻¹[Rũ_α]×
//   ∂s/∂r_α = −s ũ_αᵀ/S,      ∂s/∂r'_α = ũ'_αᵀ/(sS)
//   δt = δr'_c − δs·Rc − s·R δc + s[Rc]×δω   (t = r'_c − sRc; c the src centroid)
// and cov = Σ_α J_α V0[r_α] J_αᵀ + J'_α V0[r'_α] J'_αᵀ over (ω, t, s).
#pragma once

#include <cstdint>

#include "cost.hpp"
#include "frame.hpp"
#include "linalg.hpp"
#include "parallel.hpp"

namespace sim3fit {

// What the first-order propagation of Methods 1 and 2 shares: the estimate (R, s), the frame
// (centroids c, c'), S = Σ‖ũ_α‖² and the number of points.
struct PropagationSetup {
  double c[3], cp[3], Rc[3];
  double R[3][3];
  double s, S;
  int npar;
  int64_t n;
};

inline PropagationSetup propagation_setup(const Prepared& pr, const double R[3][3], double s, int npar, int64_t n) {
  PropagationSetup cs;
  for (int k = 0; k < 3; ++k) {
    cs.c[k] = pr.c[k];
    cs.cp[k] = pr.cp[k];
  }
  mat3_copy(R, cs.R);
  matvec3(R, pr.c, cs.Rc);
  cs.s = s;
  cs.S = pr.Ssrc[0][0] + pr.Ssrc[1][1] + pr.Ssrc[2][2];
  cs.npar = npar;
  cs.n = n;
  return cs;
}

// Σ over points [start, stop) of J_α V0[r_α] J_αᵀ + J'_α V0[r'_α] J'_αᵀ (upper triangle into
// out[7r + q], 49 wide) for an estimator that takes the centroids, the RMS scale and some rotation:
// rotation(i, ũ, ũ', Ws, Wd) gives ∂ω/∂r_α (Ws) and ∂ω/∂r'_α (Wd); the rest is common:
//   ∂s/∂r_α = −s ũ_αᵀ/S, ∂s/∂r'_α = ũ'_αᵀ/(sS);  δt = δr'_c − δs·Rc − s·R δc + s[Rc]×δω.
template <class RotationJacobians>
void propagate_range(const Problem& p, const PropagationSetup& cs, RotationJacobians&& rotation, int64_t start,
                     int64_t stop, double* out) {
  const int npar = cs.npar;
  const double sr = npar == 6 ? 1.0 : cs.s;  // the scale that multiplies δc in δt
  const double inv_n = 1.0 / static_cast<double>(cs.n);
  for (int k = 0; k < 49; ++k) out[k] = 0.0;
  double cx[3][3];
  hat(cs.Rc, cx);
  double Js[7][3] = {}, Jd[7][3] = {};
  for (int64_t i = start; i < stop; ++i) {
    double u[3], v[3];
    for (int k = 0; k < 3; ++k) {
      u[k] = p.src[3 * i + k] - cs.c[k];
      v[k] = p.dst[3 * i + k] - cs.cp[k];
    }
    double Ws[3][3], Wd[3][3], Ts[3][3], Td[3][3];
    rotation(i, u, v, Ws, Wd);
    matmul3(cx, Ws, Ts);
    matmul3(cx, Wd, Td);
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k) {
        Ts[r][k] = (-sr * inv_n) * cs.R[r][k] + sr * Ts[r][k];
        Td[r][k] = (r == k ? inv_n : 0.0) + sr * Td[r][k];
        Js[r][k] = Ws[r][k];
        Jd[r][k] = Wd[r][k];
      }
    if (npar == 7)
      for (int k = 0; k < 3; ++k) {
        const double ds_s = -cs.s * u[k] / cs.S, ds_d = v[k] / (cs.s * cs.S);
        Js[6][k] = ds_s;
        Jd[6][k] = ds_d;
        for (int r = 0; r < 3; ++r) {
          Ts[r][k] -= cs.Rc[r] * ds_s;
          Td[r][k] -= cs.Rc[r] * ds_d;
        }
      }
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k) {
        Js[3 + r][k] = Ts[r][k];
        Jd[3 + r][k] = Td[r][k];
      }
    for (int which = 0; which < 2; ++which) {
      const double(*J3)[3] = which == 0 ? Js : Jd;
      const double* V = which == 0 ? p.Vs + i * p.vs_stride : p.Vd + i * p.vd_stride;
      for (int r = 0; r < npar; ++r) {
        double X[3];
        for (int k = 0; k < 3; ++k) X[k] = J3[r][0] * V[k] + J3[r][1] * V[3 + k] + J3[r][2] * V[6 + k];
        for (int q = r; q < npar; ++q) out[7 * r + q] += X[0] * J3[q][0] + X[1] * J3[q][1] + X[2] * J3[q][2];
      }
    }
  }
}

// The summed upper triangle of a propagation into the symmetric cov (7×7, leading npar block).
inline void symmetric_from_upper(const double* sums, int npar, double* cov) {
  for (int r = 0; r < npar; ++r)
    for (int q = r; q < npar; ++q) cov[7 * r + q] = cov[7 * q + r] = sums[7 * r + q];
}

// The first-order covariance of Method 1 at (R, s), a priori (per unit ε²), into cov (7×7).
inline void method1_covariance(const Problem& p, const Prepared& pr, const double R[3][3], double s, int npar,
                               Passes& passes, double* cov) {
  const PropagationSetup cs = propagation_setup(pr, R, s, npar, p.n);
  double B[3][3], G[3][3], Gi[3][3];
  matmul3(pr.K, R, B, false, true);
  const double tr = B[0][0] + B[1][1] + B[2][2];
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) G[r][q] = (r == q ? tr : 0.0) - 0.5 * (B[r][q] + B[q][r]);
  if (!inverse3(G, Gi)) return;  // cov stays inf: the rotation is not determined
  auto rotation = [&](int64_t, const double* u, const double* v, double Ws[3][3], double Wd[3][3]) {
    double vx[3][3], rx[3][3], M1[3][3], Ru[3];
    matvec3(cs.R, u, Ru);
    hat(v, vx);
    hat(Ru, rx);
    matmul3(vx, cs.R, M1);
    matmul3(Gi, M1, Ws);  // ∂ω/∂r_α = −G⁻¹[ũ']×R
    for (int r = 0; r < 3; ++r)
      for (int k = 0; k < 3; ++k) Ws[r][k] = -Ws[r][k];
    matmul3(Gi, rx, Wd);  // ∂ω/∂r'_α = G⁻¹[Rũ]×
  };
  double sums[49];
  passes.sum(49, [&](int64_t st, int64_t e, double* row) { propagate_range(p, cs, rotation, st, e, row); }, sums);
  symmetric_from_upper(sums, npar, cov);
}

}  // namespace sim3fit
