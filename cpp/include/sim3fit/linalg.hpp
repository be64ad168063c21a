// Small dense linear algebra for the estimator: 3×3 products, symmetric 3×3 eigen-decomposition,
// 3×3 SVD, Cholesky solves and inverses of n×n (n ≤ 7) symmetric positive-definite matrices.
// Row-major plain arrays throughout; no allocation. Accurate to a few eps of the matrices' norms.
#pragma once

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <algorithm>
#include <utility>

namespace sim3fit {

using Vec3 = double[3];
using Mat3 = double[3][3];

constexpr double kEps = 2.220446049250313e-16;

inline void mat3_copy(const Mat3 a, Mat3 out) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out[r][c] = a[r][c];
}

inline void mat3_identity(Mat3 out) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out[r][c] = r == c ? 1.0 : 0.0;
}

// out = op(A)·op(B), op the transpose where asked; out may not alias A or B.
inline void matmul3(const Mat3 A, const Mat3 B, Mat3 out, bool ta = false, bool tb = false) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) {
      double acc = 0.0;
      for (int k = 0; k < 3; ++k) acc += (ta ? A[k][r] : A[r][k]) * (tb ? B[c][k] : B[k][c]);
      out[r][c] = acc;
    }
}

inline void matvec3(const Mat3 A, const Vec3 x, Vec3 out) {
  for (int r = 0; r < 3; ++r) out[r] = A[r][0] * x[0] + A[r][1] * x[1] + A[r][2] * x[2];
}

inline double det3(const Mat3 A) {
  return A[0][0] * (A[1][1] * A[2][2] - A[1][2] * A[2][1]) -
         A[0][1] * (A[1][0] * A[2][2] - A[1][2] * A[2][0]) +
         A[0][2] * (A[1][0] * A[2][1] - A[1][1] * A[2][0]);
}

// A⁻¹ by cofactors; false if A is singular (det == 0 or not finite).
inline bool inverse3(const Mat3 A, Mat3 out) {
  const double d = det3(A);
  if (!(d != 0.0) || !std::isfinite(d)) return false;
  const double id = 1.0 / d;
  out[0][0] = (A[1][1] * A[2][2] - A[1][2] * A[2][1]) * id;
  out[0][1] = (A[0][2] * A[2][1] - A[0][1] * A[2][2]) * id;
  out[0][2] = (A[0][1] * A[1][2] - A[0][2] * A[1][1]) * id;
  out[1][0] = (A[1][2] * A[2][0] - A[1][0] * A[2][2]) * id;
  out[1][1] = (A[0][0] * A[2][2] - A[0][2] * A[2][0]) * id;
  out[1][2] = (A[0][2] * A[1][0] - A[0][0] * A[1][2]) * id;
  out[2][0] = (A[1][0] * A[2][1] - A[1][1] * A[2][0]) * id;
  out[2][1] = (A[0][1] * A[2][0] - A[0][0] * A[2][1]) * id;
  out[2][2] = (A[0][0] * A[1][1] - A[0][1] * A[1][0]) * id;
  return true;
}

// [w]×, the cross-product matrix: [w]× x = w × x.
inline void hat(const Vec3 w, Mat3 out) {
  out[0][0] = 0.0;   out[0][1] = -w[2]; out[0][2] = w[1];
  out[1][0] = w[2];  out[1][1] = 0.0;   out[1][2] = -w[0];
  out[2][0] = -w[1]; out[2][1] = w[0];  out[2][2] = 0.0;
}

// The indices that sort (a0, a1, a2) ascending, ties in index order (a stable argsort).
inline void argsort3(double a0, double a1, double a2, int o[3]) {
  const double v[3] = {a0, a1, a2};
  o[0] = 0; o[1] = 1; o[2] = 2;
  if (v[o[1]] < v[o[0]]) std::swap(o[0], o[1]);
  if (v[o[2]] < v[o[1]]) {
    std::swap(o[1], o[2]);
    if (v[o[1]] < v[o[0]]) std::swap(o[0], o[1]);
  }
}

// Eigen-decomposition of a symmetric 3×3 S by cyclic Jacobi rotations: w ascending, E with the
// eigenvectors in its columns. Cheaper than LAPACK for one small matrix, accurate to a few eps.
inline void eigh3(const Mat3 S, Vec3 w, Mat3 Eo) {
  double A[3][3], E[3][3];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) A[i][j] = 0.5 * (S[i][j] + S[j][i]);
  mat3_identity(E);
  for (int sweep = 0; sweep < 50; ++sweep) {
    const double off = A[0][1] * A[0][1] + A[0][2] * A[0][2] + A[1][2] * A[1][2];
    const double diag = A[0][0] * A[0][0] + A[1][1] * A[1][1] + A[2][2] * A[2][2];
    if (off <= 1e-36 * diag || off == 0.0) break;
    for (int p = 0; p < 2; ++p)
      for (int q = p + 1; q < 3; ++q) {
        const double apq = A[p][q];
        if (apq == 0.0) continue;
        const double theta = (A[q][q] - A[p][p]) / (2.0 * apq);
        const double tt = (theta >= 0 ? 1.0 : -1.0) / (std::abs(theta) + std::sqrt(theta * theta + 1.0));
        const double cs = 1.0 / std::sqrt(tt * tt + 1.0), sn = tt * cs;
        for (int k = 0; k < 3; ++k) {
          const double akp = A[k][p], akq = A[k][q];
          A[k][p] = cs * akp - sn * akq;
          A[k][q] = sn * akp + cs * akq;
        }
        for (int k = 0; k < 3; ++k) {
          const double apk = A[p][k], aqk = A[q][k];
          A[p][k] = cs * apk - sn * aqk;
          A[q][k] = sn * apk + cs * aqk;
        }
        for (int k = 0; k < 3; ++k) {
          const double ekp = E[k][p], ekq = E[k][q];
          E[k][p] = cs * ekp - sn * ekq;
          E[k][q] = sn * ekp + cs * ekq;
        }
      }
  }
  int o[3];
  argsort3(A[0][0], A[1][1], A[2][2], o);
  for (int j = 0; j < 3; ++j) {
    w[j] = A[o[j]][o[j]];
    for (int k = 0; k < 3; ++k) Eo[k][j] = E[k][o[j]];
  }
}

// Eigenvalues of a symmetric 3×3 S, ascending, in closed form (the trigonometric solution of
// the characteristic cubic). Each is accurate to ~1e-13 of the largest (measured: at most 8.5e-14
// over 8000 random spectra; clustered eigenvalues make the arccos lose digits) — not relative to
// itself. That is what the cheap tests of the frame need (thresholds of 1e-8 and 1e-4 of the
// largest); eigh3 resolves small eigenvalues to a few eps.
inline void eigvalsh3(const Mat3 S, Vec3 w) {
  const double p1 = S[0][1] * S[0][1] + S[0][2] * S[0][2] + S[1][2] * S[1][2];
  const double q = (S[0][0] + S[1][1] + S[2][2]) / 3.0;
  const double d0 = S[0][0] - q, d1 = S[1][1] - q, d2 = S[2][2] - q;
  const double p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1;
  if (!(p2 > 0.0)) {  // a multiple of the identity
    w[0] = w[1] = w[2] = q;
    return;
  }
  const double p = std::sqrt(p2 / 6.0), ip = 1.0 / p;
  const double b00 = d0 * ip, b11 = d1 * ip, b22 = d2 * ip;
  const double b01 = S[0][1] * ip, b02 = S[0][2] * ip, b12 = S[1][2] * ip;
  const double r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02));
  const double phi = std::acos(std::min(1.0, std::max(-1.0, r))) / 3.0;
  const double hi = q + 2.0 * p * std::cos(phi);
  const double lo = q + 2.0 * p * std::cos(phi + 2.0943951023931953);  // + 2π/3
  w[0] = lo;
  w[1] = 3.0 * q - hi - lo;
  w[2] = hi;
}

// A = U·diag(sv)·Vᵀ for a 3×3 A, sv descending, U and V orthogonal (Vt holds Vᵀ).
// One-sided Jacobi (Hestenes): rotations V make the columns of B = A·V orthogonal; sv_k = ‖B_k‖,
// U_k = B_k / sv_k. The last column of U is ±U₀ × U₁ (the sign of B₂), so U stays orthogonal to
// rounding when sv₂ = 0; a rank below 2 gets an arbitrary orthonormal completion.
inline void svd3(const Mat3 A, Mat3 U, Vec3 sv, Mat3 Vt) {
  double B[3][3], V[3][3];
  mat3_copy(A, B);
  mat3_identity(V);
  static const int pairs[3][2] = {{0, 1}, {0, 2}, {1, 2}};
  for (int sweep = 0; sweep < 60; ++sweep) {
    bool rotated = false;
    for (const auto& pq : pairs) {
      const int p = pq[0], q = pq[1];
      const double alpha = B[0][p] * B[0][p] + B[1][p] * B[1][p] + B[2][p] * B[2][p];
      const double beta = B[0][q] * B[0][q] + B[1][q] * B[1][q] + B[2][q] * B[2][q];
      const double gamma = B[0][p] * B[0][q] + B[1][p] * B[1][q] + B[2][p] * B[2][q];
      if (gamma == 0.0 || std::abs(gamma) <= kEps * std::sqrt(alpha) * std::sqrt(beta)) continue;
      rotated = true;
      const double zeta = (beta - alpha) / (2.0 * gamma);
      const double t = (zeta >= 0.0 ? 1.0 : -1.0) / (std::abs(zeta) + std::sqrt(1.0 + zeta * zeta));
      const double cs = 1.0 / std::sqrt(1.0 + t * t), sn = cs * t;
      for (int k = 0; k < 3; ++k) {
        const double bp = B[k][p], bq = B[k][q];
        B[k][p] = cs * bp - sn * bq;
        B[k][q] = sn * bp + cs * bq;
        const double vp = V[k][p], vq = V[k][q];
        V[k][p] = cs * vp - sn * vq;
        V[k][q] = sn * vp + cs * vq;
      }
    }
    if (!rotated) break;
  }
  double nrm[3];
  for (int k = 0; k < 3; ++k) nrm[k] = std::sqrt(B[0][k] * B[0][k] + B[1][k] * B[1][k] + B[2][k] * B[2][k]);
  int o[3];
  argsort3(-nrm[0], -nrm[1], -nrm[2], o);  // descending
  for (int j = 0; j < 3; ++j) {
    sv[j] = nrm[o[j]];
    for (int k = 0; k < 3; ++k) Vt[j][k] = V[k][o[j]];
  }
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) U[r][c] = 0.0;
  if (sv[0] > 0.0) {
    for (int k = 0; k < 3; ++k) U[k][0] = B[k][o[0]] / sv[0];
  } else {
    U[0][0] = 1.0;
  }
  if (sv[1] > 1e-300 * std::max(sv[0], 1e-300) && sv[1] > 0.0) {
    for (int k = 0; k < 3; ++k) U[k][1] = B[k][o[1]] / sv[1];
  } else {
    // a unit vector orthogonal to U₀: its cross product with the axis it is least aligned with
    int m = 0;
    for (int k = 1; k < 3; ++k)
      if (std::abs(U[k][0]) < std::abs(U[m][0])) m = k;
    double e[3] = {0.0, 0.0, 0.0};
    e[m] = 1.0;
    const double x0 = U[1][0] * e[2] - U[2][0] * e[1];
    const double x1 = U[2][0] * e[0] - U[0][0] * e[2];
    const double x2 = U[0][0] * e[1] - U[1][0] * e[0];
    const double xn = std::sqrt(x0 * x0 + x1 * x1 + x2 * x2);
    U[0][1] = x0 / xn; U[1][1] = x1 / xn; U[2][1] = x2 / xn;
  }
  const double c0 = U[1][0] * U[2][1] - U[2][0] * U[1][1];
  const double c1 = U[2][0] * U[0][1] - U[0][0] * U[2][1];
  const double c2 = U[0][0] * U[1][1] - U[1][0] * U[0][1];
  const double sign = c0 * B[0][o[2]] + c1 * B[1][o[2]] + c2 * B[2][o[2]] >= 0.0 ? 1.0 : -1.0;
  U[0][2] = sign * c0; U[1][2] = sign * c1; U[2][2] = sign * c2;
}

// Solve A x = b for the leading n×n block of a symmetric positive-definite A (row stride ld);
// false if A is not positive definite. L (n×n, stride ld) is workspace. N > 0 fixes n at compile
// time (the LM's 7, 6 and 3 parameters), so that the loops unroll; N = 0 takes n at run time.
template <int N>
inline bool cholesky_solve_n(const double* A, const double* b, int n_rt, int ld, double* x, double* L) {
  const int n = N > 0 ? N : n_rt;
  double inv_diag[8];  // 1/L_jj: one division per pivot instead of one per entry
#pragma GCC unroll 8
  for (int i = 0; i < n; ++i) {
#pragma GCC unroll 8
    for (int j = 0; j <= i; ++j) {
      double acc = A[i * ld + j];
#pragma GCC unroll 8
      for (int k = 0; k < j; ++k) acc -= L[i * ld + k] * L[j * ld + k];
      if (i == j) {
        if (!(acc > 1e-300)) return false;
        L[i * ld + i] = std::sqrt(acc);
        inv_diag[i] = 1.0 / L[i * ld + i];
      } else {
        L[i * ld + j] = acc * inv_diag[j];
      }
    }
  }
#pragma GCC unroll 8
  for (int i = 0; i < n; ++i) {  // L y = b, y kept in x
    double acc = b[i];
#pragma GCC unroll 8
    for (int k = 0; k < i; ++k) acc -= L[i * ld + k] * x[k];
    x[i] = acc * inv_diag[i];
  }
#pragma GCC unroll 8
  for (int i = n - 1; i >= 0; --i) {  // Lᵀ x = y, in place
    double acc = x[i];
#pragma GCC unroll 8
    for (int k = i + 1; k < n; ++k) acc -= L[k * ld + i] * x[k];
    x[i] = acc * inv_diag[i];
  }
  return true;
}

// Solve for the leading n×n block; n = 7, 6, 3 get the unrolled code (the LM's cases).
inline bool cholesky_solve(const double* A, const double* b, int n, int ld, double* x, double* L) {
  if (ld == 7) {
    switch (n) {
      case 7: return cholesky_solve_n<7>(A, b, 7, 7, x, L);
      case 6: return cholesky_solve_n<6>(A, b, 6, 7, x, L);
      case 3: return cholesky_solve_n<3>(A, b, 3, 7, x, L);
      default: break;
    }
  }
  return cholesky_solve_n<0>(A, b, n, ld, x, L);
}

// Pivot of the unit-diagonal (Jacobi-scaled) Cholesky factor below which H counts as singular.
constexpr double kJacobiSingular = 1e-13;

// out = H⁻¹ for the leading n×n block (n ≤ 7, stride 7) of a symmetric H, through the Cholesky
// factor of the Jacobi-scaled (unit-diagonal) H; false when it is numerically singular. N > 0
// fixes n at compile time (the loops unroll: at N = 10 points this inverse was a fifth of a fit).
template <int N>
inline bool inverse_jacobi_n(const double* H, int n_rt, double* out) {
  const int n = N > 0 ? N : n_rt;
  double d[7], L[7][7] = {}, Li[7][7] = {};
#pragma GCC unroll 8
  for (int i = 0; i < n; ++i) {
    if (!(H[i * 7 + i] > 0.0)) return false;
    d[i] = std::sqrt(H[i * 7 + i]);
  }
#pragma GCC unroll 8
  for (int i = 0; i < n; ++i)
#pragma GCC unroll 8
    for (int j = 0; j <= i; ++j) {
      double acc = 0.5 * (H[i * 7 + j] + H[j * 7 + i]) / (d[i] * d[j]);
#pragma GCC unroll 8
      for (int k = 0; k < j; ++k) acc -= L[i][k] * L[j][k];
      if (i == j) {
        if (!(acc > kJacobiSingular)) return false;
        L[i][i] = std::sqrt(acc);
      } else {
        L[i][j] = acc / L[j][j];
      }
    }
#pragma GCC unroll 8
  for (int i = 0; i < n; ++i) {
    Li[i][i] = 1.0 / L[i][i];
#pragma GCC unroll 8
    for (int j = 0; j < i; ++j) {
      double acc = 0.0;
#pragma GCC unroll 8
      for (int k = j; k < i; ++k) acc -= L[i][k] * Li[k][j];
      Li[i][j] = acc / L[i][i];
    }
  }
#pragma GCC unroll 8
  for (int i = 0; i < n; ++i)
#pragma GCC unroll 8
    for (int j = 0; j < n; ++j) {
      double acc = 0.0;
#pragma GCC unroll 8
      for (int k = std::max(i, j); k < n; ++k) acc += Li[k][i] * Li[k][j];
      out[i * 7 + j] = acc / (d[i] * d[j]);
    }
  return true;
}

// inverse_jacobi_n for any n ≤ 7; the fits' sizes (7, 6, 5, 4, 3) get the unrolled code.
inline bool inverse_jacobi(const double* H, int n, double* out) {
  switch (n) {
    case 7: return inverse_jacobi_n<7>(H, 7, out);
    case 6: return inverse_jacobi_n<6>(H, 6, out);
    case 5: return inverse_jacobi_n<5>(H, 5, out);
    case 4: return inverse_jacobi_n<4>(H, 4, out);
    case 3: return inverse_jacobi_n<3>(H, 3, out);
    default: return inverse_jacobi_n<0>(H, n, out);
  }
}

}  // namespace sim3fit
