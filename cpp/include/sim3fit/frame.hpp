// What Methods 1 and 3 share before fitting: the checks, the normalising frame (centroids and RMS
// sizes), the geometry tests and Method 1's rotation (§6), in three passes over the points.
#pragma once

#include <cmath>
#include <cstdint>

#include "checks.hpp"
#include "cost.hpp"
#include "linalg.hpp"
#include "parallel.hpp"

namespace sim3fit {

// Perpendicular RMS spread below this fraction of the largest one: the points lie on a line.
constexpr double kCollinearTol = 1e-9;
// λ1/λ2 of a scatter above this: its spreads are surely not collinear (spread ratio > 2e-4, far
// above kCollinearTol), and the pass along the axes is not needed.
constexpr double kResolvedSpread = 4e-8;

// Diagnostics of one fit: what was wrong (code, index, defect, ratio), how the LM went, and the
// flags behind the geometry warnings.
struct FitInfo {
  int code = kOk;          // ProblemCode
  int64_t index = -1;      // the offending point of a problem code
  int defect = 0;          // DefectKind of a covariance defect
  double ratio = 0.0;      // spread ratio of a collinear set, or the magnitude out of range
  int iterations = 0;
  int status = 0;          // LmStatus
  double nbad = 0.0;       // points with a singular weight at the final state
  bool reflection = false; // a reflection fits far better than any rotation
  double collinearity = 1.0;  // whitened spread across / along the best line
  bool singular_h = false;
};

// Whitened spread across / along the best line below this: a fit warns of near-collinearity
// (the rotation about that line is poorly determined); below kCollinearTol it refuses.
constexpr double kNearCollinearRatio = 1e-3;

// Nothing to report on the problem: fitted (no problem code) and no geometry warning (no
// reflection, collinearity at or above kNearCollinearRatio). `centred`: false for a rotation-only
// fit, whose collinearity is not about the centred configuration.
inline bool quiet(const FitInfo& i, bool centred = true) {
  return i.code == kOk && !i.reflection && (!centred || i.collinearity >= kNearCollinearRatio);
}

// The frame and Method 1's start, in the user's units: c, c' (centroids), a, b (RMS distances
// from them), R1, and the scatters Ssrc = Σ(r − c)(r − c)ᵀ, Sdst, K = Σ(r' − c')(r − c)ᵀ.
struct Prepared {
  double c[3], cp[3], a, b;
  double R1[3][3];
  double Ssrc[3][3], Sdst[3][3], K[3][3];
};

namespace frame_detail {

inline void point_problem(const Problem& p, int64_t i, FitInfo& info) {
  info.index = i;
  for (int k = 0; k < 3; ++k) {
    const double x = p.src[3 * i + k], y = p.dst[3 * i + k];
    if (!std::isfinite(x)) { info.code = kSrcNonfinite; return; }
    if (!std::isfinite(y)) { info.code = kDstNonfinite; return; }
    if (std::abs(x) > kRangeMax || std::abs(y) > kRangeMax) {
      info.code = std::abs(x) > kRangeMax ? kSrcRange : kDstRange;
      info.ratio = std::max(std::abs(x), std::abs(y));
      return;
    }
  }
}

// Scatter of src and dst about c, c' (6 + 6, upper triangles 00 01 02 11 12 22) and K (9).
inline void scatter_range(const Problem& p, const double* c, const double* cp, int64_t start, int64_t stop,
                          double* out) {
  double a00 = 0, a01 = 0, a02 = 0, a11 = 0, a12 = 0, a22 = 0;
  double b00 = 0, b01 = 0, b02 = 0, b11 = 0, b12 = 0, b22 = 0;
  double k00 = 0, k01 = 0, k02 = 0, k10 = 0, k11 = 0, k12 = 0, k20 = 0, k21 = 0, k22 = 0;
  const double c0 = c[0], c1 = c[1], c2 = c[2], d0 = cp[0], d1 = cp[1], d2 = cp[2];
#pragma omp simd reduction(+ : a00, a01, a02, a11, a12, a22, b00, b01, b02, b11, b12, b22, k00, k01, k02, k10, \
                           k11, k12, k20, k21, k22)
  for (int64_t i = start; i < stop; ++i) {
    const double u0 = p.src[3 * i] - c0, u1 = p.src[3 * i + 1] - c1, u2 = p.src[3 * i + 2] - c2;
    const double v0 = p.dst[3 * i] - d0, v1 = p.dst[3 * i + 1] - d1, v2 = p.dst[3 * i + 2] - d2;
    a00 += u0 * u0; a01 += u0 * u1; a02 += u0 * u2; a11 += u1 * u1; a12 += u1 * u2; a22 += u2 * u2;
    b00 += v0 * v0; b01 += v0 * v1; b02 += v0 * v2; b11 += v1 * v1; b12 += v1 * v2; b22 += v2 * v2;
    k00 += v0 * u0; k01 += v0 * u1; k02 += v0 * u2;
    k10 += v1 * u0; k11 += v1 * u1; k12 += v1 * u2;
    k20 += v2 * u0; k21 += v2 * u1; k22 += v2 * u2;
  }
  const double v[21] = {a00, a01, a02, a11, a12, a22, b00, b01, b02, b11, b12, b22,
                        k00, k01, k02, k10, k11, k12, k20, k21, k22};
  for (int k = 0; k < 21; ++k) out[k] = v[k];
}

// Σ((r − c)·Es_k)² and Σ((r' − c')·Ed_k)² for the principal axes k: spreads measured along the
// eigenvectors of the scatter in a pass of their own, so that a spread far below sqrt(eps) of
// the largest is still resolved (as by a QR of the centred points).
inline void along_range(const Problem& p, const double* c, const double* cp, const double Es[3][3],
                        const double Ed[3][3], int64_t start, int64_t stop, double* out) {
  double s0 = 0, s1 = 0, s2 = 0, t0 = 0, t1 = 0, t2 = 0;
#pragma omp simd reduction(+ : s0, s1, s2, t0, t1, t2)
  for (int64_t i = start; i < stop; ++i) {
    const double u0 = p.src[3 * i] - c[0], u1 = p.src[3 * i + 1] - c[1], u2 = p.src[3 * i + 2] - c[2];
    const double v0 = p.dst[3 * i] - cp[0], v1 = p.dst[3 * i + 1] - cp[1], v2 = p.dst[3 * i + 2] - cp[2];
    const double p0 = u0 * Es[0][0] + u1 * Es[1][0] + u2 * Es[2][0];
    const double p1 = u0 * Es[0][1] + u1 * Es[1][1] + u2 * Es[2][1];
    const double p2 = u0 * Es[0][2] + u1 * Es[1][2] + u2 * Es[2][2];
    const double q0 = v0 * Ed[0][0] + v1 * Ed[1][0] + v2 * Ed[2][0];
    const double q1 = v0 * Ed[0][1] + v1 * Ed[1][1] + v2 * Ed[2][1];
    const double q2 = v0 * Ed[0][2] + v1 * Ed[1][2] + v2 * Ed[2][2];
    s0 += p0 * p0; s1 += p1 * p1; s2 += p2 * p2;
    t0 += q0 * q0; t1 += q1 * q1; t2 += q2 * q2;
  }
  out[0] = s0; out[1] = s1; out[2] = s2; out[3] = t0; out[4] = t1; out[5] = t2;
}

inline void sym3(const double* v, double out[3][3]) {
  out[0][0] = v[0]; out[0][1] = v[1]; out[0][2] = v[2];
  out[1][1] = v[3]; out[1][2] = v[4]; out[2][2] = v[5];
  out[1][0] = v[1]; out[2][0] = v[2]; out[2][1] = v[4];
}

}  // namespace frame_detail

// Checks, frame, geometry and Method 1's rotation. False (with info.code set) on a problem.
// centred = false (rotation only, dst ≈ R·src): the frame is about the origin (c = c' = 0), the
// geometry tests are of the points as they are (all at the origin; on a line through it), and
// R1 is the SVD rotation of the uncentred cross moment.
// rotation_axis k >= 0 (R turns about e_k only): a line of points determines the rotation unless it
// is parallel to e_k, so the collinearity test and warning measure the spread across e_k instead.
inline bool prepare(const Problem& p, Passes& passes, FitInfo& info, Prepared& pr, bool centred = true,
                    int rotation_axis = -1) {
  using namespace frame_detail;
  const int64_t n = p.n;
  if (n < 3) {  // a similarity needs 3 points; a ragged batch may hold fewer
    info.code = kTooFewPoints;
    info.index = n;
    return false;
  }
  // --- checks: points first, then src_cov, then dst_cov, each in index order -----------------
  const double* rows = passes.rows(chk::SIZE, [&](int64_t s, int64_t e, double* row) { check_range(p, s, e, row); });
  const int64_t nch = passes.chunks();
  for (int which = 0; which < 3; ++which) {
    for (int64_t k = 0; k < nch; ++k) {
      const double bad = rows[k * chk::SIZE + which];
      if (bad >= 0) {
        const int64_t i = static_cast<int64_t>(bad);
        if (which == 0) {
          point_problem(p, i, info);
        } else {
          info.code = which == 1 ? kSrcCovDefect : kDstCovDefect;
          info.index = i;
          info.defect = covariance_defect((which == 1 ? p.Vs : p.Vd) + 9 * i);
        }
        return false;
      }
    }
    if (which == 0 && p.vs_stride == 0 && covariance_defect(p.Vs) != kDefectNone) {
      info.code = kSrcCovDefect;
      info.defect = covariance_defect(p.Vs);
      return false;
    }
    if (which == 1 && p.vd_stride == 0 && covariance_defect(p.Vd) != kDefectNone) {
      info.code = kDstCovDefect;
      info.defect = covariance_defect(p.Vd);
      return false;
    }
  }
  double sums[chk::SIZE];
  for (int j = 0; j < chk::SIZE; ++j) sums[j] = 0.0;
  for (int64_t k = 0; k < nch; ++k)
    for (int j = chk::SUM_SRC; j < chk::SIZE; ++j) sums[j] += rows[k * chk::SIZE + j];
  double Vm[3][3], Vdm[3][3];
  for (int r = 0; r < 3; ++r) {
    pr.c[r] = centred ? p.src[r] + sums[chk::SUM_SRC + r] / n : 0.0;
    pr.cp[r] = centred ? p.dst[r] + sums[chk::SUM_DST + r] / n : 0.0;
    for (int q = 0; q < 3; ++q) {
      Vm[r][q] = p.vs_stride ? sums[chk::SUM_VS + 3 * r + q] / n : p.Vs[3 * r + q];
      Vdm[r][q] = p.vd_stride ? sums[chk::SUM_VD + 3 * r + q] / n : p.Vd[3 * r + q];
    }
  }
  // --- frame: RMS sizes and principal spreads --------------------------------------------------
  double sc[21];
  passes.sum(21, [&](int64_t s, int64_t e, double* row) { scatter_range(p, pr.c, pr.cp, s, e, row); }, sc);
  sym3(sc, pr.Ssrc);
  sym3(sc + 6, pr.Sdst);
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) pr.K[r][q] = sc[12 + 3 * r + q];
  const double a = std::sqrt((pr.Ssrc[0][0] + pr.Ssrc[1][1] + pr.Ssrc[2][2]) / n);
  const double b = std::sqrt((pr.Sdst[0][0] + pr.Sdst[1][1] + pr.Sdst[2][2]) / n);
  // Principal spreads, for the collinearity test (spreads far below sqrt(eps) of the largest are
  // resolved by measuring along the eigenvectors, as a QR of the centred points would).
  // The middle eigenvalue is bounded below without computing it: with λ0 ≤ λ1 ≤ λ2 the sum of the
  // principal 2×2 minors m2 = λ0λ1 + λ0λ2 + λ1λ2 ≤ 3λ1λ2 and tr ≥ λ2, so λ1/λ2 ≥ m2/(3 tr²).
  auto resolved = [](const double S[3][3]) {
    const double tr = S[0][0] + S[1][1] + S[2][2];
    const double m2 = S[0][0] * S[1][1] - S[0][1] * S[0][1] + S[0][0] * S[2][2] - S[0][2] * S[0][2] +
                      S[1][1] * S[2][2] - S[1][2] * S[1][2];
    return m2 > 3.0 * kResolvedSpread * tr * tr;  // far above m2's rounding, ~eps·tr²
  };
  // Far from collinear (the usual case) the spreads are not needed; otherwise they are measured
  // along the eigenvectors of the scatter in a pass of their own.
  const bool test_collinear = !(resolved(pr.Ssrc) && resolved(pr.Sdst));
  double al[6] = {0, 0, 0, 0, 0, 0};
  if (test_collinear) {
    double ws[3], wd[3], Es[3][3], Ed[3][3];
    eigh3(pr.Ssrc, ws, Es);
    eigh3(pr.Sdst, wd, Ed);
    passes.sum(6, [&](int64_t s, int64_t e, double* row) { along_range(p, pr.c, pr.cp, Es, Ed, s, e, row); }, al);
  }
  for (int which = 0; which < 2; ++which) {  // ascending: axes descending
    const double rms = which == 0 ? a : b;
    const double* cc = which == 0 ? pr.c : pr.cp;
    const double axis0 = std::sqrt(al[3 * which + 2] / n), axis1 = std::sqrt(al[3 * which + 1] / n);
    const double mag = std::max({std::abs(cc[0]), std::abs(cc[1]), std::abs(cc[2])});
    // coincident up to the rounding of the coordinates themselves
    if (rms == 0.0 || rms <= 1e-12 * mag) {
      info.code = which == 0 ? kSrcCoincident : kDstCoincident;
      return false;
    }
    if (rotation_axis >= 0) {  // only a line along the axis leaves the rotation undetermined
      const double(&S)[3][3] = which == 0 ? pr.Ssrc : pr.Sdst;
      const double across = S[0][0] + S[1][1] + S[2][2] - S[rotation_axis][rotation_axis];
      if (!(across > kCollinearTol * kCollinearTol * (S[0][0] + S[1][1] + S[2][2]))) {
        info.ratio = std::sqrt(std::max(across, 0.0) / (S[0][0] + S[1][1] + S[2][2]));
        info.code = which == 0 ? kSrcCollinear : kDstCollinear;
        return false;
      }
    } else if (test_collinear && axis1 <= kCollinearTol * axis0) {
      info.ratio = axis1 / axis0;
      info.code = which == 0 ? kSrcCollinear : kDstCollinear;
      return false;
    }
  }
  pr.a = a;
  pr.b = b;
  // --- Method 1's rotation (Arun/Horn/Umeyama SVD) in the frame u = (r − c)/a, u' = (r' − c')/b
  double Kn[3][3], U[3][3], Sv[3], Vt[3][3];
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) Kn[r][q] = pr.K[r][q] / (a * b);
  svd3(Kn, U, Sv, Vt);
  if (det3(U) * det3(Vt) < 0) {
    for (int j = 0; j < 3; ++j) U[j][2] = -U[j][2];
    // does a reflection fit far better? (Σ‖u‖² = Σ‖u'‖² = n)
    const double rot = (Sv[0] + Sv[1] - Sv[2]) / n, ref = (Sv[0] + Sv[1] + Sv[2]) / n;
    if (1.0 - ref * ref < 0.5 * (1.0 - rot * rot)) info.reflection = true;
  }
  matmul3(U, Vt, pr.R1);
  if (!centred) return true;  // the collinearity warning is about the centred configuration
  if (rotation_axis >= 0) {  // the spread across the axis against the whole, as the warning's ratio
    const double* S = &pr.Ssrc[0][0];
    const double tr = S[0] + S[4] + S[8];
    info.collinearity = tr > 0 ? std::sqrt(std::max(tr - S[4 * rotation_axis], 0.0) / tr) : 0.0;
    return true;
  }
  // near-collinear on the data whitened by the mean covariance V + RᵀV'R/s²
  const double ss = b / a;
  double T1[3][3], T2[3][3];
  matmul3(pr.R1, Vdm, T1, true, false);
  matmul3(T1, pr.R1, T2);
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < 3; ++q) Vm[r][q] += T2[r][q] / (ss * ss);
  for (int r = 0; r < 3; ++r)
    for (int q = 0; q < r; ++q) Vm[r][q] = Vm[q][r] = 0.5 * (Vm[r][q] + Vm[q][r]);
  // the spreads of the data whitened by Vm: the eigenvalues of L⁻¹·Ssrc·L⁻ᵀ with Vm = L·Lᵀ (the
  // same as those of Vm^(-1/2)·Ssrc·Vm^(-1/2)); the raw scatter when Vm is (nearly) singular
  double Sw[3][3];
  mat3_copy(pr.Ssrc, Sw);
  double L[3][3] = {}, Li[3][3] = {};
  const double trace = Vm[0][0] + Vm[1][1] + Vm[2][2];
  bool whiten = trace > 0.0;
  for (int i = 0; i < 3 && whiten; ++i)
    for (int j = 0; j <= i; ++j) {
      double a = Vm[i][j];
      for (int k = 0; k < j; ++k) a -= L[i][k] * L[j][k];
      if (i == j) {
        if (!(a > 1e-12 * trace)) {  // pivot of a nearly singular Vm
          whiten = false;
          break;
        }
        L[i][i] = std::sqrt(a);
      } else {
        L[i][j] = a / L[j][j];
      }
    }
  if (whiten) {
    for (int i = 0; i < 3; ++i) {  // L⁻¹, lower triangular
      Li[i][i] = 1.0 / L[i][i];
      for (int j = 0; j < i; ++j) {
        double a = 0.0;
        for (int k = j; k < i; ++k) a -= L[i][k] * Li[k][j];
        Li[i][j] = a * Li[i][i];
      }
    }
    double T[3][3];
    matmul3(Li, pr.Ssrc, T);
    matmul3(T, Li, Sw, false, true);
  }
  double ew[3];
  eigvalsh3(Sw, ew);
  if (!(ew[1] > 1e-4 * ew[2])) {  // a warning will quote the ratio: resolve it precisely
    double Ew[3][3];
    eigh3(Sw, ew, Ew);
  }
  info.collinearity = ew[2] > 0 ? std::sqrt(std::max(ew[1], 0.0) / ew[2]) : 0.0;
  return true;
}

// ∂(ω, t, s)/∂(ω, τ, σ) of the frames u = (r − c)/a, u' = (r' − c')/b (7×7, leading npar block):
// from t = b·τ − s·R·c + c' and s = σ·b/a, with R ← exp([ω]×)R:
// δt = b·δτ + s·[Rc]×·δω − (b/a)·Rc·δσ, δs = (b/a)·δσ.
inline void frame_jacobian(const double R[3][3], double s, const double* c, double a, double b, int npar,
                           double* Jm) {
  for (int k = 0; k < 49; ++k) Jm[k] = 0.0;
  for (int i = 0; i < 3; ++i) Jm[7 * i + i] = 1.0;
  double Rc[3];
  matvec3(R, c, Rc);
  if (npar >= 6) {
    Jm[7 * 3 + 1] = -s * Rc[2]; Jm[7 * 3 + 2] = s * Rc[1];
    Jm[7 * 4 + 0] = s * Rc[2];  Jm[7 * 4 + 2] = -s * Rc[0];
    Jm[7 * 5 + 0] = -s * Rc[1]; Jm[7 * 5 + 1] = s * Rc[0];
    for (int i = 0; i < 3; ++i) Jm[7 * (3 + i) + 3 + i] = b;
  }
  if (npar == 7) {
    for (int i = 0; i < 3; ++i) Jm[7 * (3 + i) + 6] = -(b / a) * Rc[i];
    Jm[7 * 6 + 6] = b / a;
  }
}

// cov = Jm·Hinv·Jmᵀ, symmetrised, for the leading N×N blocks (stride 7).
template <int N>
inline void congruence_n(const double* Jm, const double* Hinv, double* cov) {
  double T[49];
#pragma GCC unroll 8
  for (int i = 0; i < N; ++i)
#pragma GCC unroll 8
    for (int l = 0; l < N; ++l) {
      double a = 0.0;
#pragma GCC unroll 8
      for (int k = 0; k < N; ++k) a += Jm[7 * i + k] * Hinv[7 * k + l];
      T[7 * i + l] = a;
    }
#pragma GCC unroll 8
  for (int i = 0; i < N; ++i)
#pragma GCC unroll 8
    for (int j = 0; j < N; ++j) {
      double a = 0.0;
#pragma GCC unroll 8
      for (int l = 0; l < N; ++l) a += T[7 * i + l] * Jm[7 * j + l];
      cov[7 * i + j] = a;
    }
#pragma GCC unroll 8
  for (int i = 0; i < N; ++i)
#pragma GCC unroll 8
    for (int j = 0; j < i; ++j) cov[7 * i + j] = cov[7 * j + i] = 0.5 * (cov[7 * i + j] + cov[7 * j + i]);
}

// cov = Jm·H⁻¹·Jmᵀ (leading npar blocks, stride 7); false if H is numerically singular. With a
// rotation axis k (0, 1, 2) only ω_k of ω is free: H⁻¹ is that of (ω_k, τ, σ)[:npar − 2], with
// zero rows and columns for the fixed ω components.
inline bool transformed_inverse(const double* H, const double* Jm, int npar, double* cov, int rotation_axis = -1) {
  double Hinv[49];
  if (rotation_axis < 0) {
    if (!inverse_jacobi(H, npar, Hinv)) return false;
  } else {
    int idx[7] = {rotation_axis, 3, 4, 5, 6, 0, 0};
    const int nf = npar - 2;
    double Hf[49] = {}, Hfi[49];
    for (int i = 0; i < nf; ++i)
      for (int j = 0; j < nf; ++j) Hf[7 * i + j] = H[7 * idx[i] + idx[j]];
    if (!inverse_jacobi(Hf, nf, Hfi)) return false;
    for (int k = 0; k < 49; ++k) Hinv[k] = 0.0;
    for (int i = 0; i < nf; ++i)
      for (int j = 0; j < nf; ++j) Hinv[7 * idx[i] + idx[j]] = Hfi[7 * i + j];
  }
  if (npar == 7)
    congruence_n<7>(Jm, Hinv, cov);
  else
    congruence_n<6>(Jm, Hinv, cov);
  return true;
}

}  // namespace sim3fit
