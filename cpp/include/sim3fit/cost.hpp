// The Mahalanobis cost (9) of the paper, its exact gradient and the Gauss–Newton Hessian (30),
// in one fused pass over the points.
//
// Model: dst ≈ s·R·src + t, every point α with covariances ε²·V0[r_α] (src) and ε²·V0[r'_α] (dst).
// The pass works in a normalised frame, u = (r − c)/a and u' = (r' − c')/b, computed on the fly
// from the caller's arrays: there the model is u' = σ·R·u + τ with σ = s·a/b and
// τ = (s·R·c + t − c')/b, the covariances become V/a² and V'/b², and J is exactly the number of the
// user's frame (b² cancels between e and W). The centred, unit-RMS frame keeps J, its gradient and
// H well conditioned for ECEF-size data (docs/errata.md: numerical pitfalls).
//
// Parameters are ordered (ω, τ, σ) as in (30); ω is a left perturbation R ← exp([ω]×)R (32).
#pragma once

#include <cmath>
#include <cstdint>

namespace sim3fit {

// The data of one problem, read in place: points (n, 3) row-major; covariances (n, 3, 3) with a
// stride of 9 doubles, or one (3, 3) matrix for every point (stride 0). Only the upper triangle
// of a covariance is read (the checks test symmetry).
struct Problem {
  const double* src;
  const double* dst;
  const double* Vs;
  const double* Vd;
  int64_t n;
  int64_t vs_stride;  // 9 or 0
  int64_t vd_stride;  // 9 or 0
};

// The normalising frame: u = (r − c)·inv_a, u' = (r' − cp)·inv_b.
struct Frame {
  double c[3];
  double cp[3];
  double inv_a;
  double inv_b;
};

// One accumulator row, a flat array so that the rows of chunks add up entry by entry:
// J, J-scale (the size J would have if the residuals were as large as the data), the number of
// points whose weight is singular, the gradient (7) and H (7×7 row-major).
namespace acc {
constexpr int J = 0, JSCALE = 1, NBAD = 2, G = 3, H = 10, SIZE = 59;
}

// A pivot of the unit-trace-scaled M at or below this: W counts as singular for that point.
constexpr double kPivotTol = 1e-14;

// The inverse of a symmetric 3×3 M (upper triangle m00..m22) by cofactors, without branches so
// that the point loops vectorise: M is scaled to unit trace (fs = 1/tr M; no overflow or underflow
// for any size the checks admit), k are the cofactors of the scaled N = fs·M and det its
// determinant, so M⁻¹ = fs·k/det. ok: the Cholesky pivots of N, n00, k22/n00 and det/k22, are
// all above kPivotTol (else M counts as singular).
struct SymCofactors {
  double k00, k01, k02, k11, k12, k22, det, fs;
  bool ok;
};

inline SymCofactors sym3_cofactors(double m00, double m01, double m02, double m11, double m12, double m22) {
  const double tol = kPivotTol;
  const double fs = 1.0 / (m00 + m11 + m22);
  const double n00 = m00 * fs, n01 = m01 * fs, n02 = m02 * fs, n11 = m11 * fs, n12 = m12 * fs, n22 = m22 * fs;
  SymCofactors c;
  c.k00 = n11 * n22 - n12 * n12;
  c.k01 = n02 * n12 - n01 * n22;
  c.k02 = n01 * n12 - n02 * n11;
  c.k11 = n00 * n22 - n02 * n02;
  c.k12 = n01 * n02 - n00 * n12;
  c.k22 = n00 * n11 - n01 * n01;
  c.det = n00 * c.k00 + n01 * c.k01 + n02 * c.k02;
  c.fs = fs;
  c.ok = (n00 > tol) & (c.k22 > tol * n00) & (c.det > tol * c.k22);
  return c;
}

// What the passes over the points share: the state (R, τ, σ) and the frame as plain numbers, and
// the per-point start of each pass (eq. (8), (9)): with u, u' in the frame, q = R u,
// e = u' − σq − τ, P = R V Rᵀ (V/a²), W = (σ²P + V'/b²)⁻¹ as a unit-trace cofactor inverse (W = 0
// and bad = 1 where it is singular). One definition, so that every pass computes J alike.
struct PassState {
  double r00, r01, r02, r10, r11, r12, r20, r21, r22;
  double sigma, s2, t0, t1, t2;
  double cs0, cs1, cs2, cd0, cd1, cd2, inv_a, inv_b, ia2, ib2;
  PassState(const Frame& f, const double R[3][3], const double tau[3], double sigma_)
      : r00(R[0][0]), r01(R[0][1]), r02(R[0][2]), r10(R[1][0]), r11(R[1][1]), r12(R[1][2]), r20(R[2][0]),
        r21(R[2][1]), r22(R[2][2]), sigma(sigma_), s2(sigma_ * sigma_), t0(tau[0]), t1(tau[1]), t2(tau[2]),
        cs0(f.c[0]), cs1(f.c[1]), cs2(f.c[2]), cd0(f.cp[0]), cd1(f.cp[1]), cd2(f.cp[2]), inv_a(f.inv_a),
        inv_b(f.inv_b), ia2(f.inv_a * f.inv_a), ib2(f.inv_b * f.inv_b) {}
};

struct PointTerms {
  double vx, vy, vz, qx, qy, qz, ex, ey, ez;
  double p00, p01, p02, p11, p12, p22;
  double w00, w01, w02, w11, w12, w22;
  double bad;
};

// Point i's terms (x = src + 3i, y = dst + 3i, V, Vp its covariances), branch-free; always
// inlined, so that the point loops that call it stay one vectorisable body.
#if defined(__GNUC__) || defined(__clang__)
#define SIM3FIT_ALWAYS_INLINE inline __attribute__((always_inline))
#else
#define SIM3FIT_ALWAYS_INLINE inline
#endif
SIM3FIT_ALWAYS_INLINE PointTerms point_terms(const PassState& k, const double* x, const double* y, const double* V,
                              const double* Vp) {
  PointTerms t;
  const double ux = (x[0] - k.cs0) * k.inv_a;
  const double uy = (x[1] - k.cs1) * k.inv_a;
  const double uz = (x[2] - k.cs2) * k.inv_a;
  t.vx = (y[0] - k.cd0) * k.inv_b;
  t.vy = (y[1] - k.cd1) * k.inv_b;
  t.vz = (y[2] - k.cd2) * k.inv_b;
  t.qx = k.r00 * ux + k.r01 * uy + k.r02 * uz;
  t.qy = k.r10 * ux + k.r11 * uy + k.r12 * uz;
  t.qz = k.r20 * ux + k.r21 * uy + k.r22 * uz;
  t.ex = t.vx - k.sigma * t.qx - k.t0;
  t.ey = t.vy - k.sigma * t.qy - k.t1;
  t.ez = t.vz - k.sigma * t.qz - k.t2;
  const double c00 = V[0] * k.ia2, c01 = V[1] * k.ia2, c02 = V[2] * k.ia2;
  const double c11 = V[4] * k.ia2, c12 = V[5] * k.ia2, c22 = V[8] * k.ia2;
  const double a00 = k.r00 * c00 + k.r01 * c01 + k.r02 * c02;
  const double a01 = k.r00 * c01 + k.r01 * c11 + k.r02 * c12;
  const double a02 = k.r00 * c02 + k.r01 * c12 + k.r02 * c22;
  const double a10 = k.r10 * c00 + k.r11 * c01 + k.r12 * c02;
  const double a11 = k.r10 * c01 + k.r11 * c11 + k.r12 * c12;
  const double a12 = k.r10 * c02 + k.r11 * c12 + k.r12 * c22;
  const double a20 = k.r20 * c00 + k.r21 * c01 + k.r22 * c02;
  const double a21 = k.r20 * c01 + k.r21 * c11 + k.r22 * c12;
  const double a22 = k.r20 * c02 + k.r21 * c12 + k.r22 * c22;
  t.p00 = a00 * k.r00 + a01 * k.r01 + a02 * k.r02;
  t.p01 = a00 * k.r10 + a01 * k.r11 + a02 * k.r12;
  t.p02 = a00 * k.r20 + a01 * k.r21 + a02 * k.r22;
  t.p11 = a10 * k.r10 + a11 * k.r11 + a12 * k.r12;
  t.p12 = a10 * k.r20 + a11 * k.r21 + a12 * k.r22;
  t.p22 = a20 * k.r20 + a21 * k.r21 + a22 * k.r22;
  const double m00 = k.s2 * t.p00 + Vp[0] * k.ib2;
  const double m01 = k.s2 * t.p01 + Vp[1] * k.ib2;
  const double m02 = k.s2 * t.p02 + Vp[2] * k.ib2;
  const double m11 = k.s2 * t.p11 + Vp[4] * k.ib2;
  const double m12 = k.s2 * t.p12 + Vp[5] * k.ib2;
  const double m22 = k.s2 * t.p22 + Vp[8] * k.ib2;
  const SymCofactors K = sym3_cofactors(m00, m01, m02, m11, m12, m22);
  const double h = K.ok ? K.fs / K.det : 0.0;
  t.bad = K.ok ? 0.0 : 1.0;
  t.w00 = K.k00 * h; t.w01 = K.k01 * h; t.w02 = K.k02 * h;
  t.w11 = K.k11 * h; t.w12 = K.k12 * h; t.w22 = K.k22 * h;
  return t;
}

// One fused pass over points [start, stop): J (9), its exact gradient and the Gauss–Newton H,
// into out[acc::SIZE].
//
// Per point, with q = R u, e = u' − σq − τ, P = R V Rᵀ, W = (σ²P + V')⁻¹ (8), y = W e:
//   J     += ½ eᵀ W e                                 (9)
//   ∇ω J  += σ y × (q + σ P y)                        (19)
//   ∇τ J  += −y                                       (20)
//   ∂J/∂σ += −(q·y) − σ yᵀ P y     (20) plus the term from ∂W/∂σ that (20) omits (erratum 1)
//   H     += Aᵀ W A,  A = ∂e/∂(ω, τ, σ) = [σ[q]×, −I, −q]: (22), (23), (27), (28), and (29)
//            without its spurious factor s (erratum 2)
// Block by block, AᵀWA is ττ: W; τσ: Wq; σσ: qᵀWq; ωτ: σ[q]×W; ωσ: σ q×(Wq); ωω: −σ²[q]×W[q]×.
// Only sums of per-point terms are accumulated; σ and σ² are applied once at the end.
//
// The loop body has no branches, so that it vectorises across points: W is the cofactor inverse
// of M = σ²P + V' scaled to unit trace (no overflow or underflow for any covariance size the
// checks admit), and a point whose scaled M has a Cholesky pivot at or below kPivotTol gets
// W = 0 and is counted in nbad.
inline void accumulate_range(const Problem& p, const Frame& f, const double R[3][3], const double tau[3],
                             double sigma, int64_t start, int64_t stop, double* out) {
  const PassState k(f, R, tau, sigma);
  const double s2 = k.s2;
  const double* src = p.src;
  const double* dst = p.dst;
  const double* Vs = p.Vs;
  const double* Vd = p.Vd;
  const int64_t ss = p.vs_stride, sd = p.vd_stride;
  double J = 0, jscale = 0, nbad = 0;
  double g0 = 0, g1 = 0, g2 = 0, g3 = 0, g4 = 0, g5 = 0, g6 = 0;
  double W00 = 0, W01 = 0, W02 = 0, W11 = 0, W12 = 0, W22 = 0;
  double P0 = 0, P1 = 0, P2 = 0, Q = 0;
  double X00 = 0, X01 = 0, X02 = 0, X10 = 0, X11 = 0, X12 = 0, X20 = 0, X21 = 0, X22 = 0;
  double C0 = 0, C1 = 0, C2 = 0;
  double Y00 = 0, Y01 = 0, Y02 = 0, Y11 = 0, Y12 = 0, Y22 = 0;
#pragma omp simd reduction(+ : J, jscale, nbad, g0, g1, g2, g3, g4, g5, g6, W00, W01, W02, W11, W12, W22, \
                           P0, P1, P2, Q, X00, X01, X02, X10, X11, X12, X20, X21, X22, C0, C1, C2, Y00, \
                           Y01, Y02, Y11, Y12, Y22)
  for (int64_t i = start; i < stop; ++i) {
    const PointTerms t = point_terms(k, src + 3 * i, dst + 3 * i, Vs + i * ss, Vd + i * sd);
    const double vx = t.vx, vy = t.vy, vz = t.vz, qx = t.qx, qy = t.qy, qz = t.qz, ex = t.ex, ey = t.ey, ez = t.ez;
    const double p00 = t.p00, p01 = t.p01, p02 = t.p02, p11 = t.p11, p12 = t.p12, p22 = t.p22;
    const double w00 = t.w00, w01 = t.w01, w02 = t.w02, w11 = t.w11, w12 = t.w12, w22 = t.w22;
    nbad += t.bad;
    const double yx = w00 * ex + w01 * ey + w02 * ez;
    const double yy = w01 * ex + w11 * ey + w12 * ez;
    const double yz = w02 * ex + w12 * ey + w22 * ez;
    J += ex * yx + ey * yy + ez * yz;
    jscale += (vx * vx + vy * vy + vz * vz + s2 * (qx * qx + qy * qy + qz * qz)) * (w00 + w11 + w22);
    const double pyx = p00 * yx + p01 * yy + p02 * yz;
    const double pyy = p01 * yx + p11 * yy + p12 * yz;
    const double pyz = p02 * yx + p12 * yy + p22 * yz;
    const double zx = qx + sigma * pyx, zy = qy + sigma * pyy, zz = qz + sigma * pyz;
    g0 += yy * zz - yz * zy;
    g1 += yz * zx - yx * zz;
    g2 += yx * zy - yy * zx;
    g3 -= yx;
    g4 -= yy;
    g5 -= yz;
    g6 -= qx * yx + qy * yy + qz * yz + sigma * (yx * pyx + yy * pyy + yz * pyz);
    W00 += w00; W01 += w01; W02 += w02; W11 += w11; W12 += w12; W22 += w22;
    const double wq0 = w00 * qx + w01 * qy + w02 * qz;
    const double wq1 = w01 * qx + w11 * qy + w12 * qz;
    const double wq2 = w02 * qx + w12 * qy + w22 * qz;
    P0 += wq0; P1 += wq1; P2 += wq2;
    Q += qx * wq0 + qy * wq1 + qz * wq2;
    // X = [q]× W
    const double x00 = qy * w02 - qz * w01, x01 = qy * w12 - qz * w11, x02 = qy * w22 - qz * w12;
    const double x10 = qz * w00 - qx * w02, x11 = qz * w01 - qx * w12, x12 = qz * w02 - qx * w22;
    const double x20 = qx * w01 - qy * w00, x21 = qx * w11 - qy * w01, x22 = qx * w12 - qy * w02;
    X00 += x00; X01 += x01; X02 += x02; X10 += x10; X11 += x11; X12 += x12; X20 += x20; X21 += x21; X22 += x22;
    C0 += qy * wq2 - qz * wq1; C1 += qz * wq0 - qx * wq2; C2 += qx * wq1 - qy * wq0;
    // Y = X [q]× (H_ωω = −σ² Y)
    Y00 += x01 * qz - x02 * qy;
    Y01 += -x00 * qz + x02 * qx;
    Y02 += x00 * qy - x01 * qx;
    Y11 += -x10 * qz + x12 * qx;
    Y12 += x10 * qy - x11 * qx;
    Y22 += x20 * qy - x21 * qx;
  }
  out[acc::J] = 0.5 * J;
  out[acc::JSCALE] = jscale / 6.0;
  out[acc::NBAD] = nbad;
  double* g = out + acc::G;
  g[0] = sigma * g0; g[1] = sigma * g1; g[2] = sigma * g2;
  g[3] = g3; g[4] = g4; g[5] = g5; g[6] = g6;
  double* H = out + acc::H;
  H[0 * 7 + 0] = -s2 * Y00; H[0 * 7 + 1] = -s2 * Y01; H[0 * 7 + 2] = -s2 * Y02;
  H[1 * 7 + 1] = -s2 * Y11; H[1 * 7 + 2] = -s2 * Y12; H[2 * 7 + 2] = -s2 * Y22;
  H[0 * 7 + 3] = sigma * X00; H[0 * 7 + 4] = sigma * X01; H[0 * 7 + 5] = sigma * X02;
  H[1 * 7 + 3] = sigma * X10; H[1 * 7 + 4] = sigma * X11; H[1 * 7 + 5] = sigma * X12;
  H[2 * 7 + 3] = sigma * X20; H[2 * 7 + 4] = sigma * X21; H[2 * 7 + 5] = sigma * X22;
  H[0 * 7 + 6] = sigma * C0; H[1 * 7 + 6] = sigma * C1; H[2 * 7 + 6] = sigma * C2;
  H[3 * 7 + 3] = W00; H[3 * 7 + 4] = W01; H[3 * 7 + 5] = W02;
  H[4 * 7 + 4] = W11; H[4 * 7 + 5] = W12; H[5 * 7 + 5] = W22;
  H[3 * 7 + 6] = P0; H[4 * 7 + 6] = P1; H[5 * 7 + 6] = P2; H[6 * 7 + 6] = Q;
  for (int r = 0; r < 7; ++r)
    for (int c = 0; c < r; ++c) H[r * 7 + c] = H[c * 7 + r];
}

// J (9), its rounding scale and the singular weights alone over points [start, stop), into
// out[0..3) as acc::J, acc::JSCALE, acc::NBAD: accumulate_range's numbers for those three (the same
// point_terms and sums), for the fits that need only J at their estimate (Methods 1 and 2).
inline void cost_range(const Problem& p, const Frame& f, const double R[3][3], const double tau[3], double sigma,
                       int64_t start, int64_t stop, double* out) {
  const PassState k(f, R, tau, sigma);
  const double s2 = k.s2;
  const int64_t ss = p.vs_stride, sd = p.vd_stride;
  double J = 0, jscale = 0, nbad = 0;
#pragma omp simd reduction(+ : J, jscale, nbad)
  for (int64_t i = start; i < stop; ++i) {
    const PointTerms t = point_terms(k, p.src + 3 * i, p.dst + 3 * i, p.Vs + i * ss, p.Vd + i * sd);
    nbad += t.bad;
    const double yx = t.w00 * t.ex + t.w01 * t.ey + t.w02 * t.ez;
    const double yy = t.w01 * t.ex + t.w11 * t.ey + t.w12 * t.ez;
    const double yz = t.w02 * t.ex + t.w12 * t.ey + t.w22 * t.ez;
    J += t.ex * yx + t.ey * yy + t.ez * yz;
    jscale += (t.vx * t.vx + t.vy * t.vy + t.vz * t.vz + s2 * (t.qx * t.qx + t.qy * t.qy + t.qz * t.qz)) *
              (t.w00 + t.w11 + t.w22);
  }
  out[acc::J] = 0.5 * J;
  out[acc::JSCALE] = jscale / 6.0;
  out[acc::NBAD] = nbad;
}

// The ML estimates of the true points given (R, t, s), in the user's frame: with e = r' − sRr − t
// and W = (s²RVRᵀ + V')⁻¹ (8), r̂ = r + s·V·Rᵀ·W·e and r̂' = r' − V'·W·e, the points (9) eliminates
// (then r̂' = s·R·r̂ + t exactly). Where W is singular the point is left where it is; returns the
// number of such points.
inline int64_t true_points(const Problem& p, const double R[3][3], const double t[3], double s, double* src_true,
                           double* dst_true) {
  int64_t nbad = 0;
  for (int64_t i = 0; i < p.n; ++i) {
    const double* x = p.src + 3 * i;
    const double* y = p.dst + 3 * i;
    const double* V = p.Vs + i * p.vs_stride;
    const double* Vp = p.Vd + i * p.vd_stride;
    double e[3], RV[3][3], M[3][3];
    for (int r = 0; r < 3; ++r) e[r] = y[r] - s * (R[r][0] * x[0] + R[r][1] * x[1] + R[r][2] * x[2]) - t[r];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) RV[r][c] = R[r][0] * V[c] + R[r][1] * V[3 + c] + R[r][2] * V[6 + c];
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c)
        M[r][c] = s * s * (RV[r][0] * R[c][0] + RV[r][1] * R[c][1] + RV[r][2] * R[c][2]) + Vp[3 * r + c];
    const SymCofactors K = sym3_cofactors(M[0][0], M[0][1], M[0][2], M[1][1], M[1][2], M[2][2]);
    double We[3] = {0, 0, 0};
    if (K.ok) {
      const double h = K.fs / K.det;
      We[0] = h * (K.k00 * e[0] + K.k01 * e[1] + K.k02 * e[2]);
      We[1] = h * (K.k01 * e[0] + K.k11 * e[1] + K.k12 * e[2]);
      We[2] = h * (K.k02 * e[0] + K.k12 * e[1] + K.k22 * e[2]);
    } else {
      ++nbad;
    }
    // RᵀWe, then V·RᵀWe (RV is R·V, so (R·V)ᵀ·We = V·Rᵀ·We for symmetric V)
    for (int r = 0; r < 3; ++r) {
      src_true[3 * i + r] = x[r] + s * (RV[0][r] * We[0] + RV[1][r] * We[1] + RV[2][r] * We[2]);
      dst_true[3 * i + r] = y[r] - (Vp[3 * r] * We[0] + Vp[3 * r + 1] * We[1] + Vp[3 * r + 2] * We[2]);
    }
  }
  return nbad;
}

}  // namespace sim3fit
