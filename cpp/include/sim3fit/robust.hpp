// LO-RANSAC for dst ≈ s·R·src + t in which every point is judged in its own metric
// (docs/outliers.md): a point is an inlier of (R, t, s) when
//   m_α = e_αᵀ W_α(s, R) e_α ≤ ε²·c,   e_α = r'_α − sRr_α − t, W_α of (8), c = χ²₃(p),
// i.e. when its residual lies inside the p-ellipsoid of its own covariance ε²W_α⁻¹.
//
// Hypotheses come from Method 1 (§6) on 3 random points; each new best, and each near-best one,
// is locally optimised by the ML fit (Method 3, fit.hpp) on its inliers, repeated while the inlier
// set changes (LO-RANSAC, Chum, Matas & Kittler 2003). With ε known the score is MSAC's
// Σ min(m_α, ε²c) (Torr & Zisserman 2000) and the number of trials adapts to the best inlier count
// (the probability that 3 points drawn without replacement are all inliers) for the requested
// confidence. With ε unknown a scale phase scores by the κ-quantile of m_α over the points outside
// the sample (least quantile of squares, scale free) for the trials an inlier ratio κ needs, ε
// comes from its best model (robust_scale), and the known-ε sampling follows (fit_robust). The
// final model is the ML fit on the inliers, refined until the inliers of the fit are the points it
// was fitted to; there the test reads the blunder statistic T_α = e_αᵀQ_α⁻¹e_α of the fit
// (diagnostics.hpp: Q_α = W_α⁻¹ ∓ A_αH⁻¹A_αᵀ, the points outside the fit as points left out),
// which is e_αᵀW_αe_α corrected for the share of the point the fit absorbs, so that the result
// does not depend on the side a point starts on.
//
// Random numbers: xoshiro256** (Blackman & Vigna) seeded by splitmix64, integers below n by
// rejection: the same trials for a seed on every platform and compiler.
#pragma once

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <initializer_list>
#include <limits>
#include <optional>
#include <utility>
#include <vector>

#include "diagnostics.hpp"
#include "fit.hpp"

namespace sim3fit {

// xoshiro256** seeded by splitmix64 of the seed.
class Xoshiro256 {
 public:
  explicit Xoshiro256(uint64_t seed) {
    uint64_t x = seed;
    for (uint64_t& w : s_) {  // splitmix64
      x += 0x9E3779B97F4A7C15ull;
      uint64_t z = x;
      z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
      z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
      w = z ^ (z >> 31);
    }
  }
  uint64_t next() {
    const uint64_t result = rotl(s_[1] * 5, 7) * 9;
    const uint64_t t = s_[1] << 17;
    s_[2] ^= s_[0];
    s_[3] ^= s_[1];
    s_[1] ^= s_[2];
    s_[0] ^= s_[3];
    s_[2] ^= t;
    s_[3] = rotl(s_[3], 45);
    return result;
  }
  // Uniform in [0, n), n ≥ 1: draws below 2⁶⁴ mod n are rejected, so that every value is equally likely.
  uint64_t below(uint64_t n) {
    const uint64_t reject = (0 - n) % n;
    uint64_t x = next();
    while (x < reject) x = next();
    return x % n;
  }

 private:
  static uint64_t rotl(uint64_t x, int k) { return (x << k) | (x >> (64 - k)); }
  uint64_t s_[4];
};

struct RobustOptions {
  int npar = 7;                  // 7: similarity; 6: rigid (s = 1)
  double noise_level = 0.0;      // ε > 0 known; 0: estimated
  double chi2 = 16.266236196238; // c = χ²₃(p) (p = 0.999)
  double confidence = 0.999;
  int64_t max_trials = 10000;
  int64_t min_trials = 0;
  double min_inlier_ratio = 0.0; // κ (ε unknown): sets of fewer points are not scored, and the
                                 // scale phase draws at least the trials an inlier ratio κ needs
  uint64_t seed = 0;
  int max_iter = 100;            // LM iterations of every ML fit
  double lo_gtol = 1e-8;         // Newton-decrement tolerance of the local optimisations
  int lo_steps = 8;              // refits per local optimisation
  int final_steps = 20;          // refits of the final model
};

enum RobustStop : int {
  kStopConfidence = 0,  // enough trials for the confidence at the best inlier count
  kStopMaxTrials = 1,   // max_trials reached first
  kStopNoModel = 2,     // every sample was degenerate (collinear or coincident points)
  kStopFewInliers = 3,  // the best model has fewer than 3 inliers: nothing to fit
};

struct RobustResult {
  std::vector<uint8_t> inlier;  // the points of the final fit
  int64_t n_inliers = 0;
  int64_t trials = 0;
  int64_t local_optimisations = 0;
  int stop = kStopMaxTrials;
  double noise_level = 0.0;     // ε of the inlier test (given, or estimated from the final model)
  int refinements = 0;          // refits of the final model
  bool refinement_converged = false;  // the final fit's inliers are the points it was fitted to
  FitResult fit;                // the ML fit on the inliers (Method 3 from Method 1, as fit_ml)
  // ε unknown: the scale phase's best log NFA, and the best of a local optimum of another
  // structure (inf: none) — the evidence that one inlier structure stands out
  double log_nfa = std::numeric_limits<double>::quiet_NaN();
  double rival_log_nfa = std::numeric_limits<double>::infinity();
  int scale_splits = 0;  // ML fits on an inner population (two_scales) before ε was taken
  // 2·log LR of two populations against one in the final inliers' sizes (two_scales; 0: not
  // computed, with ε known, κ given or fewer than kSplitMinSizes inliers)
  double split_statistic = 0.0;
  // ε unknown, the default: the tightness test of a second opinion (kSecondOpinion…) — how much
  // better the tightest structure's own model fits its points than the final model does, in the
  // final model's ε² (0: not run) — and whether the fit was redone from that structure
  double tighter_statistic = 0.0;
  bool tighter_adopted = false;
};

namespace robust_detail {

// The points about their centroids (structure of arrays) and the upper triangles of their
// covariances (00 01 02 11 12 22): what the inlier test reads for every hypothesis.
struct Packed {
  int64_t n = 0;
  double c[3] = {0, 0, 0}, cp[3] = {0, 0, 0};
  std::vector<double> buf;  // u (3n), v (3n), Vs (6n), Vd (6n), by component
  const double* u(int k) const { return buf.data() + k * n; }
  const double* v(int k) const { return buf.data() + (3 + k) * n; }
  const double* vs(int k) const { return buf.data() + (6 + k) * n; }
  const double* vd(int k) const { return buf.data() + (12 + k) * n; }
};

inline Packed pack(const Problem& p) {
  Packed d;
  d.n = p.n;
  d.buf.assign(static_cast<size_t>(18 * p.n), 0.0);
  double su[3] = {0, 0, 0}, sv[3] = {0, 0, 0};
  for (int64_t i = 0; i < p.n; ++i)  // about the first point, as the core's centroids
    for (int k = 0; k < 3; ++k) {
      su[k] += p.src[3 * i + k] - p.src[k];
      sv[k] += p.dst[3 * i + k] - p.dst[k];
    }
  for (int k = 0; k < 3; ++k) {
    d.c[k] = p.src[k] + su[k] / p.n;
    d.cp[k] = p.dst[k] + sv[k] / p.n;
  }
  static const int upper[6] = {0, 1, 2, 4, 5, 8};
  for (int64_t i = 0; i < p.n; ++i) {
    for (int k = 0; k < 3; ++k) {
      d.buf[k * p.n + i] = p.src[3 * i + k] - d.c[k];
      d.buf[(3 + k) * p.n + i] = p.dst[3 * i + k] - d.cp[k];
    }
    for (int k = 0; k < 6; ++k) {
      d.buf[(6 + k) * p.n + i] = p.Vs[i * p.vs_stride + upper[k]];
      d.buf[(12 + k) * p.n + i] = p.Vd[i * p.vd_stride + upper[k]];
    }
  }
  return d;
}

// A hypothesis in the centred coordinates: v = s·R·u + tau (t = tau − sRc + c').
struct Model {
  double R[3][3];
  double tau[3];
  double s;
};

inline void to_user(const Packed& d, const Model& m, double R[3][3], double t[3], double& s) {
  mat3_copy(m.R, R);
  double Rc[3];
  matvec3(m.R, d.c, Rc);
  for (int k = 0; k < 3; ++k) t[k] = m.tau[k] - m.s * Rc[k] + d.cp[k];
  s = m.s;
}

inline Model from_user(const Packed& d, const double R[3][3], const double t[3], double s) {
  Model m;
  mat3_copy(R, m.R);
  double Rc[3];
  matvec3(R, d.c, Rc);
  for (int k = 0; k < 3; ++k) m.tau[k] = t[k] + s * Rc[k] - d.cp[k];
  m.s = s;
  return m;
}

// m_α = e_αᵀ W_α e_α of every point under a model (inf where W_α is singular), and with logdet
// also log det M_α (M_α = W_α⁻¹, what the a-contrario score needs). One branch-free pass,
// vectorised over the points; W_α by the unit-trace cofactor inverse of cost.hpp.
template <bool kLogDet>
inline void sizes_pass(const Packed& d, const Model& m, double* out, double* logdet) {
  const double r00 = m.R[0][0], r01 = m.R[0][1], r02 = m.R[0][2];
  const double r10 = m.R[1][0], r11 = m.R[1][1], r12 = m.R[1][2];
  const double r20 = m.R[2][0], r21 = m.R[2][1], r22 = m.R[2][2];
  const double s = m.s, s2 = m.s * m.s, t0 = m.tau[0], t1 = m.tau[1], t2 = m.tau[2];
  const double *ux = d.u(0), *uy = d.u(1), *uz = d.u(2), *vx = d.v(0), *vy = d.v(1), *vz = d.v(2);
  const double *c00 = d.vs(0), *c01 = d.vs(1), *c02 = d.vs(2), *c11 = d.vs(3), *c12 = d.vs(4), *c22 = d.vs(5);
  const double *d00 = d.vd(0), *d01 = d.vd(1), *d02 = d.vd(2), *d11 = d.vd(3), *d12 = d.vd(4), *d22 = d.vd(5);
  const double inf = std::numeric_limits<double>::infinity();
  const int64_t n = d.n;
#pragma omp simd
  for (int64_t i = 0; i < n; ++i) {
    const double qx = r00 * ux[i] + r01 * uy[i] + r02 * uz[i];
    const double qy = r10 * ux[i] + r11 * uy[i] + r12 * uz[i];
    const double qz = r20 * ux[i] + r21 * uy[i] + r22 * uz[i];
    const double ex = vx[i] - s * qx - t0, ey = vy[i] - s * qy - t1, ez = vz[i] - s * qz - t2;
    const double a00 = r00 * c00[i] + r01 * c01[i] + r02 * c02[i];
    const double a01 = r00 * c01[i] + r01 * c11[i] + r02 * c12[i];
    const double a02 = r00 * c02[i] + r01 * c12[i] + r02 * c22[i];
    const double a10 = r10 * c00[i] + r11 * c01[i] + r12 * c02[i];
    const double a11 = r10 * c01[i] + r11 * c11[i] + r12 * c12[i];
    const double a12 = r10 * c02[i] + r11 * c12[i] + r12 * c22[i];
    const double a20 = r20 * c00[i] + r21 * c01[i] + r22 * c02[i];
    const double a21 = r20 * c01[i] + r21 * c11[i] + r22 * c12[i];
    const double a22 = r20 * c02[i] + r21 * c12[i] + r22 * c22[i];
    const double m00 = s2 * (a00 * r00 + a01 * r01 + a02 * r02) + d00[i];
    const double m01 = s2 * (a00 * r10 + a01 * r11 + a02 * r12) + d01[i];
    const double m02 = s2 * (a00 * r20 + a01 * r21 + a02 * r22) + d02[i];
    const double m11 = s2 * (a10 * r10 + a11 * r11 + a12 * r12) + d11[i];
    const double m12 = s2 * (a10 * r20 + a11 * r21 + a12 * r22) + d12[i];
    const double m22 = s2 * (a20 * r20 + a21 * r21 + a22 * r22) + d22[i];
    const SymCofactors K = sym3_cofactors(m00, m01, m02, m11, m12, m22);
    const double quad = ex * (K.k00 * ex + K.k01 * ey + K.k02 * ez) + ey * (K.k01 * ex + K.k11 * ey + K.k12 * ez) +
                        ez * (K.k02 * ex + K.k12 * ey + K.k22 * ez);
    out[i] = K.ok ? K.fs * quad / K.det : inf;
    if constexpr (kLogDet) logdet[i] = K.ok ? std::log(K.det) - 3.0 * std::log(K.fs) : inf;  // det M = det/fs³
  }
}

inline void mahalanobis_sizes(const Packed& d, const Model& m, double* out, double* logdet = nullptr) {
  if (logdet)
    sizes_pass<true>(d, m, out, logdet);
  else
    sizes_pass<false>(d, m, out, nullptr);
}

// Method 1 (§6: centroids, RMS scale, SVD rotation) on three points; false when they are
// (nearly) collinear, so that the rotation about their line is not determined.
inline bool minimal_model(const Packed& d, const int64_t idx[3], int npar, Model& m) {
  double x[3][3], y[3][3], cx[3] = {0, 0, 0}, cy[3] = {0, 0, 0};
  for (int j = 0; j < 3; ++j)
    for (int k = 0; k < 3; ++k) {
      x[j][k] = d.u(k)[idx[j]];
      y[j][k] = d.v(k)[idx[j]];
      cx[k] += x[j][k] / 3.0;
      cy[k] += y[j][k] / 3.0;
    }
  double a2 = 0, b2 = 0, K[3][3] = {};
  for (int j = 0; j < 3; ++j) {
    for (int k = 0; k < 3; ++k) {
      x[j][k] -= cx[k];
      y[j][k] -= cy[k];
      a2 += x[j][k] * x[j][k];
      b2 += y[j][k] * y[j][k];
    }
    for (int r = 0; r < 3; ++r)
      for (int c = 0; c < 3; ++c) K[r][c] += y[j][r] * x[j][c];
  }
  // twice the triangles' areas against their sizes: sin² of an angle of the triangle
  for (const auto* pts : {&x, &y}) {
    const double* p0 = (*pts)[0];
    const double* p1 = (*pts)[1];
    const double* p2 = (*pts)[2];
    const double e1[3] = {p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2]};
    const double e2[3] = {p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2]};
    const double cr[3] = {e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]};
    const double area2 = cr[0] * cr[0] + cr[1] * cr[1] + cr[2] * cr[2];
    const double l1 = e1[0] * e1[0] + e1[1] * e1[1] + e1[2] * e1[2], l2 = e2[0] * e2[0] + e2[1] * e2[1] + e2[2] * e2[2];
    if (!(area2 > 1e-12 * l1 * l2)) return false;
  }
  const double ab = std::sqrt(a2 * b2);
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) K[r][c] /= ab;
  double U[3][3], sv[3], Vt[3][3];
  svd3(K, U, sv, Vt);
  if (det3(U) * det3(Vt) < 0)
    for (int j = 0; j < 3; ++j) U[j][2] = -U[j][2];
  matmul3(U, Vt, m.R);
  m.s = npar == 6 ? 1.0 : std::sqrt(b2 / a2);
  double Rc[3];
  matvec3(m.R, cx, Rc);
  for (int k = 0; k < 3; ++k) m.tau[k] = cy[k] - m.s * Rc[k];
  return std::isfinite(m.s) && m.s > 0;
}

// ε² by the fixed point ε² = mean{m : m ≤ ε²c} / E[χ²₃ | χ²₃ ≤ c] (g), started from below at
// ε² = (k-th smallest m)/c: it rises through the smallest sizes and stops at the first gap wider
// than the threshold. What a local optimisation from a 3-point hypothesis needs: a compact core of
// its best points to refit (the set then grows with the refits), never the spread sizes of a poor
// model, through which the growing set of robust_scale would run into the outliers.
inline double core_scale(const double* m, int64_t n, int64_t k, double c, double g, std::vector<double>& work) {
  work.assign(m, m + n);
  std::nth_element(work.begin(), work.begin() + (k - 1), work.end());
  double eps2 = work[static_cast<size_t>(k - 1)] / c;
  int64_t previous = -1;
  for (int it = 0; it < 200; ++it) {
    const double thr = c * eps2;
    double sum = 0.0;
    int64_t count = 0;
    for (int64_t i = 0; i < n; ++i)
      if (m[i] <= thr) {
        sum += m[i];
        ++count;
      }
    if (count == previous || count == 0) break;  // the same set: eps2 is its fixed point
    previous = count;
    eps2 = sum / (static_cast<double>(count) * g);
  }
  return eps2;
}

// E[χ²₃ | χ²₃ ≤ y] = 3·F₅(y)/F₃(y) (x·f₃(x) = 3·f₅(x)), with F₃(y) = erf(√(y/2)) − √(2y/π)·e^(−y/2)
// and F₅(y) = F₃(y) − (y/2)^(3/2)·e^(−y/2)/Γ(5/2); 3y/5·(1 − 2y/35) below 1e-3, where F₃ cancels.
inline double chi2_3_truncated_mean(double y) {
  if (!(y > 0.0)) return 0.0;
  if (y < 1e-3) return 0.6 * y * (1.0 - y * (2.0 / 35.0));
  const double h = 0.5 * y, r = std::sqrt(h), e = std::exp(-h);
  const double sqrt_pi = 1.7724538509055160273;
  const double F3 = std::erf(r) - 2.0 * r * e / sqrt_pi;
  const double F5 = F3 - h * r * e / (0.75 * sqrt_pi);
  return 3.0 * F5 / F3;
}

// F₃(y), the χ²₃ distribution function, and its inverse (Newton's method on F₃, whose density is
// f₃(y) = √(y/(2π))·e^(−y/2)), to 1e-12 relative.
inline double chi2_3_cdf(double y) {
  if (!(y > 0.0)) return 0.0;
  const double h = 0.5 * y, r = std::sqrt(h);
  return std::erf(r) - 2.0 * r * std::exp(-h) / 1.7724538509055160273;
}
inline double chi2_3_quantile(double q) {
  if (!(q > 0.0)) return 0.0;
  double y = q < 0.5 ? std::pow(q * 7.5198842637, 2.0 / 3.0) : 2.366 - 2.0 * std::log1p(-q) * (q > 0.9);  // start
  for (int it = 0; it < 100; ++it) {
    const double f = std::sqrt(y / (2.0 * 3.14159265358979323846)) * std::exp(-0.5 * y);
    const double step = (chi2_3_cdf(y) - q) / f;
    const double yn = std::max(y - step, 0.5 * y);
    const bool done = std::abs(yn - y) <= 1e-12 * y;
    y = yn;
    if (done) break;
  }
  return y;
}

// ε² of the inliers from the sizes m (ε²·χ²₃ for inliers) of a model, by growing the set of the
// j smallest (after Bab-Hadiashar & Suter's MSSE): each set's scale ε_j² solves
// mean(m_(1..j)) = ε_j²·E[χ²₃ | χ²₃ ≤ m_(j)/ε_j²] (the j smallest are a χ²₃ sample truncated at
// the j-th), which is consistent for any j as long as the set holds inliers only, and the set
// stops growing at the first size beyond ε_j²·c. Starts at the k smallest. Consistent at any
// inlier ratio above k/n; a gap between the inliers' sizes (a chance sub-cluster of good points)
// does not stop it, since ε_j is not biased low by the set's own truncation; it stops short of
// blunders beyond the p-ellipsoid. The scale of the set found is then polished at the threshold.
inline double robust_scale(const double* m, int64_t n, int64_t k, double c, std::vector<double>& work) {
  work.clear();
  for (int64_t i = 0; i < n; ++i)
    if (std::isfinite(m[i])) work.push_back(m[i]);
  const int64_t nf = static_cast<int64_t>(work.size());
  if (nf == 0) return 0.0;
  std::sort(work.begin(), work.end());
  const int64_t j0 = std::min<int64_t>(std::max<int64_t>(k, 3), nf);
  double sum = 0.0;
  for (int64_t i = 0; i < j0 - 1; ++i) sum += work[static_cast<size_t>(i)];
  double x = 0.0;
  for (int64_t j = j0; j <= nf; ++j) {
    sum += work[static_cast<size_t>(j - 1)];
    const double mean = sum / static_cast<double>(j), top = work[static_cast<size_t>(j - 1)];
    if (top > 0.0) {
      if (!(x > 0.0)) x = mean / 3.0;
      // the j smallest of nf sizes reach at least the j/(nf + 1) quantile of the inliers' χ²₃
      // (there are at most nf inliers): a bound on the truncation level top/x that keeps a
      // small, flat set from claiming an unbounded scale
      const double x_max = top / chi2_3_quantile(double(j) / double(nf + 1));
      for (int it = 0; it < 100; ++it) {  // x ← mean / g(top/x): a contraction near the root
        const double xn = std::min(mean / chi2_3_truncated_mean(top / x), x_max);
        const bool done = std::abs(xn - x) <= 1e-13 * xn;
        x = xn;
        if (done) break;
      }
    }
    if (j == nf || work[static_cast<size_t>(j)] > c * x) break;
  }
  // The set found, its scale polished as that of a χ²₃ sample truncated at the threshold ε²c
  // itself (not at the set's largest size, which biases ε up when the set is all the inliers):
  // the fixed point ε² = mean{m ≤ ε²c} / E[χ²₃ | χ²₃ ≤ c], from the set's own ε_j.
  const double g = chi2_3_truncated_mean(c);
  int64_t previous = -1;
  for (int it = 0; it < 100; ++it) {
    const auto end = std::upper_bound(work.begin(), work.end(), c * x);
    const int64_t count = end - work.begin();
    if (count == previous || count == 0) break;
    previous = count;
    double total = 0.0;
    for (auto v = work.begin(); v != end; ++v) total += *v;
    x = total / (static_cast<double>(count) * g);
  }
  return x;
}

// The trials that find an all-inlier sample with probability `confidence` when n_in of n points are inliers.
inline int64_t needed_trials(int64_t n_in, int64_t n, double confidence, int64_t cap) {
  if (n_in >= n) return 0;
  if (n_in < 3) return cap;
  const double p = (double(n_in) / n) * (double(n_in - 1) / (n - 1)) * (double(n_in - 2) / (n - 2));
  const double k = std::ceil(std::log1p(-confidence) / std::log1p(-p));
  return !(k < double(cap)) ? cap : static_cast<int64_t>(k);
}

// The a-contrario score of a hypothesis when ε is unknown (after Moisan & Stival's ORSA, 2004,
// and Moulon, Monasse & Marlet's AC-RANSAC, 2012), in each point's own metric. Background: a
// point of no structure has its dst anywhere in the box B of the data (the dst points' principal
// box, each side at least kMinBoxSide of the longest), so that its size under a hypothesis is at
// most δ with probability α_α(δ) = (4π/3)·δ^{3/2}·sqrt(det M_α)/V, the volume of its δ-ellipsoid
// against B's. For the k points of smallest size at δ = the k-th size,
//   NFA(k) = (n − 3)·C(n, k)·C(k, 3)·Π_{j=4..k} α_(j)(δ)
// (the three smallest stand for the sample) bounds the expected number of so concentrated sets
// among n background points; the score is min_k log NFA (< 0: meaningful). It is scale free (ε
// scales δ and det M inversely), so the inlier set and its scale come out together; a blunder
// close to its point is part of the structure it finds (docs/outliers.md), which is why the
// inlier threshold is then estimated from the best model's smallest sizes (robust_scale).
constexpr double kMinBoxSide = 1e-2;

struct Contrario {
  double log_nfa = std::numeric_limits<double>::infinity();
  int64_t k = 0;       // the points of the set (the three of the sample included)
  double delta = 0.0;  // its largest size
  // The largest gain per point that a set could have under this hypothesis: −log α of a point of
  // the set's mean det M_α at the set's fourth smallest size (what bounds the size of a rival set
  // that could score better, for the stopping rule of the scale phase)
  double point_gain = 0.0;
};

class ContrarioScore {
 public:
  ContrarioScore(const Packed& d, int64_t k_min) : k_min_(std::max<int64_t>(k_min, 4)) {
    double S[3][3] = {};
    for (int64_t i = 0; i < d.n; ++i)
      for (int a = 0; a < 3; ++a)
        for (int b = 0; b < 3; ++b) S[a][b] += d.v(a)[i] * d.v(b)[i];
    double w[3], E[3][3];
    eigh3(S, w, E);
    double side[3];
    for (int a = 0; a < 3; ++a) {
      double lo = 0.0, hi = 0.0;
      for (int64_t i = 0; i < d.n; ++i) {
        const double x = E[0][a] * d.v(0)[i] + E[1][a] * d.v(1)[i] + E[2][a] * d.v(2)[i];
        lo = std::min(lo, x);
        hi = std::max(hi, x);
      }
      side[a] = hi - lo;
    }
    const double longest = std::max({side[0], side[1], side[2]});
    log_volume_ = 0.0;
    for (double x : side) log_volume_ += longest > 0.0 ? std::log(std::max(x, kMinBoxSide * longest)) : 0.0;
    log_factorial_.assign(static_cast<size_t>(d.n + 1), 0.0);
    for (int64_t i = 2; i <= d.n; ++i)
      log_factorial_[static_cast<size_t>(i)] = log_factorial_[static_cast<size_t>(i - 1)] + std::log(double(i));
  }

  double log_volume() const { return log_volume_; }

  // The score of sizes m with log det M_α in logdet (n points; infinite sizes are left out).
  Contrario operator()(const double* m, const double* logdet, int64_t n) {
    order_.clear();
    for (int64_t i = 0; i < n; ++i)
      if (std::isfinite(m[i]) && std::isfinite(logdet[i])) order_.emplace_back(m[i], logdet[i]);
    const int64_t nf = static_cast<int64_t>(order_.size());
    Contrario best;
    if (nf < k_min_) return best;
    std::sort(order_.begin(), order_.end());
    const double log_ball = std::log(4.0 * 3.14159265358979323846 / 3.0) - log_volume_;
    const double* lf = log_factorial_.data();
    const double head = std::log(double(nf - 3)) + lf[nf] - lf[3];
    double half_logdets = 0.0;
    for (int64_t k = 4; k <= nf; ++k) {
      const auto& [size, ld] = order_[static_cast<size_t>(k - 1)];
      half_logdets += 0.5 * ld;
      if (k < k_min_) continue;
      const double delta = std::max(size, std::numeric_limits<double>::min());
      // log C(nf, k) + log C(k, 3) = lf[nf] − lf[nf − k] − lf[3] − lf[k − 3]
      const double log_nfa = head - lf[nf - k] - lf[k - 3] + half_logdets +
                             double(k - 3) * (log_ball + 1.5 * std::log(delta));
      if (log_nfa < best.log_nfa) best = Contrario{log_nfa, k, size, half_logdets / double(k - 3)};
    }
    if (best.k > 0)  // point_gain held the mean ½ log det M_α of the set
      best.point_gain = -(log_ball + 1.5 * std::log(std::max(order_[3].first, std::numeric_limits<double>::min())) +
                          best.point_gain);
    return best;
  }

 private:
  int64_t k_min_;
  double log_volume_ = 0.0;
  std::vector<double> log_factorial_;
  std::vector<std::pair<double, double>> order_;
};

// Two scales in one set of sizes (ε unknown). The a-contrario score finds a structure against a
// uniform background, and a blunder close to its point is part of it: with many blunders of
// 10–100σ, "every point an inlier at a large ε" is the more meaningful structure, and its
// growing set of smallest sizes runs through the blunders. What tells the inliers apart is the
// shape of their sizes: one ε²χ²₃ population. The test: the likelihood of a mixture of two
// scaled χ²₃ populations (EM from three starts) against one; a split counts when 2·log LR
// exceeds kSplitRatioTest and the scales differ by kSplitScales (on pure χ²₃ samples of 20–1000
// 2·log LR stayed below 14 in 300 draws each, docs/outliers.md), and the inner population's points
// (responsibility > ½) are the next set to fit.
constexpr double kSplitRatioTest = 16.0;
constexpr double kSplitScales = 4.0;  // ε₂²/ε₁²
constexpr int kSplitRounds = 10;
constexpr int kSplitIterations = 200;

inline double log_chi2_3(double y, double scale) {  // the density of y when y/scale is χ²₃
  const double x = std::max(y / scale, std::numeric_limits<double>::min());
  return 0.5 * std::log(x) - 0.5 * x - 0.91893853320467274178 - std::log(scale);
}

// The final inlier set is reported as not one population when 2·log LR exceeds this (the 99.9 %
// quantile on pure χ²₃ samples of 20–1000 sizes is 10–12.5; docs/outliers.md has the rates).
constexpr double kSplitWarn = 10.0;

// The second opinion (ε unknown, the default): when the final inliers are at least
// kSecondOpinionShare of the points, the κ-quantile search at κ = kSecondOpinionKappa looks for a
// tighter structure, with kSecondOpinionFactor × the trials taken so far (at least
// kSecondOpinionMin); its structure replaces the result when it has an ε² kSplitScales times
// smaller, at least kTighterMin points, and the tightness test (Ransac::tighter) exceeds
// kTighterTest (χ²₇'s 1 − 5e-6 quantile is 40): the result's model misses those points.
constexpr double kSecondOpinionShare = 0.8;
constexpr double kSecondOpinionKappa = 0.05;
constexpr int64_t kSecondOpinionFactor = 4;
constexpr int64_t kSecondOpinionMin = 100;
constexpr double kTighterTest = 40.0;
constexpr int64_t kTighterMin = 8;
constexpr int64_t kSplitMinSizes = 8;

// True when the sizes y (n ≥ kSplitMinSizes) are two populations; inner[i] then says which are
// the smaller. statistic receives 2·log LR (0 with fewer sizes).
inline bool two_scales(const std::vector<double>& y, std::vector<uint8_t>& inner, double* statistic = nullptr) {
  const int64_t n = static_cast<int64_t>(y.size());
  if (statistic) *statistic = 0.0;
  if (n < kSplitMinSizes) return false;
  std::vector<double> sorted(y);
  std::sort(sorted.begin(), sorted.end());
  double total = 0.0;
  for (double v : y) total += v;
  const double one = total / (3.0 * double(n));
  if (!(one > 0.0)) return false;
  double ll1 = 0.0;
  for (double v : y) ll1 += log_chi2_3(v, one);
  double best_lr = 0.0, best_s1 = 0.0, best_s2 = 0.0, best_pi = 0.0;
  // log_chi2_3(v, s) = ½·log v − 1.5·log s − v/(2s) − ½·log 2π: log v once per size, and per EM
  // step one exp and one log1p per size (the responsibility and the log-sum-exp from one
  // difference), not six transcendental functions
  std::vector<double> half_log(static_cast<size_t>(n));
  for (int64_t i = 0; i < n; ++i)
    half_log[static_cast<size_t>(i)] = 0.5 * std::log(std::max(y[static_cast<size_t>(i)], std::numeric_limits<double>::min()));
  constexpr double kHalfLog2Pi = 0.91893853320467274178;
  for (double q : {0.1, 0.25, 0.5}) {
    const int64_t k = std::max<int64_t>(2, static_cast<int64_t>(q * double(n)));
    double lo = 0.0, hi = 0.0;
    for (int64_t i = 0; i < n; ++i) (i < k ? lo : hi) += sorted[static_cast<size_t>(i)];
    double s1 = std::max(lo / (3.0 * double(k)), std::numeric_limits<double>::min());
    double s2 = std::max(hi / (3.0 * double(n - k)), std::numeric_limits<double>::min());
    double pi = double(k) / double(n), ll = -std::numeric_limits<double>::infinity();
    for (int it = 0; it < kSplitIterations; ++it) {  // EM (the statistic needs a few digits)
      const double ka = std::log(pi) - 1.5 * std::log(s1) - kHalfLog2Pi;
      const double kb = std::log1p(-pi) - 1.5 * std::log(s2) - kHalfLog2Pi;
      const double h1 = 0.5 / s1, h2 = 0.5 / s2;
      double r_sum = 0.0, ry = 0.0, qy = 0.0, ll_new = 0.0;
      for (int64_t i = 0; i < n; ++i) {
        const double v = y[static_cast<size_t>(i)], hl = half_log[static_cast<size_t>(i)];
        const double a = ka + hl - h1 * v, b = kb + hl - h2 * v;
        const double d = a - b, e = std::exp(-std::abs(d));
        const double r = d >= 0.0 ? 1.0 / (1.0 + e) : e / (1.0 + e);
        r_sum += r;
        ry += r * v;
        qy += (1.0 - r) * v;
        ll_new += std::max(a, b) + std::log1p(e);
      }
      pi = std::min(std::max(r_sum / double(n), 1e-12), 1.0 - 1e-12);
      s1 = std::max(ry / (3.0 * std::max(r_sum, 1e-300)), std::numeric_limits<double>::min());
      s2 = std::max(qy / (3.0 * std::max(double(n) - r_sum, 1e-300)), std::numeric_limits<double>::min());
      const bool done = std::abs(ll_new - ll) <= 1e-3;  // of a log likelihood
      ll = ll_new;
      if (done) break;
    }
    const double lr = 2.0 * (ll - ll1);
    if (s1 > s2) {
      std::swap(s1, s2);
      pi = 1.0 - pi;
    }
    if (lr > best_lr) {
      best_lr = lr;
      best_s1 = s1;
      best_s2 = s2;
      best_pi = pi;
    }
  }
  if (statistic) *statistic = best_lr;
  if (!(best_lr > kSplitRatioTest && best_s2 > kSplitScales * best_s1)) return false;
  inner.assign(static_cast<size_t>(n), 0);
  for (int64_t i = 0; i < n; ++i) {
    const double v = y[static_cast<size_t>(i)];
    inner[static_cast<size_t>(i)] = std::log(best_pi) + log_chi2_3(v, best_s1) > std::log1p(-best_pi) + log_chi2_3(v, best_s2);
  }
  return true;
}

// The k-th smallest (1-based) of values (copied into work).
inline double kth_smallest(const double* values, int64_t n, int64_t k, std::vector<double>& work) {
  work.assign(values, values + n);
  std::nth_element(work.begin(), work.begin() + (k - 1), work.end());
  return work[static_cast<size_t>(k - 1)];
}

// The rows with mask[i] != 0 of p, gathered (covariances shared by all points stay shared).
struct Gathered {
  std::vector<double> src, dst, Vs, Vd;
  Problem problem(const Problem& p) const {
    return Problem{src.data(), dst.data(), p.vs_stride ? Vs.data() : p.Vs, p.vd_stride ? Vd.data() : p.Vd,
                   static_cast<int64_t>(src.size() / 3), p.vs_stride, p.vd_stride};
  }
};

inline void gather(const Problem& p, const std::vector<uint8_t>& mask, Gathered& g) {
  g.src.clear();
  g.dst.clear();
  g.Vs.clear();
  g.Vd.clear();
  for (int64_t i = 0; i < p.n; ++i) {
    if (!mask[static_cast<size_t>(i)]) continue;
    g.src.insert(g.src.end(), p.src + 3 * i, p.src + 3 * i + 3);
    g.dst.insert(g.dst.end(), p.dst + 3 * i, p.dst + 3 * i + 3);
    if (p.vs_stride) g.Vs.insert(g.Vs.end(), p.Vs + 9 * i, p.Vs + 9 * i + 9);
    if (p.vd_stride) g.Vd.insert(g.Vd.end(), p.Vd + 9 * i, p.Vd + 9 * i + 9);
  }
}

// With the quantile score, hypotheses within this factor of the best are locally optimised too.
constexpr double kNearBest = 2.0;
// With the a-contrario score, hypotheses with at least this share of the best's log NFA (both
// meaningful) are locally optimised too.
constexpr double kNearBestShare = 0.5;
// Local optima of the scale phase that share less than this fraction of the smaller inlier set
// are different structures (the rival of RobustResult).
constexpr double kDistinctOverlap = 0.5;
constexpr size_t kMaxOptima = 16;

// The state of one robust fit: the data, its options and the work buffers.
class Ransac {
 public:
  // known: the inlier test's ε² is eps2 and hypotheses are scored by MSAC; otherwise by their
  // a-contrario log NFA, and ε is estimated from each best.
  Ransac(const Problem& p, const RobustOptions& opt, bool known, double eps2)
      : p_(p), opt_(opt), d_(pack(p)), m_(static_cast<size_t>(p.n)), best_m_(static_cast<size_t>(p.n)),
        mask_(static_cast<size_t>(p.n)), previous_(static_cast<size_t>(p.n)), known_(known), eps2_known_(eps2) {
    // κ given: the κ-quantile score, whose scale estimates start from the κ(n − 3) smallest sizes;
    // otherwise the a-contrario score (its background and log det M_α only where it scores), and
    // they start from the 4 smallest (the sample and one)
    quantile_ = opt.min_inlier_ratio > 0.0;
    if (quantile_) {
      k_ = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(opt.min_inlier_ratio * double(p.n - 3))));
      k_ = std::min<int64_t>(k_, std::max<int64_t>(p.n - 3, 1));
    } else {
      k_ = std::min<int64_t>(4, p.n);
      if (!known) {
        contrario_.emplace(d_, 4);
        logdet_.resize(static_cast<size_t>(p.n));
      }
    }
  }

  // Draws up to `cap` samples; with `adaptive`, stops once an all-inlier sample has been drawn
  // with the requested confidence at the best inlier count (and min_trials were drawn). Every new
  // best is locally optimised.
  // Returns the number of samples drawn.
  int64_t sample(Xoshiro256& rng, int64_t cap, bool adaptive, int64_t min_trials, int64_t& local_optimisations) {
    const int64_t n = p_.n;
    int64_t trials = 0;
    while (trials < cap) {
      if (adaptive && have_best_ && trials >= needed_ && trials >= min_trials) break;
      ++trials;
      int64_t idx[3];
      idx[0] = static_cast<int64_t>(rng.below(static_cast<uint64_t>(n)));
      do idx[1] = static_cast<int64_t>(rng.below(static_cast<uint64_t>(n))); while (idx[1] == idx[0]);
      do idx[2] = static_cast<int64_t>(rng.below(static_cast<uint64_t>(n))); while (idx[2] == idx[0] || idx[2] == idx[1]);
      Model h;
      if (!minimal_model(d_, idx, opt_.npar, h)) continue;
      sizes_of(h);
      if (!known_ && quantile_)  // the quantile score is over the points the sample did not fit
        for (int64_t j : idx) m_[static_cast<size_t>(j)] = std::numeric_limits<double>::infinity();
      const double score = score_of(m_.data());
      if (have_best_ && !(score < best_score_)) {
        // The score of a 3-point hypothesis is noisy (3 good points far from each other's
        // ellipsoid axes fit the rest poorly): a near-best one is locally optimised too, and kept
        // if that makes it the best (measured: without this, a few % of the problems at 80 %
        // outliers, blunders across the ellipsoids, lost the true model, docs/outliers.md).
        // Near: half the best's inliers (ε known), within kNearBest of its quantile, or half its
        // log NFA (both meaningful).
        const bool near = known_      ? 2 * inliers_of(m_.data(), eps2_known_) >= best_inliers_
                          : quantile_ ? score < kNearBest * best_score_
                                      : best_score_ < 0.0 && score < kNearBestShare * best_score_;
        if (!near) continue;
        Model lo = h;
        ++local_optimisations;
        if (local_optimisation(lo, opt_.lo_steps, opt_.lo_gtol, nullptr).fitted) {
          const double lo_score = score_of(m_.data());
          if (scored_by_contrario()) record_optimum(lo_score);
          if (lo_score < best_score_) {
            take_best(lo, lo_score);
            update_needed();
          }
        }
        continue;
      }
      take_best(h, score);
      ++local_optimisations;
      optimise_best();
    }
    return trials;
  }

  // Takes the model (R, t, s) as the best so far and optimises it locally.
  void seed(const double R[3][3], const double t[3], double s, int64_t& local_optimisations) {
    const Model h = from_user(d_, R, t, s);
    sizes_of(h);
    take_best(h, score_of(m_.data()));
    ++local_optimisations;
    optimise_best();
  }

  // ε unknown, from the model (R, t, s): while the set of its smallest sizes (robust_scale) is two
  // populations (two_scales), the ML fit on the inner one, at most kSplitRounds fits. (R, t, s)
  // receive the last model and eps2 its robust_scale; the return value is the number of fits.
  int separate_scales(double R[3][3], double t[3], double& s, double& eps2) {
    Model h = from_user(d_, R, t, s);
    int splits = 0;
    std::vector<double> y;
    std::vector<uint8_t> inner;
    for (;;) {
      mahalanobis_sizes(d_, h, m_.data());
      eps2 = robust_scale(m_.data(), p_.n, k_, opt_.chi2, work_);
      if (splits == kSplitRounds) break;
      const double thr = eps2 * opt_.chi2;
      for (int64_t i = 0; i < p_.n; ++i) mask_[static_cast<size_t>(i)] = m_[static_cast<size_t>(i)] <= thr;
      masked_sizes(mask_, y);
      if (!two_scales(y, inner)) break;
      int64_t count = 0;
      for (int64_t i = 0, j = 0; i < p_.n; ++i) {
        if (!mask_[static_cast<size_t>(i)]) continue;
        mask_[static_cast<size_t>(i)] = inner[static_cast<size_t>(j++)];
        count += mask_[static_cast<size_t>(i)];
      }
      if (count < 4) break;
      gather(p_, mask_, g_);
      FitResult fr;
      Start start;
      to_user(d_, h, start.R, start.t, start.s);
      fit_ml(g_.problem(p_), opt_.npar, opt_.max_iter, opt_.lo_gtol, 1, fr, &start);
      if (fr.info.code != kOk) break;
      h = from_user(d_, fr.R, fr.t, fr.s);
      ++splits;
    }
    to_user(d_, h, R, t, s);
    return splits;
  }

  // The tightness test of the structure B (its model and ε²) against the model A: over the points
  // of B (sizes under B at most its threshold), Σ (m_A − m_B) / ε_B². Where A fits B's points as
  // well as B's own model does (the same model on them), it is ≈ χ²₇ — two fits of the same points
  // at B's noise; where A is a large-ε structure that runs through the blunders (docs/outliers.md)
  // and misses B's points by more than their noise, it is far larger. count receives |B|.
  double tighter(const double RA[3][3], const double tA[3], double sA, const double RB[3][3], const double tB[3],
                 double sB, double eps2B, int64_t& count) {
    std::vector<double> mA(static_cast<size_t>(p_.n));
    mahalanobis_sizes(d_, from_user(d_, RA, tA, sA), mA.data());
    mahalanobis_sizes(d_, from_user(d_, RB, tB, sB), m_.data());
    const double thr = eps2B * opt_.chi2;
    double gain = 0.0;
    count = 0;
    for (int64_t i = 0; i < p_.n; ++i)
      if (m_[static_cast<size_t>(i)] <= thr) {
        gain += mA[static_cast<size_t>(i)] - m_[static_cast<size_t>(i)];
        ++count;
      }
    return gain / eps2B;
  }

  // two_scales' statistic of the sizes of the points in mask under (R, t, s).
  double split_statistic(const double R[3][3], const double t[3], double s, const std::vector<uint8_t>& mask) {
    mahalanobis_sizes(d_, from_user(d_, R, t, s), m_.data());
    std::vector<double> y;
    masked_sizes(mask, y);
    std::vector<uint8_t> inner;
    double statistic = 0.0;
    two_scales(y, inner, &statistic);
    return statistic;
  }

  bool have_best() const { return have_best_; }
  // The robust estimate of ε² from the best model's sizes.
  double scale_of_best() { return robust_scale(best_m_.data(), p_.n, k_, opt_.chi2, work_); }
  double best_score() const { return best_score_; }
  void set_known(double eps2) {
    known_ = true;
    eps2_known_ = eps2;
  }
  // The best log NFA among the local optima whose inliers are not mostly the best's (inf: none).
  double rival_score() const {
    const std::vector<uint8_t> mine = inlier_mask(best_m_.data(), best_eps2_);
    double rival = std::numeric_limits<double>::infinity();
    for (const Optimum& o : optima_)
      if (!same_structure(o.inliers, mine)) rival = std::min(rival, o.score);
    return rival;
  }
  bool confident(int64_t trials) const { return have_best_ && trials >= needed_; }
  double best_eps2() const { return best_eps2_; }
  void best_user(double R[3][3], double t[3], double& s) const { to_user(d_, best_, R, t, s); }

  // The final model from the best: ML fits from Method 1 on the inliers until they are the
  // inliers of the fit (ε re-estimated from every fit with estimate_eps).
  void finish(RobustResult& res, bool estimate_eps) {
    known_ = !estimate_eps;
    Model fin = best_;
    std::copy(best_m_.begin(), best_m_.end(), m_.begin());
    res.refinement_converged = local_optimisation(fin, opt_.final_steps, 0.0, &res).converged;
    if (res.refinements == 0) {
      res.stop = kStopFewInliers;
      res.inlier.assign(static_cast<size_t>(p_.n), 0);
    }
    res.n_inliers = 0;
    for (uint8_t x : res.inlier) res.n_inliers += x;
  }

 private:
  void optimise_best() {
    Model lo = best_;
    if (local_optimisation(lo, opt_.lo_steps, opt_.lo_gtol, nullptr).fitted) {
      const double lo_score = score_of(m_.data());
      if (scored_by_contrario()) record_optimum(lo_score);
      if (lo_score <= best_score_) take_best(lo, lo_score);
    }
    update_needed();
  }

  // The trials for the confidence at the best's inlier count; with ε unknown only once the best
  // is meaningful (log NFA < 0): a wrong hypothesis has a large, self-consistent scale.
  // The count is then also at most the size of the smallest set that could beat the best's log NFA
  // at the largest gain per point that the best's sizes show (Contrario::point_gain): a tight
  // structure of few points is sampled for before a loose, meaningful one stops the search.
  void update_needed() {
    int64_t count = inliers_of(best_m_.data(), best_eps2_);
    if (scored_by_contrario()) {
      if (!(best_score_ < 0.0) || !(best_contrario_.point_gain > 0.0)) {
        needed_ = opt_.max_trials;
        return;
      }
      const double smallest_rival = std::ceil(-best_score_ / best_contrario_.point_gain) + 3.0;
      if (smallest_rival < double(count)) count = static_cast<int64_t>(smallest_rival);
    }
    needed_ = needed_trials(count, p_.n, opt_.confidence, opt_.max_trials);
  }

  void sizes_of(const Model& h) {
    mahalanobis_sizes(d_, h, m_.data(), scored_by_contrario() ? logdet_.data() : nullptr);
  }

  bool scored_by_contrario() const { return !known_ && contrario_.has_value(); }

  // The sizes m_ of the points in mask, in order, into y.
  void masked_sizes(const std::vector<uint8_t>& mask, std::vector<double>& y) const {
    y.clear();
    for (int64_t i = 0; i < p_.n; ++i)
      if (mask[static_cast<size_t>(i)]) y.push_back(m_[static_cast<size_t>(i)]);
  }

  std::vector<uint8_t> inlier_mask(const double* m, double eps2) const {
    std::vector<uint8_t> mask(static_cast<size_t>(p_.n));
    const double thr = eps2 * opt_.chi2;
    for (int64_t i = 0; i < p_.n; ++i) mask[static_cast<size_t>(i)] = m[i] <= thr;
    return mask;
  }

  static bool same_structure(const std::vector<uint8_t>& a, const std::vector<uint8_t>& b) {
    int64_t na = 0, nb = 0, both = 0;
    for (size_t i = 0; i < a.size(); ++i) {
      na += a[i];
      nb += b[i];
      both += a[i] & b[i];
    }
    return double(both) >= kDistinctOverlap * double(std::min(na, nb));
  }

  // A local optimum of the scale phase (model in m_ with its compact core as inliers): merged
  // with the one of the same structure (the better score kept), else added while there is room
  // or in place of the worst.
  void record_optimum(double score) {
    Optimum o{score, inlier_mask(m_.data(), eps2_of(m_.data()))};
    for (Optimum& x : optima_)
      if (same_structure(x.inliers, o.inliers)) {
        if (score < x.score) x = std::move(o);
        return;
      }
    if (optima_.size() < kMaxOptima) {
      optima_.push_back(std::move(o));
      return;
    }
    auto worst = std::max_element(optima_.begin(), optima_.end(),
                                  [](const Optimum& a, const Optimum& b) { return a.score < b.score; });
    if (score < worst->score) *worst = std::move(o);
  }

  // The inlier threshold's ε² for the sizes in m: the known one, or estimated — the compact core
  // of a hypothesis's best points while sampling, the robust estimate of the final stage.
  double eps2_of(const double* m, bool final = false) {
    if (known_) return eps2_known_;
    return final ? robust_scale(m, p_.n, k_, opt_.chi2, work_)
                 : core_scale(m, p_.n, k_, opt_.chi2, chi2_3_truncated_mean(opt_.chi2), work_);
  }

  // MSAC's Σ min(m_α, ε²c) (ε known), the κ-quantile, or the a-contrario log NFA of m with
  // logdet_ (the sizes and log det M_α of the last sizes_of; the whole score kept in
  // last_contrario_ for take_best).
  double score_of(const double* m) {
    if (!known_ && quantile_) return kth_smallest(m, p_.n, k_, work_);
    if (!known_) {
      last_contrario_ = (*contrario_)(m, logdet_.data(), p_.n);
      return last_contrario_.log_nfa;
    }
    const double thr = eps2_known_ * opt_.chi2;
    double score = 0.0;
#pragma omp simd reduction(+ : score)
    for (int64_t i = 0; i < p_.n; ++i) score += m[i] < thr ? m[i] : thr;
    return score;
  }

  void take_best(const Model& h, double score) {
    have_best_ = true;
    best_ = h;
    best_score_ = score;
    std::copy(m_.begin(), m_.end(), best_m_.begin());
    best_eps2_ = eps2_of(best_m_.data());
    if (scored_by_contrario()) best_contrario_ = last_contrario_;  // score is its log NFA
    best_inliers_ = inliers_of(best_m_.data(), best_eps2_);
  }

  int64_t inliers_of(const double* m, double eps2) const {
    const double thr = eps2 * opt_.chi2;
    int64_t count = 0;
#pragma omp simd reduction(+ : count)
    for (int64_t i = 0; i < p_.n; ++i) count += m[i] <= thr ? 1 : 0;
    return count;
  }

  struct Refits {
    bool fitted = false;     // at least one ML fit succeeded: h and m_ are its model and sizes
    bool converged = false;  // the inliers of the last fit are the points it was fitted to
  };

  // From model h with sizes m_: refit the ML similarity on the inliers until they no longer
  // change (at most `steps` fits). With `final` the fits start from Method 1 and iterate to gtol,
  // the inliers after the first fit are those with T_α ≤ ε²c (the blunder statistic of the fit,
  // points outside it as points left out), and the last fit, its ε and its points (previous_) go
  // to `final`. h and m_ receive the model and the sizes (T_α with `final`) of the last fit.
  Refits local_optimisation(Model& h, int steps, double gtol, RobustResult* final) {
    Refits out;
    for (int step = 0; step < steps; ++step) {
      const double eps2 = eps2_of(m_.data(), final != nullptr);
      const double thr = eps2 * opt_.chi2;
      int64_t count = 0;
      for (int64_t i = 0; i < p_.n; ++i) {
        mask_[static_cast<size_t>(i)] = m_[static_cast<size_t>(i)] <= thr;
        count += mask_[static_cast<size_t>(i)];
      }
      if (out.fitted && mask_ == previous_) {  // the last fit's own inliers, at its own ε
        out.converged = true;
        if (final) final->noise_level = std::sqrt(eps2);
        return out;
      }
      if (count < 3) return out;
      gather(p_, mask_, g_);
      const Problem sub = g_.problem(p_);
      FitResult fr;
      if (final) {
        fit_ml(sub, opt_.npar, opt_.max_iter, gtol, 1, fr);
      } else {
        Start start;
        to_user(d_, h, start.R, start.t, start.s);
        fit_ml(sub, opt_.npar, opt_.max_iter, gtol, 1, fr, &start);
      }
      if (final) {  // a failed final fit (degenerate inliers) is reported with its points
        final->fit = fr;
        final->noise_level = std::sqrt(eps2);
        final->refinements = step + 1;
        previous_ = mask_;
        final->inlier = mask_;
      }
      if (fr.info.code != kOk) return out;
      h = from_user(d_, fr.R, fr.t, fr.s);
      previous_.swap(mask_);  // the points of this fit
      // The final inliers are decided by the blunder statistic T_α, which knows how far the fit
      // follows each of its points (diagnostics.hpp): by e_αᵀW_αe_α alone an influential point
      // in the fit looks better than the same point left out, and the refits may settle on
      // either set (measured: a few % of the problems at 50 % outliers, docs/outliers.md).
      if (final)
        blunder_statistics(p_, fr.R, fr.t, fr.s, opt_.npar, previous_.data(), m_.data());
      else
        sizes_of(h);
      out.fitted = true;
    }
    if (!out.fitted) return out;
    // the limit on refits: are the last fit's inliers its own?
    const double thr = eps2_of(m_.data(), final != nullptr) * opt_.chi2;
    out.converged = true;
    for (int64_t i = 0; i < p_.n; ++i)
      if ((m_[static_cast<size_t>(i)] <= thr) != (previous_[static_cast<size_t>(i)] != 0)) out.converged = false;
    return out;
  }

  const Problem& p_;
  const RobustOptions& opt_;
  Packed d_;
  struct Optimum {
    double score;
    std::vector<uint8_t> inliers;
  };

  std::vector<double> m_, best_m_, logdet_, work_;
  std::vector<uint8_t> mask_, previous_;
  bool known_;
  bool quantile_ = false;
  double eps2_known_;
  std::optional<ContrarioScore> contrario_;  // the scale phase's score (ε unknown, κ not given)
  Contrario last_contrario_, best_contrario_;
  std::vector<Optimum> optima_;
  int64_t k_ = 1;
  bool have_best_ = false;
  int64_t needed_ = 0;
  Gathered g_;
  Model best_{};
  double best_score_ = std::numeric_limits<double>::infinity();
  double best_eps2_ = 0.0;
  int64_t best_inliers_ = 0;
};

}  // namespace robust_detail

// Points of the scale phase (ε unknown): a random subset of at most this many.
constexpr int64_t kScaleSubset = 256;

// The robust fit of one problem (checked by the caller: finite points, usable covariances).
//
// ε known: LO-RANSAC with MSAC scores and adaptive stopping, then the final model.
// ε unknown: a scale phase, LO-RANSAC on a random subset of at most kScaleSubset points scored by
// the κ-quantile (scale free), for the trials that an inlier ratio of κ needs (no hypothesis's own
// ε is trusted to stop earlier: a wrong hypothesis has a large, self-consistent one); ε from its
// best model (robust_scale); then the known-ε sampling on all points with that ε, seeded with
// that model; the final stage re-estimates ε from the final fit's blunder statistics.
namespace robust_detail {

// The second opinion of the default (constants above): the κ-quantile search on the scale phase's
// points ps for a tighter structure; when the tightness test says the result ran through it, the
// known-ε phase and the final stage again from that structure.
inline void second_opinion(const Problem& p, const Problem& ps, const RobustOptions& opt, Xoshiro256& rng,
                           Ransac& ransac, RobustResult& res) {
  int64_t n_in = 0;
  for (uint8_t v : res.inlier) n_in += v;
  if (double(n_in) < kSecondOpinionShare * double(p.n) || res.trials >= opt.max_trials) return;
  RobustOptions o2 = opt;
  o2.min_inlier_ratio = kSecondOpinionKappa;
  Ransac tight(ps, o2, false, 0.0);
  const int64_t budget =
      std::min(opt.max_trials - res.trials, std::max(kSecondOpinionMin, kSecondOpinionFactor * res.trials));
  res.trials += tight.sample(rng, budget, false, 0, res.local_optimisations);
  if (!tight.have_best()) return;
  double RB[3][3], tB[3], sB = 1.0;
  tight.best_user(RB, tB, sB);
  const double eps2B = tight.scale_of_best(), eps2A = res.noise_level * res.noise_level;
  if (!(eps2A > 0.0) || !(eps2B > 0.0)) return;
  int64_t count = 0;
  res.tighter_statistic = ransac.tighter(res.fit.R, res.fit.t, res.fit.s, RB, tB, sB, eps2B, count);
  if (!(res.tighter_statistic > kTighterTest && count >= kTighterMin && kSplitScales * eps2B < eps2A)) return;
  Ransac again(p, opt, true, 0.0);
  again.set_known(eps2B);
  again.seed(RB, tB, sB, res.local_optimisations);
  res.trials += again.sample(rng, std::max<int64_t>(opt.max_trials - res.trials, 0), true, 0, res.local_optimisations);
  again.finish(res, true);
  res.tighter_adopted = true;
  res.scale_splits = 0;  // those were fits of the structure this one replaced
  if (res.fit.info.code == kOk && res.stop != kStopFewInliers)
    res.split_statistic = again.split_statistic(res.fit.R, res.fit.t, res.fit.s, res.inlier);
}

}  // namespace robust_detail

inline void fit_robust(const Problem& p, const RobustOptions& opt, RobustResult& res) {
  using namespace robust_detail;
  Xoshiro256 rng(opt.seed);
  if (opt.noise_level > 0.0) {
    Ransac ransac(p, opt, true, opt.noise_level * opt.noise_level);
    res.trials = ransac.sample(rng, opt.max_trials, true, opt.min_trials, res.local_optimisations);
    if (!ransac.have_best()) {
      res.stop = kStopNoModel;
      return;
    }
    res.stop = ransac.confident(res.trials) && res.trials >= opt.min_trials ? kStopConfidence : kStopMaxTrials;
    ransac.finish(res, false);
    return;
  }
  std::vector<uint8_t> pick(static_cast<size_t>(p.n), 1);
  if (p.n > kScaleSubset) {  // a uniform subset: Floyd's sampling without replacement
    std::fill(pick.begin(), pick.end(), uint8_t(0));
    for (int64_t j = p.n - kScaleSubset; j < p.n; ++j) {
      const int64_t r = static_cast<int64_t>(rng.below(static_cast<uint64_t>(j + 1)));
      pick[static_cast<size_t>(pick[static_cast<size_t>(r)] ? j : r)] = 1;
    }
  }
  Gathered subset;
  gather(p, pick, subset);
  const Problem ps = subset.problem(p);
  Ransac scale(ps, opt, false, 0.0);
  double R0[3][3], t0[3], s0 = 1.0;
  if (opt.min_inlier_ratio > 0.0) {
    // κ given: the κ-quantile score for the trials that an inlier ratio κ needs (no hypothesis's own
    // ε is trusted to stop earlier: a wrong hypothesis has a large, self-consistent one), ε from
    // its best model (robust_scale)
    const int64_t n_min = std::max<int64_t>(static_cast<int64_t>(std::ceil(opt.min_inlier_ratio * double(ps.n))), 3);
    const int64_t needed = std::max<int64_t>(needed_trials(n_min, ps.n, opt.confidence, opt.max_trials), 1);
    const int64_t cap = std::min(opt.max_trials, std::max(needed, opt.min_trials));
    res.trials = scale.sample(rng, cap, false, 0, res.local_optimisations);
    if (!scale.have_best()) {
      res.stop = kStopNoModel;
      return;
    }
    res.stop = res.trials >= needed ? kStopConfidence : kStopMaxTrials;
  } else {
    // the a-contrario score, adaptive once the best is meaningful (update_needed)
    res.trials = scale.sample(rng, opt.max_trials, true, opt.min_trials, res.local_optimisations);
    if (!scale.have_best()) {
      res.stop = kStopNoModel;
      return;
    }
    res.stop = scale.confident(res.trials) ? kStopConfidence : kStopMaxTrials;
    res.log_nfa = scale.best_score();
    res.rival_log_nfa = scale.rival_score();
  }
  scale.best_user(R0, t0, s0);
  double eps2;
  Ransac ransac(p, opt, true, 0.0);  // known once ε is taken (set_known); it never scores before
  if (opt.min_inlier_ratio > 0.0) {
    eps2 = scale.scale_of_best();
  } else {
    // on all points, while the model's inlier set is two populations, the fit on the inner one
    // (separate_scales); ε from the model left, by the growing set of its smallest sizes
    res.scale_splits = ransac.separate_scales(R0, t0, s0, eps2);
  }
  // the known-ε sampling on all points with that ε, seeded with that model
  ransac.set_known(eps2);
  ransac.seed(R0, t0, s0, res.local_optimisations);
  const int64_t min_adaptive = std::max<int64_t>(opt.min_trials - res.trials, 0);
  const int64_t adaptive = ransac.sample(rng, opt.max_trials - res.trials, true, min_adaptive, res.local_optimisations);
  res.trials += adaptive;
  if (!(res.trials < opt.max_trials) && !ransac.confident(adaptive)) res.stop = kStopMaxTrials;
  ransac.finish(res, true);
  if (opt.min_inlier_ratio <= 0.0 && res.fit.info.code == kOk && res.stop != kStopFewInliers) {
    res.split_statistic = ransac.split_statistic(res.fit.R, res.fit.t, res.fit.s, res.inlier);
    second_opinion(p, ps, opt, rng, ransac, res);
  }
}

// B problems in parallel (one per thread), problem b with seed opt.seed + b; store(b, result).
template <class Store>
void fit_robust_batch(const BatchInput& in, const RobustOptions& opt, int threads, Store&& store) {
  parallel_for(in.B, threads, [&](int64_t b) {
    RobustOptions o = opt;
    o.seed = opt.seed + static_cast<uint64_t>(b);
    RobustResult res;
    fit_robust(batch_problem(in, b), o, res);
    store(b, res);
  });
}

}  // namespace sim3fit
