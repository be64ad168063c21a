// Method 2 of the paper: the ML rotation by FNS on unit quaternions.
//
//   J(R) = ½ Σ_α (u'_α − R u_α)ᵀ (R V_α Rᵀ + V'_α)⁻¹ (u'_α − R u_α)  →  min over R ∈ SO(3)
//
// for data the caller has centred and divided by the scale. The derivation is in docs/method2.md;
// the labels (D1)…(D10) in the comments refer to it.
//
// Quaternions are scalar first, q = (q0, q1, q2, q3), with the Hamilton product
// p∘q = (p0q0 − p·q, p0 q + q0 p + p × q), and R(q) x = q∘x∘q̄ (scipy's from_quat([q1, q2, q3, q0])).
// This convention is private to this header and to sim3fit._fns.
//
// Matrices are plain row-major arrays; the iteration allocates nothing.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "linalg.hpp"

namespace sim3fit {

using Mat4 = double[4][4];
using Mat43 = double[4][3];

// Why an FNS run stopped. The numbers are those of the former numba kernel (the Python layer
// turns them into messages).
enum FnsStatus : int {
  kFnsOk = 0,          // stopping rule (D8) fired and the smallest eigenvalue of X is isolated
  kFnsMaxIter = 1,     // max_iter eigen-solves without the stopping rule firing
  kFnsSingular = 2,    // R V_α Rᵀ + V'_α not positive definite for some point at the current q
  kFnsNonfinite = 3,   // X(q) has a non-finite entry
  kFnsDegenerate = 4,  // converged, but the eigenvalue is not isolated: R not determined
};

// One rotation problem, read in place: points (n, 3) and covariances (n, 3, 3), row-major. All
// nine entries of each covariance are read.
struct FnsData {
  const double* u;   // source points
  const double* up;  // destination points u'
  const double* V;   // covariances of u
  const double* Vp;  // covariances of u'
  int64_t n;
};

struct FnsOptions {
  int max_iter = 100;          // eigen-solves, warm-up included
  double tol = 1e-12;          // stop when |q_e − q| < tol (D8)
  double reweight_tol = 1e-2;  // warm-up (X = M) until |Δq| < reweight_tol ... (D9)
  int reweight_max = 20;       // ... or for this many steps; either ≤ 0 disables the warm-up
};

struct FnsResult {
  double q[4];        // the last iterate (unit; its sign follows the iteration)
  int iterations;     // eigen-solves, warm-up included
  int reweighting;    // of which warm-up steps
  FnsStatus status;
  double dq;          // the last displacement |q_e − q| (infinite before the first solve)
  double J;           // J at q (NaN if no pass completed)
  double best_q[4];   // the iterate with the smallest J seen
  double best_J;      // its J (infinite if no pass completed)
  double floor;       // the rounding level of |q_e − q| at the last FNS step (D8)
  double mu;          // the final step factor of the relaxation (D9)
};

// ---------------------------------------------------------------------------------------------
// fixed-size helpers
// ---------------------------------------------------------------------------------------------

// R(q) for a unit quaternion (§2 of docs/method2.md).
inline void quat_to_matrix(const double q[4], Mat3 R) {
  const double q0 = q[0], q1 = q[1], q2 = q[2], q3 = q[3];
  R[0][0] = q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3;
  R[0][1] = 2.0 * (q1 * q2 - q0 * q3);
  R[0][2] = 2.0 * (q1 * q3 + q0 * q2);
  R[1][0] = 2.0 * (q1 * q2 + q0 * q3);
  R[1][1] = q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3;
  R[1][2] = 2.0 * (q2 * q3 - q0 * q1);
  R[2][0] = 2.0 * (q1 * q3 - q0 * q2);
  R[2][1] = 2.0 * (q2 * q3 + q0 * q1);
  R[2][2] = q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3;
}

// L_p (4×3): left multiplication by p restricted to pure quaternions, p∘(0, x) = L_p x.
inline void left_pure(const double p[4], Mat43 out) {
  const double p0 = p[0], p1 = p[1], p2 = p[2], p3 = p[3];
  out[0][0] = -p1; out[0][1] = -p2; out[0][2] = -p3;
  // below: p0 I + [p]×
  out[1][0] = p0;  out[1][1] = -p3; out[1][2] = p2;
  out[2][0] = p3;  out[2][1] = p0;  out[2][2] = -p1;
  out[3][0] = -p2; out[3][1] = p1;  out[3][2] = p0;
}

// R_p (4×3): right multiplication by p restricted to pure quaternions, (0, x)∘p = R_p x.
inline void right_pure(const double p[4], Mat43 out) {
  const double p0 = p[0], p1 = p[1], p2 = p[2], p3 = p[3];
  out[0][0] = -p1; out[0][1] = -p2; out[0][2] = -p3;
  // below: p0 I − [p]×
  out[1][0] = p0;  out[1][1] = p3;  out[1][2] = -p2;
  out[2][0] = -p3; out[2][1] = p0;  out[2][2] = p1;
  out[3][0] = p2;  out[3][1] = -p1; out[3][2] = p0;
}

// Ξ(u, u') of (D2), Ξ q = q∘u − u'∘q; its rows are the constraint vectors ξ^(k).
// Ξ = [[0, −dᵀ], [d, −[s]×]] with d = u − u', s = u + u' is skew-symmetric, so (q, Ξq) = 0.
inline void xi_matrix(const double u[3], const double up[3], Mat4 Xi) {
  const double d0 = u[0] - up[0], d1 = u[1] - up[1], d2 = u[2] - up[2];
  const double s0 = u[0] + up[0], s1 = u[1] + up[1], s2 = u[2] + up[2];
  Xi[0][0] = 0.0; Xi[0][1] = -d0; Xi[0][2] = -d1; Xi[0][3] = -d2;
  Xi[1][0] = d0;  Xi[1][1] = 0.0; Xi[1][2] = s2;  Xi[1][3] = -s1;
  Xi[2][0] = d1;  Xi[2][1] = -s2; Xi[2][2] = 0.0; Xi[2][3] = s0;
  Xi[3][0] = d2;  Xi[3][1] = s1;  Xi[3][2] = -s0; Xi[3][3] = 0.0;
}

// out += A C Aᵀ for A (4×3) and a row-major 3×3 C: the covariance that the linear map A
// carries C into, used for both (D3) and L of (D6).
inline void sandwich_add(const Mat43 A, const double* C, Mat4 out) {
  double AC[4][3];
  for (int i = 0; i < 4; ++i)
    for (int m = 0; m < 3; ++m) AC[i][m] = A[i][0] * C[m] + A[i][1] * C[3 + m] + A[i][2] * C[6 + m];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) out[i][j] += AC[i][0] * A[j][0] + AC[i][1] * A[j][1] + AC[i][2] * A[j][2];
}

// out = A⁻¹ for a symmetric positive-definite 4×4 A, by Cholesky; false when A is not
// (numerically) positive definite — a pivot below 1e-14 of the largest diagonal entry, which for
// the matrix of (D4) means that S = R V Rᵀ + V' is singular.
inline bool spd_inverse4(const Mat4 A, Mat4 out) {
  double scale = 0.0;
  for (int i = 0; i < 4; ++i) scale = A[i][i] > scale ? A[i][i] : scale;
  if (!(scale > 0.0)) return false;
  double Lc[4][4] = {};  // the lower Cholesky factor
  for (int j = 0; j < 4; ++j) {
    double s = A[j][j];
    for (int k = 0; k < j; ++k) s -= Lc[j][k] * Lc[j][k];
    if (!(s > 1e-14 * scale)) return false;  // also rejects NaN
    Lc[j][j] = std::sqrt(s);
    for (int i = j + 1; i < 4; ++i) {
      double t = A[i][j];
      for (int k = 0; k < j; ++k) t -= Lc[i][k] * Lc[j][k];
      Lc[i][j] = t / Lc[j][j];
    }
  }
  double Li[4][4] = {};  // Lc⁻¹, lower triangular
  for (int i = 0; i < 4; ++i) {
    Li[i][i] = 1.0 / Lc[i][i];
    for (int j = 0; j < i; ++j) {
      double s = 0.0;
      for (int k = j; k < i; ++k) s -= Lc[i][k] * Li[k][j];
      Li[i][j] = s / Lc[i][i];
    }
  }
  // A⁻¹ = Liᵀ Li
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      double s = 0.0;
      for (int k = (i > j ? i : j); k < 4; ++k) s += Li[k][i] * Li[k][j];
      out[i][j] = s;
    }
  return true;
}

// Eigen-decomposition of a symmetric 4×4 S by cyclic Jacobi rotations: w ascending, the unit
// eigenvectors in the columns of E. Each rotation zeroes one off-diagonal pair exactly and updates
// the diagonal by the tangent (Rutishauser's form), so the off-diagonal mass falls quadratically
// to the stopping level 1e-18·‖S‖, where an eigenvector is as accurate as its gap allows
// (~ε‖S‖/gap, as with LAPACK). Ties in w keep index order.
inline void eigh4(const Mat4 S, double w[4], Mat4 E) {
  double A[4][4], Q[4][4];
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) {
      A[i][j] = 0.5 * (S[i][j] + S[j][i]);
      Q[i][j] = i == j ? 1.0 : 0.0;
    }
  for (int sweep = 0; sweep < 50; ++sweep) {
    double off = 0.0, diag = 0.0;
    for (int i = 0; i < 4; ++i) {
      diag += A[i][i] * A[i][i];
      for (int j = i + 1; j < 4; ++j) off += A[i][j] * A[i][j];
    }
    if (!(off > 1e-36 * diag)) break;  // converged (or a zero/non-finite matrix: nothing to do)
    for (int p = 0; p < 3; ++p)
      for (int q = p + 1; q < 4; ++q) {
        const double apq = A[p][q];
        if (apq == 0.0) continue;
        // the angle φ with cot 2φ = θ that zeroes A[p][q]; t = tan φ, the smaller root
        const double theta = (A[q][q] - A[p][p]) / (2.0 * apq);
        const double t = std::abs(theta) > 1e150
                             ? 0.5 / theta
                             : (theta >= 0.0 ? 1.0 : -1.0) / (std::abs(theta) + std::sqrt(theta * theta + 1.0));
        const double c = 1.0 / std::sqrt(t * t + 1.0), s = t * c, tau = s / (1.0 + c);
        A[p][p] -= t * apq;
        A[q][q] += t * apq;
        A[p][q] = A[q][p] = 0.0;
        for (int r = 0; r < 4; ++r) {
          if (r != p && r != q) {
            const double arp = A[r][p], arq = A[r][q];
            A[r][p] = A[p][r] = arp - s * (arq + tau * arp);
            A[r][q] = A[q][r] = arq + s * (arp - tau * arq);
          }
          const double erp = Q[r][p], erq = Q[r][q];
          Q[r][p] = erp - s * (erq + tau * erp);
          Q[r][q] = erq + s * (erp - tau * erq);
        }
      }
  }
  int order[4] = {0, 1, 2, 3};  // insertion sort by eigenvalue, stable
  for (int i = 1; i < 4; ++i)
    for (int k = i; k > 0 && A[order[k]][order[k]] < A[order[k - 1]][order[k - 1]]; --k) {
      const int tmp = order[k];
      order[k] = order[k - 1];
      order[k - 1] = tmp;
    }
  for (int j = 0; j < 4; ++j) {
    w[j] = A[order[j]][order[j]];
    for (int r = 0; r < 4; ++r) E[r][j] = Q[r][order[j]];
  }
}

// ---------------------------------------------------------------------------------------------
// the per-point pass: M, L of (D6) and J of (D4)
// ---------------------------------------------------------------------------------------------

// M, L (4×4) and J at the unit quaternion q, one pass over the points. Per point:
//   c  = Ξ q                                  the constraint vector (D2); c = R_q e by (D1)
//   Vq = L_q V L_qᵀ + R_q V' R_qᵀ             its covariance, rank 3 with null vector q (D3)
//   W  = (Vq + τ q qᵀ)⁻¹ − q qᵀ/τ, τ = tr Vq/3   the rank-3 generalised inverse of Vq (D4)
//   J += ½ cᵀ W c                             equal to ½ eᵀ S⁻¹ e exactly (D4)
//   v  = W c
//   M += Ξᵀ W Ξ                               (D6)
//   L += L_v V L_vᵀ + R_v V' R_vᵀ             = Σ_kl v_k v_l V[ξ^(k), ξ^(l)] (D6)
// Returns kFnsSingular at the first point whose S is not positive definite (M, L, J then hold
// partial sums), else kFnsOk.
inline FnsStatus fns_accumulate(const FnsData& d, const double q[4], Mat4 M, Mat4 L, double& J) {
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) M[i][j] = L[i][j] = 0.0;
  // L_q and R_q depend on q only
  double Lq[4][3], Rq[4][3];
  left_pure(q, Lq);
  right_pure(q, Rq);
  double sum = 0.0;
  for (int64_t a = 0; a < d.n; ++a) {
    const double* V = d.V + 9 * a;
    const double* Vp = d.Vp + 9 * a;
    double Xi[4][4];
    xi_matrix(d.u + 3 * a, d.up + 3 * a, Xi);
    double c[4];
    for (int i = 0; i < 4; ++i) c[i] = Xi[i][0] * q[0] + Xi[i][1] * q[1] + Xi[i][2] * q[2] + Xi[i][3] * q[3];
    double Vq[4][4] = {};
    sandwich_add(Lq, V, Vq);
    sandwich_add(Rq, Vp, Vq);
    // (D4): shift the null direction q to τ so that the inverse exists; τ = tr/3 keeps the
    // conditioning that of S
    const double tau = (Vq[0][0] + Vq[1][1] + Vq[2][2] + Vq[3][3]) / 3.0;
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) Vq[i][j] += tau * q[i] * q[j];
    double W[4][4];
    if (!spd_inverse4(Vq, W)) {
      J = sum;
      return kFnsSingular;
    }
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) W[i][j] -= q[i] * q[j] / tau;
    double v[4], cWc = 0.0;
    for (int i = 0; i < 4; ++i) {
      v[i] = W[i][0] * c[0] + W[i][1] * c[1] + W[i][2] * c[2] + W[i][3] * c[3];
      cWc += c[i] * v[i];
    }
    sum += 0.5 * cWc;
    // M += Ξᵀ (W Ξ)
    double WXi[4][4];
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j)
        WXi[i][j] = W[i][0] * Xi[0][j] + W[i][1] * Xi[1][j] + W[i][2] * Xi[2][j] + W[i][3] * Xi[3][j];
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j)
        M[i][j] += Xi[0][i] * WXi[0][j] + Xi[1][i] * WXi[1][j] + Xi[2][i] * WXi[2][j] + Xi[3][i] * WXi[3][j];
    // L: the covariance of δΞᵀ v = −(v∘δu − δu'∘v), the compact form of (D6)
    double Lv[4][3], Rv[4][3];
    left_pure(v, Lv);
    right_pure(v, Rv);
    sandwich_add(Lv, V, L);
    sandwich_add(Rv, Vp, L);
  }
  J = sum;
  return kFnsOk;
}

// ---------------------------------------------------------------------------------------------
// the iteration (D7)–(D10)
// ---------------------------------------------------------------------------------------------

// The whole FNS run. q_init: the start (normalised here), or nullptr for the unweighted start
// (D10).
//
// Phase 1, the warm-up (D9): iterative reweighting, q ← smallest eigenvector of M(q), while
// |Δq| ≥ reweight_tol and for at most reweight_max steps; far from the solution L dominates X
// and the FNS rule jumps about. Phase 2: FNS, q ← smallest eigenvector of X(q) = M(q) − L(q)
// (D7), relaxed to q ← normalise(q + μ(q_e − q)) with μ halved whenever |q_e − q| grows (D9).
// Both phases count as iterations. The data should be O(1) (the Python layer scales them by a
// power of two).
inline FnsResult fns_solve(const FnsData& d, const double* q_init, const FnsOptions& opt) {
  constexpr double kInf = std::numeric_limits<double>::infinity();
  constexpr double kMuMin = 1.0 / 1024.0;
  FnsResult res{};
  double* q = res.q;
  double M[4][4], L[4][4], X[4][4], E[4][4], w[4];

  if (q_init) {
    const double nq = std::sqrt(q_init[0] * q_init[0] + q_init[1] * q_init[1] + q_init[2] * q_init[2] +
                                q_init[3] * q_init[3]);
    for (int i = 0; i < 4; ++i) q[i] = q_init[i] / nq;
  } else {
    // (D10): with W = I and L = 0, q is the smallest eigenvector of N = Σ Ξᵀ Ξ; since
    // ‖Ξq‖ = ‖Ru − u'‖ (D1), that is the isotropic least-squares (Horn) quaternion
    double N[4][4] = {};
    for (int64_t a = 0; a < d.n; ++a) {
      double Xi[4][4];
      xi_matrix(d.u + 3 * a, d.up + 3 * a, Xi);
      for (int i = 0; i < 4; ++i)
        for (int j = 0; j < 4; ++j)
          N[i][j] += Xi[0][i] * Xi[0][j] + Xi[1][i] * Xi[1][j] + Xi[2][i] * Xi[2][j] + Xi[3][i] * Xi[3][j];
    }
    eigh4(N, w, E);
    for (int i = 0; i < 4; ++i) q[i] = E[i][0];
  }
  for (int i = 0; i < 4; ++i) res.best_q[i] = q[i];
  res.best_J = kInf;
  res.dq = kInf;
  res.floor = 0.0;
  res.J = std::numeric_limits<double>::quiet_NaN();
  res.iterations = 0;
  res.reweighting = 0;
  res.mu = 1.0;
  double dq_prev = kInf;
  bool fns = opt.reweight_tol <= 0.0 || opt.reweight_max <= 0;

  // one pass at q: J, M, L, and the best iterate so far; false (status set) if a weight is singular
  auto evaluate = [&]() {
    const FnsStatus st = fns_accumulate(d, q, M, L, res.J);
    if (st != kFnsOk) {
      res.status = st;
      return false;
    }
    if (res.J < res.best_J) {
      res.best_J = res.J;
      for (int i = 0; i < 4; ++i) res.best_q[i] = q[i];
    }
    return true;
  };

  while (res.iterations < opt.max_iter) {
    if (!evaluate()) return res;
    // X = M − L (FNS) or M (warm-up), symmetrised against rounding
    bool finite = true;
    for (int i = 0; i < 4; ++i)
      for (int j = 0; j < 4; ++j) {
        const double xij = fns ? M[i][j] - L[i][j] : M[i][j];
        const double xji = fns ? M[j][i] - L[j][i] : M[j][i];
        X[i][j] = 0.5 * (xij + xji);
        finite = finite && std::isfinite(X[i][j]);
      }
    if (!finite) {
      res.status = kFnsNonfinite;
      return res;
    }
    eigh4(X, w, E);
    ++res.iterations;
    // (D7): the unit eigenvector of the smallest eigenvalue, its sign aligned with q, so that
    // |q_e − q| measures the change of the rotation
    double qe[4], dot = 0.0;
    for (int i = 0; i < 4; ++i) {
      qe[i] = E[i][0];
      dot += qe[i] * q[i];
    }
    if (dot < 0.0)
      for (double& x : qe) x = -x;
    double dq2 = 0.0;
    for (int i = 0; i < 4; ++i) dq2 += (qe[i] - q[i]) * (qe[i] - q[i]);
    res.dq = std::sqrt(dq2);

    if (!fns) {  // warm-up step (D9): take the eigenvector as it is
      for (int i = 0; i < 4; ++i) q[i] = qe[i];
      ++res.reweighting;
      if (res.dq < opt.reweight_tol || res.reweighting >= opt.reweight_max) fns = true;
      continue;
    }

    // (D8): stop when |q_e − q| < tol, or when it is below the eigenvector's own rounding error
    // ~ ε max|λ| / (λ₂ − λ₁), where tol cannot be reached
    const double scale = std::max(std::abs(w[0]), std::abs(w[3]));
    const double gap = w[1] - w[0];
    res.floor = gap > 0.0 ? 64.0 * kEps * scale / gap : kInf;
    if (res.dq < opt.tol || res.dq < res.floor) {
      for (int i = 0; i < 4; ++i) q[i] = qe[i];
      if (!evaluate()) return res;
      // uniqueness: the eigenvalue 0 must be isolated, else the data do not fix R
      res.status = gap > 1e-10 * scale ? kFnsOk : kFnsDegenerate;
      return res;
    }

    // (D9): relaxation. Plain FNS (μ = 1) while the displacement shrinks; when it grows, the
    // step q → q_e is shortened, which makes the linearised map contract again
    if (res.dq > dq_prev && res.mu > kMuMin) res.mu *= 0.5;
    dq_prev = res.dq;
    double nq2 = 0.0;
    for (int i = 0; i < 4; ++i) {
      q[i] += res.mu * (qe[i] - q[i]);
      nq2 += q[i] * q[i];
    }
    const double nq = std::sqrt(nq2);
    for (int i = 0; i < 4; ++i) q[i] /= nq;
  }
  res.status = kFnsMaxIter;
  return res;
}

}  // namespace sim3fit
