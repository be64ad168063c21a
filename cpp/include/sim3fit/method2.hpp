// Method 2 of §6: Method 1's centroids and scale with the ML rotation, by FNS on quaternions
// (fns.hpp, docs/method2.md), of x_α = ũ_α and y_α = ũ'_α/s with covariances V0[r_α] and
// V0[r'_α]/s²; and its first-order covariance.
#pragma once

#include <cmath>
#include <cstdint>
#include <vector>

#include "cost.hpp"
#include "fns.hpp"
#include "frame.hpp"
#include "linalg.hpp"
#include "method1.hpp"
#include "parallel.hpp"

namespace sim3fit {

// FNS on u, u', V, V' after dividing lengths by the power of two nearest their RMS norm (exact
// in binary: J and R do not change), so that the iteration works on O(1) numbers.
inline FnsResult fns_scaled(std::vector<double>& u, std::vector<double>& up, std::vector<double>& V,
                            std::vector<double>& Vp, int64_t n, const FnsOptions& opt, const double* q_init) {
  double ss = 0.0;
  for (int64_t k = 0; k < 3 * n; ++k) ss += u[k] * u[k] + up[k] * up[k];
  const double rms = std::sqrt(0.5 * ss / static_cast<double>(n));
  if (std::isfinite(rms) && rms > 0.0) {
    const double k = std::exp2(std::nearbyint(std::log2(rms)));
    for (double& x : u) x /= k;
    for (double& x : up) x /= k;
    for (double& x : V) x /= k * k;
    for (double& x : Vp) x /= k * k;
  }
  const FnsData data{u.data(), up.data(), V.data(), Vp.data(), n};
  return fns_solve(data, q_init, opt);
}

// FNS on the data in the frame x = (r − c)/a, y = (r' − c')/b with covariances V/a², V'/b²
// (per point; a shared covariance is repeated), from FNS's own start.
inline FnsResult fns_normalised(const Problem& p, const double* c, const double* cp, double a, double b,
                                const FnsOptions& opt) {
  const int64_t n = p.n;
  std::vector<double> u(3 * n), up(3 * n), V(9 * n), Vp(9 * n);
  for (int64_t i = 0; i < n; ++i) {
    for (int k = 0; k < 3; ++k) {
      u[3 * i + k] = (p.src[3 * i + k] - c[k]) / a;
      up[3 * i + k] = (p.dst[3 * i + k] - cp[k]) / b;
    }
    for (int k = 0; k < 9; ++k) {
      V[9 * i + k] = p.Vs[i * p.vs_stride + k] / (a * a);
      Vp[9 * i + k] = p.Vd[i * p.vd_stride + k] / (b * b);
    }
  }
  return fns_scaled(u, up, V, Vp, n, opt, nullptr);
}

// The rotation an FNS run stands for: its last iterate when it converged (or stopped as
// degenerate), else the iterate of lowest J; the identity if there is no finite one.
inline bool fns_chosen_rotation(const FnsResult& r, double R[3][3]) {
  const double* q = r.q;
  if (r.status == kFnsMaxIter || ((r.status == kFnsSingular || r.status == kFnsNonfinite) && std::isfinite(r.best_J)))
    q = r.best_q;
  const double norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (!(std::isfinite(norm) && norm > 0.0)) {
    mat3_identity(R);
    return false;
  }
  const double unit[4] = {q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm};
  quat_to_matrix(unit, R);
  return true;
}

// The first-order covariance (per unit ε²) of Method 2's (ω, t, s). R solves
// g(ω) = Σ A_αᵀ W_α e_α = 0 with e_α = y_α − R x_α, A_α = [R x_α]×, W_α = (R V_α Rᵀ + V'_α/s²)⁻¹;
// to first order (terms in e_α dropped, as in the Gauss–Newton H = Σ A_αᵀ W_α A_α)
// δω = −H⁻¹ Σ_α G_α δe_α with G_α = A_αᵀ W_α and δe_α = (δr'_α − δr'_c)/s − ũ'_α δs/s² − R(δr_α − δr_c):
// the centring and the scale enter through Σ_α G_α and the derivative of Σ G_α y_α in s.
inline void method2_covariance(const Problem& p, const Prepared& pr, const double R[3][3], double s, int npar,
                               Passes& passes, double* cov) {
  const PropagationSetup cs = propagation_setup(pr, R, s, npar, p.n);
  const double sr = npar == 6 ? 1.0 : s;
  // W_α and G_α = −[x_α]× W_α (x_α = R ũ_α) of one point
  auto point_G = [&](int64_t i, double G[3][3]) {
    double u[3], x[3], A[3][3], P[3][3], M[3][3], W[3][3], xx[3][3];
    for (int k = 0; k < 3; ++k) u[k] = p.src[3 * i + k] - cs.c[k];
    matvec3(cs.R, u, x);
    const double* Vs = p.Vs + i * p.vs_stride;
    const double* Vd = p.Vd + i * p.vd_stride;
    double Vm[3][3];
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) Vm[r][q] = Vs[3 * r + q];
    matmul3(cs.R, Vm, A);
    matmul3(A, cs.R, P, false, true);
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) M[r][q] = P[r][q] + Vd[3 * r + q] / (sr * sr);
    if (!inverse3(M, W)) return false;
    hat(x, xx);
    matmul3(xx, W, G);
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) G[r][q] = -G[r][q];
    return true;
  };
  // pass 1: H = Σ G_α [x_α]×, Σ G_α, g_s = −Σ G_α ũ'_α / s² (21 numbers); 21st slot counts failures
  double sums[22];
  passes.sum(22, [&](int64_t st, int64_t e, double* row) {
    for (int k = 0; k < 22; ++k) row[k] = 0.0;
    for (int64_t i = st; i < e; ++i) {
      double G[3][3], u[3], v[3], x[3], xx[3][3], GX[3][3];
      if (!point_G(i, G)) {
        row[21] += 1.0;
        continue;
      }
      for (int k = 0; k < 3; ++k) {
        u[k] = p.src[3 * i + k] - cs.c[k];
        v[k] = p.dst[3 * i + k] - cs.cp[k];
      }
      matvec3(cs.R, u, x);
      hat(x, xx);
      matmul3(G, xx, GX);
      for (int r = 0; r < 3; ++r) {
        for (int q = 0; q < 3; ++q) {
          row[3 * r + q] += GX[r][q];
          row[9 + 3 * r + q] += G[r][q];
        }
        row[18 + r] -= (G[r][0] * v[0] + G[r][1] * v[1] + G[r][2] * v[2]) / (sr * sr);
      }
    }
  }, sums);
  if (sums[21] > 0) return;  // a singular weight: cov stays inf
  double H[3][3], Hinv[3][3], Gsum[3][3], gs[3];
  for (int r = 0; r < 3; ++r) {
    for (int q = 0; q < 3; ++q) {
      H[r][q] = sums[3 * r + q];
      Gsum[r][q] = sums[9 + 3 * r + q];
    }
    gs[r] = sums[18 + r];
  }
  if (!inverse3(H, Hinv)) return;
  const double inv_n = 1.0 / static_cast<double>(p.n);
  auto rotation = [&](int64_t i, const double* u, const double* v, double Ws[3][3], double Wd[3][3]) {
    double G[3][3], ds[3][3], dd[3][3];
    point_G(i, G);
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) G[r][q] -= Gsum[r][q] * inv_n;  // Gc: the centring
    matmul3(G, cs.R, ds);
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) {
        ds[r][q] = -ds[r][q];
        dd[r][q] = G[r][q] / sr;
        if (npar == 7) {  // the scale: ∂(Σ G y)/∂s · ∂s/∂r
          ds[r][q] += gs[r] * (-s * u[q] / cs.S);
          dd[r][q] += gs[r] * (v[q] / (s * cs.S));
        }
      }
    matmul3(Hinv, ds, Ws);
    matmul3(Hinv, dd, Wd);
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) {
        Ws[r][q] = -Ws[r][q];
        Wd[r][q] = -Wd[r][q];
      }
  };
  double out[49];
  passes.sum(49, [&](int64_t st, int64_t e, double* row) { propagate_range(p, cs, rotation, st, e, row); }, out);
  symmetric_from_upper(out, npar, cov);
}

}  // namespace sim3fit
