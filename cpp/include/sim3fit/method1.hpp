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

// Method 1's propagation in two steps. Every output is linear in ten point sums
//   ρ = (a, c, c', b):  a = Σ(A_α δr_α + A'_α δr'_α), c = Σ δr_α, c' = Σ δr'_α,
//   b = Σ(e_αᵀ δr_α + e'_αᵀ δr'_α),
// with A_α = −[ũ'_α]×R, A'_α = [Rũ_α]×, e_α = −s ũ_α/S, e'_α = ũ'_α/(sS); then
//   ω = G⁻¹a, s = b, t = c'/n − (s/n)·R·c − b·Rc + s[Rc]×ω.
// So cov = M·C·Mᵀ with C = Σ_α J_α V0[r_α] J_αᵀ + J'_α V0[r'_α] J'_αᵀ the 10×10 covariance of ρ
// (J_α = [A_α; I; 0; e_αᵀ], J'_α = [A'_α; 0; I; e'_αᵀ]) and M the fixed map above: per point only
// 3×3 products, in a branch-free loop over scalars that vectorises (the sandwich of each point's
// 7×3 Jacobian it replaces was three fifths of a Method 1 fit of 10 points).
namespace m1 {
// Accumulator layout: C_aa (6, upper), C_ac (9), C_ac' (9), C_ab (3), C_cb (3), C_c'b (3),
// C_bb (1), C_cc = ΣV (6, upper), C_c'c' = ΣV' (6, upper).
constexpr int AA = 0, AC = 6, ACP = 15, AB = 24, CB = 27, CPB = 30, BB = 33, CC = 34, CPCP = 40, SIZE = 46;
}  // namespace m1

inline void method1_sums(const Problem& p, const PropagationSetup& cs, int64_t start, int64_t stop, double* out) {
  const double r00 = cs.R[0][0], r01 = cs.R[0][1], r02 = cs.R[0][2];
  const double r10 = cs.R[1][0], r11 = cs.R[1][1], r12 = cs.R[1][2];
  const double r20 = cs.R[2][0], r21 = cs.R[2][1], r22 = cs.R[2][2];
  const double c0 = cs.c[0], c1 = cs.c[1], c2 = cs.c[2], d0 = cs.cp[0], d1 = cs.cp[1], d2 = cs.cp[2];
  const bool with_scale = cs.npar == 7;
  const double fs = with_scale ? -cs.s / cs.S : 0.0, fd = with_scale ? 1.0 / (cs.s * cs.S) : 0.0;
  const double* src = p.src;
  const double* dst = p.dst;
  const double* Vs = p.Vs;
  const double* Vd = p.Vd;
  const int64_t ss = p.vs_stride, sd = p.vd_stride;
  double aa00 = 0, aa01 = 0, aa02 = 0, aa11 = 0, aa12 = 0, aa22 = 0;
  double ac00 = 0, ac01 = 0, ac02 = 0, ac10 = 0, ac11 = 0, ac12 = 0, ac20 = 0, ac21 = 0, ac22 = 0;
  double ad00 = 0, ad01 = 0, ad02 = 0, ad10 = 0, ad11 = 0, ad12 = 0, ad20 = 0, ad21 = 0, ad22 = 0;
  double ab0 = 0, ab1 = 0, ab2 = 0, cb0 = 0, cb1 = 0, cb2 = 0, db0 = 0, db1 = 0, db2 = 0, bb = 0;
  double v00 = 0, v01 = 0, v02 = 0, v11 = 0, v12 = 0, v22 = 0;
  double w00 = 0, w01 = 0, w02 = 0, w11 = 0, w12 = 0, w22 = 0;
#pragma omp simd reduction(+ : aa00, aa01, aa02, aa11, aa12, aa22, ac00, ac01, ac02, ac10, ac11, ac12, ac20, ac21, \
                           ac22, ad00, ad01, ad02, ad10, ad11, ad12, ad20, ad21, ad22, ab0, ab1, ab2, cb0, cb1, cb2, \
                           db0, db1, db2, bb, v00, v01, v02, v11, v12, v22, w00, w01, w02, w11, w12, w22)
  for (int64_t i = start; i < stop; ++i) {
    const double ux = src[3 * i] - c0, uy = src[3 * i + 1] - c1, uz = src[3 * i + 2] - c2;
    const double vx = dst[3 * i] - d0, vy = dst[3 * i + 1] - d1, vz = dst[3 * i + 2] - d2;
    const double qx = r00 * ux + r01 * uy + r02 * uz;  // q = Rũ
    const double qy = r10 * ux + r11 * uy + r12 * uz;
    const double qz = r20 * ux + r21 * uy + r22 * uz;
    const double* V = Vs + i * ss;
    const double s00 = V[0], s01 = V[1], s02 = V[2], s11 = V[4], s12 = V[5], s22 = V[8];
    const double* W = Vd + i * sd;
    const double t00 = W[0], t01 = W[1], t02 = W[2], t11 = W[4], t12 = W[5], t22 = W[8];
    // RV = R·V (rows), then A·V = −[ũ']×(RV) column by column
    const double m00 = r00 * s00 + r01 * s01 + r02 * s02, m01 = r00 * s01 + r01 * s11 + r02 * s12,
                 m02 = r00 * s02 + r01 * s12 + r02 * s22;
    const double m10 = r10 * s00 + r11 * s01 + r12 * s02, m11 = r10 * s01 + r11 * s11 + r12 * s12,
                 m12 = r10 * s02 + r11 * s12 + r12 * s22;
    const double m20 = r20 * s00 + r21 * s01 + r22 * s02, m21 = r20 * s01 + r21 * s11 + r22 * s12,
                 m22 = r20 * s02 + r21 * s12 + r22 * s22;
    const double x00 = vz * m10 - vy * m20, x01 = vz * m11 - vy * m21, x02 = vz * m12 - vy * m22;  // A·V
    const double x10 = vx * m20 - vz * m00, x11 = vx * m21 - vz * m01, x12 = vx * m22 - vz * m02;
    const double x20 = vy * m00 - vx * m10, x21 = vy * m01 - vx * m11, x22 = vy * m02 - vx * m12;
    // A'·V' = [q]×V'
    const double y00 = qy * t02 - qz * t01, y01 = qy * t12 - qz * t11, y02 = qy * t22 - qz * t12;
    const double y10 = qz * t00 - qx * t02, y11 = qz * t01 - qx * t12, y12 = qz * t02 - qx * t22;
    const double y20 = qx * t01 - qy * t00, y21 = qx * t11 - qy * t01, y22 = qx * t12 - qy * t02;
    // (A·V)·Aᵀ with Aᵀ = Rᵀ[ũ']×: first (A·V)·Rᵀ = n, then n·[ũ']×
    const double n00 = x00 * r00 + x01 * r01 + x02 * r02, n01 = x00 * r10 + x01 * r11 + x02 * r12,
                 n02 = x00 * r20 + x01 * r21 + x02 * r22;
    const double n10 = x10 * r00 + x11 * r01 + x12 * r02, n11 = x10 * r10 + x11 * r11 + x12 * r12,
                 n12 = x10 * r20 + x11 * r21 + x12 * r22;
    const double n20 = x20 * r00 + x21 * r01 + x22 * r02, n21 = x20 * r10 + x21 * r11 + x22 * r12;  // (n22 unused)
    // row r of n·[v]×: (n_r1 vz − n_r2 vy, n_r2 vx − n_r0 vz, n_r0 vy − n_r1 vx); (A'V')A'ᵀ = −(A'V')[q]×
    aa00 += (n01 * vz - n02 * vy) - (y01 * qz - y02 * qy);
    aa01 += (n02 * vx - n00 * vz) - (y02 * qx - y00 * qz);
    aa02 += (n00 * vy - n01 * vx) - (y00 * qy - y01 * qx);
    aa11 += (n12 * vx - n10 * vz) - (y12 * qx - y10 * qz);
    aa12 += (n10 * vy - n11 * vx) - (y10 * qy - y11 * qx);
    aa22 += (n20 * vy - n21 * vx) - (y20 * qy - y21 * qx);
    ac00 += x00; ac01 += x01; ac02 += x02; ac10 += x10; ac11 += x11; ac12 += x12; ac20 += x20; ac21 += x21; ac22 += x22;
    ad00 += y00; ad01 += y01; ad02 += y02; ad10 += y10; ad11 += y11; ad12 += y12; ad20 += y20; ad21 += y21; ad22 += y22;
    // the scale: e = fs·ũ, e' = fd·ũ' (both 0 for a rigid fit)
    const double ex = fs * ux, ey = fs * uy, ez = fs * uz, fx = fd * vx, fy = fd * vy, fz = fd * vz;
    const double ve0 = s00 * ex + s01 * ey + s02 * ez, ve1 = s01 * ex + s11 * ey + s12 * ez,
                 ve2 = s02 * ex + s12 * ey + s22 * ez;  // V·e
    const double wf0 = t00 * fx + t01 * fy + t02 * fz, wf1 = t01 * fx + t11 * fy + t12 * fz,
                 wf2 = t02 * fx + t12 * fy + t22 * fz;  // V'·e'
    ab0 += x00 * ex + x01 * ey + x02 * ez + y00 * fx + y01 * fy + y02 * fz;
    ab1 += x10 * ex + x11 * ey + x12 * ez + y10 * fx + y11 * fy + y12 * fz;
    ab2 += x20 * ex + x21 * ey + x22 * ez + y20 * fx + y21 * fy + y22 * fz;
    cb0 += ve0; cb1 += ve1; cb2 += ve2;
    db0 += wf0; db1 += wf1; db2 += wf2;
    bb += ex * ve0 + ey * ve1 + ez * ve2 + fx * wf0 + fy * wf1 + fz * wf2;
    v00 += s00; v01 += s01; v02 += s02; v11 += s11; v12 += s12; v22 += s22;
    w00 += t00; w01 += t01; w02 += t02; w11 += t11; w12 += t12; w22 += t22;
  }
  const double row[m1::SIZE] = {aa00, aa01, aa02, aa11, aa12, aa22, ac00, ac01, ac02, ac10, ac11, ac12,
                                ac20, ac21, ac22, ad00, ad01, ad02, ad10, ad11, ad12, ad20, ad21, ad22,
                                ab0,  ab1,  ab2,  cb0,  cb1,  cb2,  db0,  db1,  db2,  bb,   v00,  v01,
                                v02,  v11,  v12,  v22,  w00,  w01,  w02,  w11,  w12,  w22};
  for (int k = 0; k < m1::SIZE; ++k) out[k] = row[k];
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
  double sums[m1::SIZE];
  passes.sum(m1::SIZE, [&](int64_t st, int64_t e, double* row) { method1_sums(p, cs, st, e, row); }, sums);
  // C (10×10) over ρ = (a, c, c', b) from the sums
  double C[10][10] = {};
  auto sym3 = [&](int at, int off) {
    const double* u = sums + off;
    const double v[3][3] = {{u[0], u[1], u[2]}, {u[1], u[3], u[4]}, {u[2], u[4], u[5]}};
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) C[at + r][at + q] = v[r][q];
  };
  sym3(0, m1::AA);
  sym3(3, m1::CC);
  sym3(6, m1::CPCP);
  for (int r = 0; r < 3; ++r) {
    for (int q = 0; q < 3; ++q) {
      C[r][3 + q] = C[3 + q][r] = sums[m1::AC + 3 * r + q];
      C[r][6 + q] = C[6 + q][r] = sums[m1::ACP + 3 * r + q];
    }
    C[r][9] = C[9][r] = sums[m1::AB + r];
    C[3 + r][9] = C[9][3 + r] = sums[m1::CB + r];
    C[6 + r][9] = C[9][6 + r] = sums[m1::CPB + r];
  }
  C[9][9] = sums[m1::BB];
  // M (npar × 10): ω = G⁻¹a; t = c'/n − (sr/n)·R·c − b·Rc + sr[Rc]×ω; s = b (sr = 1 when rigid)
  const double sr = npar == 6 ? 1.0 : s;
  const double inv_n = 1.0 / static_cast<double>(cs.n);
  double cx[3][3], cxGi[3][3];
  hat(cs.Rc, cx);
  matmul3(cx, Gi, cxGi);
  double M[7][10] = {};
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) {
      M[r][q] = Gi[r][q];
      M[3 + r][q] = sr * cxGi[r][q];
      M[3 + r][3 + q] = -sr * inv_n * cs.R[r][q];
      M[3 + r][6 + q] = r == q ? inv_n : 0.0;
    }
  if (npar == 7) {
    for (int r = 0; r < 3; ++r) M[3 + r][9] = -cs.Rc[r];
    M[6][9] = 1.0;
  }
  double MC[7][10];
  for (int r = 0; r < npar; ++r)
    for (int q = 0; q < 10; ++q) {
      double acc = 0.0;
      for (int k = 0; k < 10; ++k) acc += M[r][k] * C[k][q];
      MC[r][q] = acc;
    }
  for (int r = 0; r < npar; ++r)
    for (int q = r; q < npar; ++q) {
      double acc = 0.0;
      for (int k = 0; k < 10; ++k) acc += MC[r][k] * M[q][k];
      cov[7 * r + q] = cov[7 * q + r] = acc;
    }
}

}  // namespace sim3fit
