// Method 3 with correlated covariances: src_cov and/or dst_cov one (3N, 3N) matrix that
// correlates all points (a SINEX solution's covariance), evaluated for the one LM of lm.hpp.
//
// Stacking the points (point-major: rows 3α..3α+2 are x, y, z of point α), eliminating the true
// points leaves (derivation in docs/sinex.md)
//     J(R, τ, σ) = ½ eᵀ Σ⁻¹ e,   e = u' − (I⊗σR) u − 1⊗τ,   Σ = σ²(I⊗R) V (I⊗R)ᵀ + V',
// eq. (9) when V, V' are block diagonal (then Σ's blocks are W_α⁻¹). With y = Σ⁻¹e, q_α = R u_α
// and ν = (I⊗R)V(I⊗R)ᵀ y, the left perturbation R ← exp([ω]×)R of (32) gives
//     ∇_ω J = σ Σ_α y_α × (q_α + σ ν_α)         (19)
//     ∇_τ J = −Σ_α y_α                           (20)
//     ∂J/∂σ = −Σ_α q_α·y_α − σ yᵀν               (20 with the term of erratum 1)
// and the Gauss–Newton H = AᵀΣ⁻¹A, A = ∂e/∂(ω, τ, σ) with blocks [σ[q_α]×, −I, −q_α] ((30)).
//
// Cost: Σ changes with R and σ, and factoring it is O(N³). The factor is kept and reused: Σ is
// split as K0 + ΔK, K0 the matrix at the point where it was factored, and Σ⁻¹b found by the
// iteration K0 z ← b − ΔK z, which converges at the rate of ‖K0⁻¹ΔK‖ (small after the first
// steps of the LM, whose moves shrink); Σ is factored afresh when that rate is poor. The split is
// made in the frame of the larger covariance, where only the smaller one moves: with one set
// exact (V = 0 or V' = 0), Σ⁻¹ is exact from the first factor on. Typical fits factor once or
// twice (benchmarks/correlated.py).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <vector>

#include "checks.hpp"
#include "cost.hpp"
#include "fit.hpp"
#include "linalg.hpp"
#include "lm.hpp"

namespace sim3fit {

// The BLAS and LAPACK routines the dense fit calls (the Fortran interface, column-major, 32-bit
// integers). The core links no BLAS of its own: the bindings pass in scipy's.
struct Lapack {
  void (*potrf)(char* uplo, int* n, double* a, int* lda, int* info);
  void (*potrs)(char* uplo, int* n, int* nrhs, double* a, int* lda, double* b, int* ldb, int* info);
  void (*gemm)(char* ta, char* tb, int* m, int* n, int* k, double* alpha, double* a, int* lda, double* b, int* ldb,
               double* beta, double* c, int* ldc);
};

// One set's covariance: none (exact points), one symmetric 3×3 block per point (n, 3, 3), or one
// symmetric (3n, 3n) matrix, times `scale` (1/a², 1/b²: the normalising frame). A dense one may
// carry `factor`: dense_defect's factor of it (or null).
struct CovarianceSide {
  enum Kind { kZero, kBlocks, kDense };
  Kind kind = kZero;
  const double* data = nullptr;
  double scale = 1.0;
  const double* factor = nullptr;
};

// F ← the unit-diagonal equilibration of the symmetric S (its lower triangle, column-major, which
// is the upper one of the row-major storage), factored in place; false when S is not positive
// definite with every pivot² above kPivotTol. d (m) receives 1/√S_ii.
inline bool unit_cholesky(const double* S, int64_t m, const Lapack& la, double* F, double* d) {
  for (int64_t i = 0; i < m; ++i) {
    const double v = S[i * m + i];
    if (!(v > 0.0) || !std::isfinite(v)) return false;
    d[i] = 1.0 / std::sqrt(v);
  }
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = i; j < m; ++j) F[i * m + j] = S[i * m + j] * d[i] * d[j];
  char lo = 'L';
  int mi = static_cast<int>(m), info = 0;
  la.potrf(&lo, &mi, F, &mi, &info);
  if (info != 0) return false;
  for (int64_t i = 0; i < m; ++i)
    if (!(F[i * m + i] * F[i * m + i] > kPivotTol)) return false;
  return true;
}

// out (3n × k, column-major) += coef·(I⊗Q) S (I⊗Q)ᵀ X for one side S; `tmp` holds 6n·k doubles.
inline void side_apply(const CovarianceSide& S, const Lapack& la, int64_t n, const double Q[3][3], double coef,
                       const double* X, int k, double* out, std::vector<double>& tmp) {
  if (S.kind == CovarianceSide::kZero || coef == 0.0) return;
  const int64_t m = 3 * n;
  const double c = coef * S.scale;
  if (S.kind == CovarianceSide::kBlocks) {
    for (int j = 0; j < k; ++j)
      for (int64_t a = 0; a < n; ++a) {
        const double* x = X + j * m + 3 * a;
        const double* B = S.data + 9 * a;
        double z[3], w[3];
        for (int r = 0; r < 3; ++r) z[r] = Q[0][r] * x[0] + Q[1][r] * x[1] + Q[2][r] * x[2];  // Qᵀx
        for (int r = 0; r < 3; ++r) w[r] = B[3 * r] * z[0] + B[3 * r + 1] * z[1] + B[3 * r + 2] * z[2];
        for (int r = 0; r < 3; ++r) out[j * m + 3 * a + r] += c * (Q[r][0] * w[0] + Q[r][1] * w[1] + Q[r][2] * w[2]);
      }
    return;
  }
  tmp.resize(static_cast<size_t>(2 * m * k));
  double* Z = tmp.data();
  double* W = Z + m * k;
  for (int j = 0; j < k; ++j)
    for (int64_t a = 0; a < n; ++a) {
      const double* x = X + j * m + 3 * a;
      for (int r = 0; r < 3; ++r) Z[j * m + 3 * a + r] = Q[0][r] * x[0] + Q[1][r] * x[1] + Q[2][r] * x[2];
    }
  // S is symmetric: its row-major storage is itself in column-major order
  char nn = 'N';
  int mi = static_cast<int>(m), ki = k;
  double one = 1.0, zero = 0.0;
  la.gemm(&nn, &nn, &mi, &ki, &mi, &one, const_cast<double*>(S.data), &mi, Z, &mi, &zero, W, &mi);
  for (int j = 0; j < k; ++j)
    for (int64_t a = 0; a < n; ++a) {
      const double* w = W + j * m + 3 * a;
      for (int r = 0; r < 3; ++r) out[j * m + 3 * a + r] += c * (Q[r][0] * w[0] + Q[r][1] * w[1] + Q[r][2] * w[2]);
    }
}

// Σ(R, σ) in the frame of the split: K(Q, c) = F + c·(I⊗Q) M (I⊗Q)ᵀ, F the fixed side, M the
// moving one. Frame of dst (F = V', M = V): Q = R, c = σ², K = Σ. Frame of src (F = V, M = V'):
// Q = Rᵀ, c = σ⁻², K = (I⊗R)ᵀΣ(I⊗R)/σ², so Σ⁻¹ = (I⊗R) K⁻¹ (I⊗R)ᵀ/σ².
class SplitSolver {
 public:
  SplitSolver(const CovarianceSide& src, const CovarianceSide& dst, int64_t n, const Lapack& la, bool src_frame)
      : n_(n), m_(3 * n), la_(la), src_frame_(src_frame), F_(src_frame ? src : dst), M_(src_frame ? dst : src) {
    adopt();
  }

  int factorizations() const { return factorizations_; }
  int sweeps() const { return sweeps_; }
  bool adopted() const { return adopted_ != nullptr; }


 private:
  // Take the check's factor of the fixed side (which must outlive the solver) as the factor of K
  // when the moving side is zero: K is then F for every (R, σ), and the fit factors nothing.
  void adopt() {
    if (M_.kind != CovarianceSide::kZero || F_.kind != CovarianceSide::kDense || F_.factor == nullptr) return;
    d_.resize(static_cast<size_t>(m_));
    for (int64_t i = 0; i < m_; ++i) d_[i] = 1.0 / std::sqrt(F_.scale * F_.data[i * m_ + i]);
    adopted_ = F_.factor;
    have_factor_ = true;
  }

 public:
  // X (3n × k) ← Σ(R, σ)⁻¹ X; false when Σ is numerically singular.
  bool solve(const double R[3][3], double sigma, double* X, int k) {
    double Q[3][3];
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q) Q[r][q] = src_frame_ ? R[q][r] : R[r][q];
    const double c = src_frame_ ? 1.0 / (sigma * sigma) : sigma * sigma;
    if (src_frame_) rotate(R, true, X, k, 1.0 / (sigma * sigma));  // (I⊗R)ᵀX/σ²
    const bool ok = solve_split(Q, c, X, k);
    if (src_frame_) rotate(R, false, X, k, 1.0);  // (I⊗R)Z
    return ok;
  }

 private:
  // X ← (I⊗R)X or (I⊗R)ᵀX, times f
  void rotate(const double R[3][3], bool transpose, double* X, int k, double f) const {
    for (int j = 0; j < k; ++j)
      for (int64_t a = 0; a < n_; ++a) {
        double* x = X + j * m_ + 3 * a;
        double z[3];
        for (int r = 0; r < 3; ++r)
          z[r] = transpose ? R[0][r] * x[0] + R[1][r] * x[1] + R[2][r] * x[2]
                           : R[r][0] * x[0] + R[r][1] * x[1] + R[r][2] * x[2];
        for (int r = 0; r < 3; ++r) x[r] = f * z[r];
      }
  }

  // K(Q, c), equilibrated by its diagonal, factored by LAPACK: false when singular (a pivot² of
  // the unit-diagonal matrix at or below kPivotTol, as for the 3×3 weights of cost.hpp).
  bool factor(const double Q[3][3], double c) {
    ++factorizations_;
    have_factor_ = false;
    adopted_ = nullptr;
    L_.assign(static_cast<size_t>(m_ * m_), 0.0);
    add_side(F_, identity(), 1.0);
    add_side(M_, Q, c);
    d_.resize(static_cast<size_t>(m_));
    if (!unit_cholesky(L_.data(), m_, la_, L_.data(), d_.data())) return false;
    mat3_copy(Q, Q0_);
    c0_ = c;
    have_factor_ = true;
    return true;
  }

  static const double (*identity())[3] {
    static const double I[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
    return I;
  }

  // L_ (the full matrix, before factoring) += coef·(I⊗Q) S (I⊗Q)ᵀ
  void add_side(const CovarianceSide& S, const double Q[3][3], double coef) {
    if (S.kind == CovarianceSide::kZero) return;
    const double f = coef * S.scale;
    const int64_t nb = S.kind == CovarianceSide::kBlocks ? 1 : n_;  // blocks per row of S
    for (int64_t a = 0; a < n_; ++a)
      for (int64_t bi = 0; bi < nb; ++bi) {
        const int64_t b = S.kind == CovarianceSide::kBlocks ? a : bi;
        double B[3][3], T[3][3], P[3][3];
        for (int r = 0; r < 3; ++r)
          for (int q = 0; q < 3; ++q)
            B[r][q] = S.kind == CovarianceSide::kBlocks ? S.data[9 * a + 3 * r + q] : S.data[(3 * a + r) * m_ + 3 * b + q];
        matmul3(Q, B, T);
        matmul3(T, Q, P, false, true);
        for (int r = 0; r < 3; ++r)
          for (int q = 0; q < 3; ++q) L_[(3 * a + r) * m_ + 3 * b + q] += f * P[r][q];
      }
  }

  void factor_solve(double* X, int k) {
    for (int j = 0; j < k; ++j)
      for (int64_t i = 0; i < m_; ++i) X[j * m_ + i] *= d_[i];
    char lo = 'L';
    int mi = static_cast<int>(m_), ki = k, info = 0;
    la_.potrs(&lo, &mi, &ki, const_cast<double*>(adopted_ ? adopted_ : L_.data()), &mi, X, &mi, &info);
    for (int j = 0; j < k; ++j)
      for (int64_t i = 0; i < m_; ++i) X[j * m_ + i] *= d_[i];
  }

  // X ← K(Q, c)⁻¹X by the split iteration on the kept factor, factoring afresh when it is slow.
  bool solve_split(const double Q[3][3], double c, double* X, int k) {
    if (!have_factor_ && !factor(Q, c)) return false;
    // exact: nothing moves (one set exact) or the factor is of this very point
    const bool exact = M_.kind == CovarianceSide::kZero || (c == c0_ && same(Q, Q0_));
    const size_t size = static_cast<size_t>(m_ * k);
    B_.assign(X, X + size);
    factor_solve(X, k);  // z₀ = K0⁻¹b
    if (exact) return all_finite(X, size);
    double last = std::numeric_limits<double>::infinity();
    for (int sweep = 0; sweep < kMaxSweeps; ++sweep) {
      ++sweeps_;
      // r = b − ΔK z = b − c(I⊗Q)M(I⊗Q)ᵀz + c0(I⊗Q0)M(I⊗Q0)ᵀz; z ← K0⁻¹r
      R_.assign(B_.begin(), B_.end());
      side_apply(M_, la_, n_, Q, -c, X, k, R_.data(), tmp_);
      side_apply(M_, la_, n_, Q0_, c0_, X, k, R_.data(), tmp_);
      factor_solve(R_.data(), k);
      const double change = relative_change(X, R_.data(), k);
      std::copy(R_.begin(), R_.end(), X);
      if (!std::isfinite(change)) break;
      if (change <= kSolveTol) return true;
      // at float64's resolution: the change no longer shrinks at a level that small
      if (change < 1e-12 && change > kRefactorRate * last) return true;
      // converging too slowly to pay: factor at this point (exact there, until the next move)
      if (change > kRefactorRate * std::min(last, 1.0)) break;
      last = change;
    }
    if (!factor(Q, c)) return false;
    std::copy(B_.begin(), B_.end(), X);
    factor_solve(X, k);
    return all_finite(X, size);
  }

  // max over columns of ‖new − old‖∞ / ‖new‖∞
  double relative_change(const double* old_x, const double* new_x, int k) const {
    double worst = 0.0;
    for (int j = 0; j < k; ++j) {
      double dn = 0.0, xn = 0.0;
      for (int64_t i = 0; i < m_; ++i) {
        dn = std::max(dn, std::abs(new_x[j * m_ + i] - old_x[j * m_ + i]));
        xn = std::max(xn, std::abs(new_x[j * m_ + i]));
      }
      if (!std::isfinite(dn) || !std::isfinite(xn)) return std::numeric_limits<double>::infinity();
      if (xn > 0.0) worst = std::max(worst, dn / xn);
    }
    return worst;
  }

  static bool same(const double A[3][3], const double B[3][3]) {
    for (int r = 0; r < 3; ++r)
      for (int q = 0; q < 3; ++q)
        if (A[r][q] != B[r][q]) return false;
    return true;
  }

  static bool all_finite(const double* x, size_t size) {
    for (size_t i = 0; i < size; ++i)
      if (!std::isfinite(x[i])) return false;
    return true;
  }

  // a relative change of the solution below this is float64's resolution of it
  static constexpr double kSolveTol = 4.0 * kEps;
  // the split iteration is abandoned for a new factor when a sweep shrinks the change by less
  // than this factor
  static constexpr double kRefactorRate = 0.25;
  static constexpr int kMaxSweeps = 30;

  int64_t n_, m_;
  Lapack la_;
  bool src_frame_;
  CovarianceSide F_, M_;
  std::vector<double> L_, d_, B_, R_, tmp_;
  double Q0_[3][3] = {{1, 0, 0}, {0, 1, 0}, {0, 0, 1}};
  double c0_ = 0.0;
  const double* adopted_ = nullptr;
  bool have_factor_ = false;
  int factorizations_ = 0;
  int sweeps_ = 0;
};

// The problem of the dense fit in the normalising frame u = (r − c)/a, u' = (r' − c')/b, where
// the model is u' = σRu + τ and J is the user's J.
class DenseEvaluator {
 public:
  DenseEvaluator(const double* src, const double* dst, int64_t n, const CovarianceSide& Vs,
                 const CovarianceSide& Vd, const double c[3], double a, const double cp[3], double b, double sigma0,
                 const Lapack& la)
      : n_(n), la_(la), Vs_(Vs), Vd_(Vd),
        solver_(Vs, Vd, n, la, sigma0 * sigma0 * trace(Vs, n) > trace(Vd, n)) {
    u_.resize(static_cast<size_t>(3 * n));
    up_.resize(static_cast<size_t>(3 * n));
    for (int64_t i = 0; i < 3 * n; ++i) {
      u_[i] = (src[i] - c[i % 3]) / a;
      up_[i] = (dst[i] - cp[i % 3]) / b;
    }
    tr_s_.resize(static_cast<size_t>(n));
    tr_d_.resize(static_cast<size_t>(n));
    for (int64_t i = 0; i < n; ++i) {
      tr_s_[i] = point_trace(Vs, n, i);
      tr_d_[i] = point_trace(Vd, n, i);
    }
  }

  const SplitSolver& solver() const { return solver_; }

  // The accumulator row (cost.hpp) at (R, τ, σ): J, J-scale, NBAD = 1 (J = inf) where Σ is
  // singular, the gradient and H over (ω, τ, σ).
  void operator()(const double R[3][3], const double tau[3], double sigma, double* row) {
    const int64_t n = n_, m = 3 * n;
    std::fill(row, row + acc::SIZE, 0.0);
    q_.resize(static_cast<size_t>(m));
    Y_.assign(static_cast<size_t>(8 * m), 0.0);
    double* e = Y_.data();  // columns: e, then A = ∂e/∂(ω, τ, σ) = [σ[q]×, −I, −q]
    for (int64_t a = 0; a < n; ++a) {
      const double* u = &u_[3 * a];
      double* q = &q_[3 * a];
      for (int r = 0; r < 3; ++r) q[r] = R[r][0] * u[0] + R[r][1] * u[1] + R[r][2] * u[2];
      for (int r = 0; r < 3; ++r) e[3 * a + r] = up_[3 * a + r] - sigma * q[r] - tau[r];
      double* A = Y_.data() + m;
      // ∂e/∂ω = σ[q]× (columns 0..2)
      A[0 * m + 3 * a + 1] = sigma * q[2];  A[0 * m + 3 * a + 2] = -sigma * q[1];
      A[1 * m + 3 * a + 0] = -sigma * q[2]; A[1 * m + 3 * a + 2] = sigma * q[0];
      A[2 * m + 3 * a + 0] = sigma * q[1];  A[2 * m + 3 * a + 1] = -sigma * q[0];
      for (int r = 0; r < 3; ++r) {
        A[(3 + r) * m + 3 * a + r] = -1.0;
        A[6 * m + 3 * a + r] = -q[r];
      }
    }
    E_.assign(Y_.begin(), Y_.end());  // e and A, kept: Y ← Σ⁻¹[e A]
    double jscale = 0.0;
    for (int64_t a = 0; a < n; ++a) {
      // the size J would have if the residuals were as large as the data (the rounding floor):
      // tr(W_α) ≥ 9/tr(Σ_αα)
      const double tr = sigma * sigma * tr_s_[a] + tr_d_[a];
      double size = 0.0;
      for (int r = 0; r < 3; ++r) size += up_[3 * a + r] * up_[3 * a + r] + sigma * sigma * u_[3 * a + r] * u_[3 * a + r];
      if (tr > 0.0) jscale += size * 9.0 / tr;
    }
    row[acc::JSCALE] = jscale / 6.0;
    if (!solver_.solve(R, sigma, Y_.data(), 8)) {
      row[acc::J] = std::numeric_limits<double>::infinity();
      row[acc::NBAD] = 1.0;
      return;
    }
    const double* y = Y_.data();
    double J = 0.0;
    for (int64_t i = 0; i < m; ++i) J += E_[i] * y[i];
    row[acc::J] = 0.5 * J;
    // ν = (I⊗R)V(I⊗R)ᵀy in the normalising frame; = e/σ² when dst is exact (Σ = σ²(I⊗R)V(I⊗R)ᵀ),
    // which spares a pass over a dense V
    nu_.assign(static_cast<size_t>(m), 0.0);
    if (Vd_.kind == CovarianceSide::kZero && Vs_.kind == CovarianceSide::kDense) {
      for (int64_t i = 0; i < m; ++i) nu_[i] = E_[i] / (sigma * sigma);
    } else {
      side_apply(Vs_, la_, n, R, 1.0, y, 1, nu_.data(), tmp_);
    }
    double* g = row + acc::G;
    double ny = 0.0;
    for (int64_t a = 0; a < n; ++a) {
      const double* ya = y + 3 * a;
      const double* q = &q_[3 * a];
      double z[3];
      for (int r = 0; r < 3; ++r) z[r] = q[r] + sigma * nu_[3 * a + r];
      g[0] += ya[1] * z[2] - ya[2] * z[1];
      g[1] += ya[2] * z[0] - ya[0] * z[2];
      g[2] += ya[0] * z[1] - ya[1] * z[0];
      for (int r = 0; r < 3; ++r) {
        g[3 + r] -= ya[r];
        g[6] -= q[r] * ya[r];
        ny += ya[r] * nu_[3 * a + r];
      }
    }
    for (int r = 0; r < 3; ++r) g[r] *= sigma;
    g[6] -= sigma * ny;
    // H = Aᵀ Σ⁻¹ A
    double* H = row + acc::H;
    for (int i = 0; i < 7; ++i)
      for (int j = 0; j < 7; ++j) {
        const double* Ai = E_.data() + (1 + i) * m;
        const double* Yj = Y_.data() + (1 + j) * m;
        double s = 0.0;
        for (int64_t k = 0; k < m; ++k) s += Ai[k] * Yj[k];
        H[7 * i + j] = s;
      }
    for (int i = 0; i < 7; ++i)
      for (int j = 0; j < i; ++j) H[7 * i + j] = H[7 * j + i] = 0.5 * (H[7 * i + j] + H[7 * j + i]);
  }

 private:
  static double point_trace(const CovarianceSide& S, int64_t n, int64_t a) {
    if (S.kind == CovarianceSide::kZero) return 0.0;
    if (S.kind == CovarianceSide::kBlocks) return S.scale * (S.data[9 * a] + S.data[9 * a + 4] + S.data[9 * a + 8]);
    const int64_t m = 3 * n;
    double t = 0.0;
    for (int r = 0; r < 3; ++r) t += S.data[(3 * a + r) * m + 3 * a + r];
    return S.scale * t;
  }
  static double trace(const CovarianceSide& S, int64_t n) {
    double t = 0.0;
    for (int64_t a = 0; a < n; ++a) t += point_trace(S, n, a);
    return t;
  }

  int64_t n_;
  Lapack la_;
  CovarianceSide Vs_, Vd_;
  SplitSolver solver_;
  std::vector<double> u_, up_, tr_s_, tr_d_, q_, Y_, E_, nu_, tmp_;
};

// The normalising frame of the dense fit: centroids taken about the first point (their rounding
// is then relative to the spread) and RMS distances from them (1 where the points coincide).
inline void dense_frame(const double* x, int64_t n, double c[3], double& rms) {
  double s[3] = {0, 0, 0};
  for (int64_t a = 0; a < n; ++a)
    for (int r = 0; r < 3; ++r) s[r] += x[3 * a + r] - x[r];
  for (int r = 0; r < 3; ++r) c[r] = x[r] + s[r] / static_cast<double>(n);
  double ss = 0.0;
  for (int64_t a = 0; a < n; ++a)
    for (int r = 0; r < 3; ++r) ss += (x[3 * a + r] - c[r]) * (x[3 * a + r] - c[r]);
  rms = std::sqrt(ss / static_cast<double>(n));
  if (!(rms > 0.0)) rms = 1.0;
}

// What is wrong with one (3n, 3n) covariance, by the per-point tolerances of checks.hpp relative
// to its largest entry: a non-finite entry (row, col), entries out of [kRangeMin, kRangeMax] in
// size, asymmetry |C − Cᵀ| > kSymTol (row, col, size: the first worst pair in row-major order),
// or not positive semi-definite (an eigenvalue below −kPsdTol: the Cholesky factorization of
// C/max|C| + kPsdTol·I fails; `order` is the first leading minor that is not positive). `sym`
// (m × m) receives ½(C + Cᵀ) when it passes (all zero: kind kDefectNone, zero = true).
//
// `factor` (m × m) is scratch, and receives what the dense fit would factor when one set is exact:
// the Cholesky factor (LAPACK's 'L', column-major) of sym equilibrated by its diagonal. Where that
// succeeds with every pivot² above kPivotTol, sym is positive definite, which passes the PSD test
// without the shifted factorization (factored = true), and the fit takes this factor as its first
// one (SplitSolver::adopt): one O(N³) factorization serves the check and the fit.
struct DenseDefect {
  int kind = kDefectNone;
  int64_t row = -1, col = -1, order = 0;
  double size = 0.0;
  bool zero = false;
  bool factored = false;
};

inline DenseDefect dense_defect(const double* C, int64_t m, const Lapack& la, double* sym, double* factor) {
  DenseDefect d;
  double big = 0.0;
  for (int64_t i = 0; i < m * m; ++i) {
    if (!std::isfinite(C[i])) {
      d.kind = kDefectNonfinite;
      d.row = i / m;
      d.col = i % m;
      return d;
    }
    big = std::max(big, std::abs(C[i]));
  }
  if (big == 0.0) {
    std::fill(sym, sym + m * m, 0.0);
    d.zero = true;
    return d;
  }
  if (!(kRangeMin <= big && big <= kRangeMax)) {
    d.kind = kDefectRange;
    return d;
  }
  // asymmetry and ½(C + Cᵀ), pair by pair (i < j) in tiles, so that C's rows and columns are both
  // read from cache; ties go to the pair first in row-major order, as a row-major scan finds it
  constexpr int64_t kTile = 64;
  double worst = 0.0;
  for (int64_t I = 0; I < m; I += kTile)
    for (int64_t J = I; J < m; J += kTile)
      for (int64_t i = I; i < std::min(I + kTile, m); ++i)
        for (int64_t j = std::max(J, i); j < std::min(J + kTile, m); ++j) {
          const double a = C[i * m + j], b = C[j * m + i];
          const double asym = std::abs(a / big - b / big);
          if (asym > worst || (asym == worst && asym > 0.0 && (i < d.row || (i == d.row && j < d.col)))) {
            worst = asym;
            d.row = i;
            d.col = j;
          }
          sym[i * m + j] = sym[j * m + i] = 0.5 * (a + b);
        }
  if (worst > kSymTol) {
    d.kind = kDefectAsymmetric;
    d.size = worst;
    return d;
  }
  d.row = d.col = -1;
  std::vector<double> diag(static_cast<size_t>(m));
  if (unit_cholesky(sym, m, la, factor, diag.data())) {
    d.factored = true;
    return d;
  }
  for (int64_t i = 0; i < m; ++i)
    for (int64_t j = i; j < m; ++j) factor[i * m + j] = sym[i * m + j] / big + (i == j ? kPsdTol : 0.0);
  char lo = 'L';
  int mi = static_cast<int>(m), info = 0;
  la.potrf(&lo, &mi, factor, &mi, &info);
  if (info > 0) {
    d.kind = kDefectNotPsd;
    d.order = info;
  }
  return d;
}

// What the dense fit did: the factorizations of Σ and the sweeps of the split iteration, and
// whether it took the check's factor instead of factoring (one set exact).
struct DenseWork {
  int factorizations = 0;
  int sweeps = 0;
  bool adopted = false;
};

// Method 3 with (3N, 3N) covariances, by the LM of lm.hpp from `start` (the per-point fit with
// the diagonal blocks, in the user's frame); npar 7 (similarity) or 6 (rigid). The sides' scale is
// set here (the normalising frame). Singular Σ at the start: info.code = kSingularStart.
inline void fit_dense(const double* src, const double* dst, int64_t n, CovarianceSide Vs, CovarianceSide Vd,
                      const Start& start, int npar, int max_iter, double gtol, const Lapack& la, FitResult& res,
                      DenseWork& work) {
  double c[3], cp[3], a, b;
  dense_frame(src, n, c, a);
  dense_frame(dst, n, cp, b);
  Vs.scale = 1.0 / (a * a);
  Vd.scale = 1.0 / (b * b);
  const double s0 = npar == 6 ? 1.0 : start.s;
  double Rc[3], tau0[3];
  matvec3(start.R, c, Rc);
  for (int j = 0; j < 3; ++j) tau0[j] = (s0 * Rc[j] + start.t[j] - cp[j]) / b;
  const double sigma0 = s0 * a / b;
  DenseEvaluator eval(src, dst, n, Vs, Vd, c, a, cp, b, sigma0, la);
  LmOptions opt;
  opt.nfree = npar;
  opt.max_iter = max_iter;
  opt.gtol = gtol;
  LmState st;
  lm_minimise(eval, start.R, tau0, sigma0, opt, st);
  work.factorizations = eval.solver().factorizations();
  work.sweeps = eval.solver().sweeps();
  work.adopted = eval.solver().adopted();
  res.info.iterations = st.iterations;
  res.info.status = st.status;
  res.info.nbad = st.acc[acc::NBAD];
  if (st.status == kSingularWeight && st.iterations == 0) {
    res.info.code = kSingularStart;
    return;
  }
  to_user_frame(st, c, cp, a, b, npar, -1, res);
}

}  // namespace sim3fit
