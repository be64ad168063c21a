// The named results the core returns to Python (sim3fit._core.Fit, FnsRun, LmRun, Evaluation):
// C++ values held by nanobind objects, each field a read-only property. Arrays are made when a
// field is read, so a result that nobody reads costs one object, not a dozen arrays.
#pragma once

#include <sim3fit/dense.hpp>
#include <sim3fit/fit.hpp>
#include <sim3fit/fns.hpp>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "arrays.hpp"

// One fit: the estimate, J, the a-priori covariance H⁻¹ and the a-posteriori ε̂²·H⁻¹ over
// (ω, t, s) (npar × npar; ε̂² = 2J/dof, dof = 3N − npar, npar − 2 with a rotation axis), the
// gradient; inf, never NaN, where J or H⁻¹ is not finite (the status says why). Method 2 and the
// rotation-only fit also carry their FNS run; the dense fit its work.
struct CoreFit {
  sim3fit::FitResult r;
  int64_t n = 0;
  int npar = 7;
  int nest = 7;  // the parameters estimated: npar, or npar − 2 with a rotation axis (dof = 3n − nest)
  bool with_gradient = true;
  double post[49];
  bool has_fns = false;
  sim3fit::FnsResult fns{};
  sim3fit::DenseWork dense{};

  CoreFit(const sim3fit::FitResult& result, int64_t n_points, int npar_, bool gradient, int rotation_axis = -1)
      : r(result), n(n_points), npar(npar_), nest(rotation_axis < 0 ? npar_ : npar_ - 2), with_gradient(gradient) {
    const double inf = std::numeric_limits<double>::infinity();
    bool finite = std::isfinite(r.cost);
    if (!finite) r.cost = inf;
    for (int i = 0; i < npar; ++i)
      for (int j = 0; j < npar; ++j) finite = finite && std::isfinite(r.cov[7 * i + j]);
    const double eps2 = 2.0 * r.cost / static_cast<double>(3 * n - nest);
    for (int i = 0; i < 49; ++i) {
      if (!finite) r.cov[i] = inf;
      post[i] = finite ? eps2 * r.cov[i] : inf;
    }
  }
};

// The fields of B fits as named arrays with a leading B (the batches): Fit's R, t, s, cost,
// covariance_apriori, covariance, gradient and FitInfo's code, index, defect, ratio, iterations,
// status, nbad, reflection, collinearity, singular_h.
struct BatchFitArrays {
  size_t B, k;
  NumpyArray R, t, s, cost, covariance_apriori, covariance, gradient, ratio, nbad, collinearity;
  nb::ndarray<nb::numpy, int64_t> code, index, defect, iterations, status;
  nb::ndarray<nb::numpy, bool> reflection, singular_h;

  BatchFitArrays(size_t B_, int npar)
      : B(B_), k(static_cast<size_t>(npar)), R(new_array({B, 3, 3})), t(new_array({B, 3})), s(new_array({B})),
        cost(new_array({B})), covariance_apriori(new_array({B, k, k})), covariance(new_array({B, k, k})),
        gradient(new_array({B, 7})), ratio(new_array({B})), nbad(new_array({B})), collinearity(new_array({B})),
        code(owned_array<int64_t>(&B, 1)), index(owned_array<int64_t>(&B, 1)), defect(owned_array<int64_t>(&B, 1)),
        iterations(owned_array<int64_t>(&B, 1)), status(owned_array<int64_t>(&B, 1)),
        reflection(owned_array<bool>(&B, 1)), singular_h(owned_array<bool>(&B, 1)) {}

  // problem b's fit (GIL released: only the arrays' memory is written)
  void store(int64_t b, const CoreFit& c) {
    const sim3fit::FitResult& r = c.r;
    std::copy(&r.R[0][0], &r.R[0][0] + 9, R.data() + 9 * b);
    std::copy(r.t, r.t + 3, t.data() + 3 * b);
    s.data()[b] = r.s;
    cost.data()[b] = r.cost;
    const int64_t kk = static_cast<int64_t>(k);
    for (int64_t i = 0; i < kk; ++i)
      for (int64_t j = 0; j < kk; ++j) {
        covariance_apriori.data()[(b * kk + i) * kk + j] = r.cov[7 * i + j];
        covariance.data()[(b * kk + i) * kk + j] = c.post[7 * i + j];
      }
    std::copy(r.grad, r.grad + 7, gradient.data() + 7 * b);
    const sim3fit::FitInfo& i = r.info;
    code.data()[b] = i.code;
    index.data()[b] = i.index;
    defect.data()[b] = i.defect;
    ratio.data()[b] = i.ratio;
    iterations.data()[b] = i.iterations;
    status.data()[b] = i.status;
    nbad.data()[b] = i.nbad;
    reflection.data()[b] = i.reflection;
    collinearity.data()[b] = i.collinearity;
    singular_h.data()[b] = i.singular_h;
  }

  void add_to(nb::dict& d) const {
    d["R"] = R;
    d["t"] = t;
    d["s"] = s;
    d["cost"] = cost;
    d["covariance_apriori"] = covariance_apriori;
    d["covariance"] = covariance;
    d["gradient"] = gradient;
    d["code"] = code;
    d["index"] = index;
    d["defect"] = defect;
    d["ratio"] = ratio;
    d["iterations"] = iterations;
    d["status"] = status;
    d["nbad"] = nbad;
    d["reflection"] = reflection;
    d["collinearity"] = collinearity;
    d["singular_h"] = singular_h;
  }
};

void bind_results(nb::module_& m);
