// The named results the core returns to Python (sim3fit._core.Fit, FnsRun, LmRun, Evaluation):
// C++ values held by nanobind objects, each field a read-only property. Arrays are made when a
// field is read, so a result that nobody reads costs one object, not a dozen arrays.
#pragma once

#include <sim3fit/dense.hpp>
#include <sim3fit/fit.hpp>
#include <sim3fit/fns.hpp>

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
  bool with_gradient = true;
  double post[49];
  bool has_fns = false;
  sim3fit::FnsResult fns{};
  sim3fit::DenseWork dense{};

  CoreFit(const sim3fit::FitResult& result, int64_t n_points, int npar_, bool gradient, int rotation_axis = -1)
      : r(result), n(n_points), npar(npar_), with_gradient(gradient) {
    const double inf = std::numeric_limits<double>::infinity();
    bool finite = std::isfinite(r.cost);
    if (!finite) r.cost = inf;
    for (int i = 0; i < npar; ++i)
      for (int j = 0; j < npar; ++j) finite = finite && std::isfinite(r.cov[7 * i + j]);
    const int nest = rotation_axis < 0 ? npar : npar - 2;
    const double eps2 = 2.0 * r.cost / static_cast<double>(3 * n - nest);
    for (int i = 0; i < 49; ++i) {
      if (!finite) r.cov[i] = inf;
      post[i] = finite ? eps2 * r.cov[i] : inf;
    }
  }
};

void bind_results(nb::module_& m);
