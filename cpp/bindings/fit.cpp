// Bindings of the cost, the LM and the end-to-end fits (cpp/include/sim3fit/fit.hpp).
// Input arrays are C-contiguous float64 of the shapes the Python layer has checked: points
// (N, 3); covariances (N, 3, 3) or (1, 3, 3); batches (B, N, 3) and (Bv, Nv, 3, 3).
#include <sim3fit/fit.hpp>

#include <nanobind/stl/optional.h>
#include <nanobind/stl/tuple.h>

#include <cmath>
#include <limits>

#include "arrays.hpp"

using namespace sim3fit;

namespace {

Frame as_frame(const CArray& c, double inv_a, const CArray& cp, double inv_b) {
  Frame f;
  for (int k = 0; k < 3; ++k) {
    f.c[k] = c.data()[k];
    f.cp[k] = cp.data()[k];
  }
  f.inv_a = inv_a;
  f.inv_b = inv_b;
  return f;
}

void as_mat3(const CArray& a, double out[3][3]) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out[r][c] = a.data()[3 * r + c];
}

// An FNS run as sim3fit._core.fns_kernel returns it (sim3fit._fns builds its message).
nb::tuple fns_tuple(const FnsResult& f) {
  return nb::make_tuple(new_array({4}, f.q), f.iterations, f.reweighting, static_cast<int>(f.status), f.dq, f.J,
                        new_array({4}, f.best_q), f.best_J, f.floor, f.mu);
}

}  // namespace

// The fields of a SimilarityFit, read-only: (info, R, t, s, cost, covariance_apriori,
// covariance, gradient), the matrices npar × npar. The a-posteriori covariance is ε̂²·H⁻¹ with
// ε̂² = 2J/dof, dof = 3N − npar (npar − 2 with a rotation axis: one rotation parameter); where J
// or H⁻¹ is not finite both covariances are inf and J is inf (the status says why: never a bare NaN).
nb::tuple fit_fields(FitResult& r, int64_t n, int npar, bool with_gradient, int rotation_axis) {
  const size_t k = static_cast<size_t>(npar);
  bool finite = std::isfinite(r.cost);
  if (!finite) r.cost = std::numeric_limits<double>::infinity();
  double post[49];
  for (int i = 0; i < npar; ++i)
    for (int j = 0; j < npar; ++j) finite = finite && std::isfinite(r.cov[7 * i + j]);
  const int nest = rotation_axis < 0 ? npar : npar - 2;
  const double eps2 = 2.0 * r.cost / static_cast<double>(3 * n - nest);
  for (int i = 0; i < 49; ++i) {
    if (!finite) r.cov[i] = std::numeric_limits<double>::infinity();
    post[i] = finite ? eps2 * r.cov[i] : std::numeric_limits<double>::infinity();
  }
  nb::object grad = with_gradient ? nb::cast(new_readonly({k}, r.grad)) : nb::none();
  return nb::make_tuple(r.info, new_readonly({3, 3}, &r.R[0][0]), new_readonly({3}, r.t), r.s, r.cost,
                        leading_block(r.cov, k), leading_block(post, k), grad);
}

void bind_fit(nb::module_& m) {
  nb::enum_<ProblemCode>(m, "ProblemCode", nb::is_arithmetic(), "What is wrong with a problem before fitting.")
      .value("OK", kOk)
      .value("SRC_NONFINITE", kSrcNonfinite)
      .value("DST_NONFINITE", kDstNonfinite)
      .value("SRC_COV_DEFECT", kSrcCovDefect)
      .value("DST_COV_DEFECT", kDstCovDefect)
      .value("SRC_COINCIDENT", kSrcCoincident)
      .value("SRC_COLLINEAR", kSrcCollinear)
      .value("DST_COINCIDENT", kDstCoincident)
      .value("DST_COLLINEAR", kDstCollinear)
      .value("SINGULAR_START", kSingularStart)
      .value("SRC_RANGE", kSrcRange)
      .value("DST_RANGE", kDstRange)
      .value("TOO_FEW_POINTS", kTooFewPoints);
  nb::enum_<DefectKind>(m, "DefectKind", nb::is_arithmetic(), "What is wrong with one covariance matrix.")
      .value("NONE", kDefectNone)
      .value("NONFINITE", kDefectNonfinite)
      .value("ASYMMETRIC", kDefectAsymmetric)
      .value("NOT_PSD", kDefectNotPsd)
      .value("RANGE", kDefectRange);
  nb::enum_<LmStatus>(m, "LmStatus", nb::is_arithmetic(), "How the Levenberg-Marquardt iteration ended.")
      .value("CONVERGED", kConverged)
      .value("MAX_ITER", kMaxIter)
      .value("STALLED", kStalled)
      .value("SINGULAR_WEIGHT", kSingularWeight)
      .value("NONFINITE", kNonfinite)
      .value("SINGULAR_HESSIAN", kSingularHessian);

  nb::class_<FitInfo>(m, "FitInfo", "Diagnostics of one fit (codes, iterations, warning flags).")
      .def_prop_ro("code", [](const FitInfo& i) { return static_cast<ProblemCode>(i.code); })
      .def_ro("index", &FitInfo::index)
      .def_prop_ro("defect", [](const FitInfo& i) { return static_cast<DefectKind>(i.defect); })
      .def_ro("ratio", &FitInfo::ratio)
      .def_ro("iterations", &FitInfo::iterations)
      .def_prop_ro("status", [](const FitInfo& i) { return static_cast<LmStatus>(i.status); })
      .def_ro("nbad", &FitInfo::nbad)
      .def_ro("reflection", &FitInfo::reflection)
      .def_ro("collinearity", &FitInfo::collinearity)
      .def_ro("singular_h", &FitInfo::singular_h);

  // The tolerances of the checks, defined once in the core (checks.hpp, frame.hpp) and read by
  // the public layer's own checks (sim3fit._validate).
  m.attr("RANGE_MIN") = kRangeMin;
  m.attr("RANGE_MAX") = kRangeMax;
  m.attr("SYM_TOL") = kSymTol;
  m.attr("PSD_TOL") = kPsdTol;
  m.attr("COLLINEAR_TOL") = kCollinearTol;
  m.attr("ACC_SIZE") = acc::SIZE;
  m.attr("GTOL_LIMIT") = lm_detail::kGtolLimit;

  m.def(
      "fit_ml",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, int max_iter,
         double gtol, int threads, int rotation_axis) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        FitResult r;
        {
          nb::gil_scoped_release release;
          fit_ml(p, npar, max_iter, gtol, threads, r, nullptr, rotation_axis);
        }
        return fit_fields(r, p.n, npar, true, rotation_axis);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads"), nb::arg("rotation_axis") = -1,
      "Method 3 for one problem: (info, R, t, s, cost, covariance_apriori, covariance, gradient), "
      "read-only, the matrices npar x npar. rotation_axis 0, 1, 2: R turns about that axis only "
      "(zero rows and columns of the covariances for the other components of omega).");

  m.def(
      "fit_ml_from",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, int max_iter,
         double gtol, int threads, const CArray& R0, const CArray& t0, double s0, int rotation_axis) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        Start start;
        as_mat3(R0, start.R);
        std::copy(t0.data(), t0.data() + 3, start.t);
        start.s = s0;
        FitResult r;
        {
          nb::gil_scoped_release release;
          fit_ml(p, npar, max_iter, gtol, threads, r, &start, rotation_axis);
        }
        return fit_fields(r, p.n, npar, true, rotation_axis);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads"), nb::arg("R0"), nb::arg("t0"), nb::arg("s0"), nb::arg("rotation_axis") = -1,
      "fit_ml started at (R0, t0, s0) instead of Method 1.");

  m.def(
      "fit_ml_rotation",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, int max_iter,
         int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        FitResult r;
        FnsResult f{};
        {
          nb::gil_scoped_release release;
          fit_ml_rotation(p, npar, max_iter, threads, r, f);
        }
        return nb::make_tuple(fit_fields(r, p.n, npar, false), fns_tuple(f));
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("max_iter"),
      nb::arg("threads"),
      "Method 2 for one problem: (fields as fit_isotropic, the FNS run as fns_kernel returns it).");

  m.def(
      "fit_rotation",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int solver, int max_iter,
         double gtol, int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        FitResult r;
        FnsResult f{};
        {
          nb::gil_scoped_release release;
          fit_rotation(p, solver, max_iter, gtol, threads, r, f);
        }
        return nb::make_tuple(fit_fields(r, p.n, 3, false), fns_tuple(f));
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("solver"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads"),
      "dst ~ R src: solver 0 the LM, 1 FNS. (fields with 3x3 covariances over omega, the FNS run).");

  m.def(
      "kcr_bound",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, const CArray& R,
         const CArray& t, double s, int rotation_axis) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        Start truth;
        as_mat3(R, truth.R);
        std::copy(t.data(), t.data() + 3, truth.t);
        truth.s = s;
        FitResult r;
        {
          nb::gil_scoped_release release;
          kcr_bound(p, truth, npar, r, rotation_axis);
        }
        return nb::make_tuple(r.info, leading_block(r.cov, static_cast<size_t>(npar)));
      },
      nb::arg("src_true"), nb::arg("dst_true"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("R"),
      nb::arg("t"), nb::arg("s"), nb::arg("rotation_axis") = -1,
      "(info, the KCR bound H^-1 over (omega, t, s), npar x npar; rotation_axis as for fit_ml).");

  m.def(
      "fit_isotropic",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        FitResult r;
        {
          nb::gil_scoped_release release;
          fit_isotropic(p, npar, threads, r);
        }
        return fit_fields(r, p.n, npar, false);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("threads"),
      "Method 1 for one problem: (info, R, t, s, cost, covariance_apriori, covariance, None), read-only.");

  m.def(
      "evaluate",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& c, double inv_a,
         const CArray& cp, double inv_b, const CArray& R, const CArray& tau, double sigma, int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        const Frame f = as_frame(c, inv_a, cp, inv_b);
        double Rm[3][3], row[acc::SIZE];
        as_mat3(R, Rm);
        {
          nb::gil_scoped_release release;
          Passes passes(p.n, threads);
          evaluate(p, f, Rm, tau.data(), sigma, passes, row);
        }
        return new_array({static_cast<size_t>(acc::SIZE)}, row);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("c"), nb::arg("inv_a"), nb::arg("cp"),
      nb::arg("inv_b"), nb::arg("R"), nb::arg("tau"), nb::arg("sigma"), nb::arg("threads") = 1,
      "The accumulator row (J, J-scale, singular points, gradient (7), H (49)) at (R, tau, sigma) in the "
      "frame u = (r - c)*inv_a, u' = (r' - cp)*inv_b.");

  m.def(
      "lm_fit",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& c, double inv_a,
         const CArray& cp, double inv_b, const CArray& R0, const CArray& tau0, double sigma0, int nfree,
         int max_iter, double gtol, int threads, int rotation_axis) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        const Frame f = as_frame(c, inv_a, cp, inv_b);
        double Rm[3][3];
        as_mat3(R0, Rm);
        LmOptions opt;
        opt.nfree = nfree;
        opt.max_iter = max_iter;
        opt.gtol = gtol;
        opt.rotation_axis = rotation_axis;
        LmState st;
        {
          nb::gil_scoped_release release;
          Passes passes(p.n, threads);
          lm_minimise([&](const double R[3][3], const double tau[3], double sigma,
                          double* row) { evaluate(p, f, R, tau, sigma, passes, row); },
                      Rm, tau0.data(), sigma0, opt, st);
        }
        return nb::make_tuple(new_array({3, 3}, &st.R[0][0]), new_array({3}, st.tau), st.sigma,
                              new_array({static_cast<size_t>(acc::SIZE)}, st.acc), st.iterations,
                              static_cast<LmStatus>(st.status));
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("c"), nb::arg("inv_a"), nb::arg("cp"),
      nb::arg("inv_b"), nb::arg("R0"), nb::arg("tau0"), nb::arg("sigma0"), nb::arg("nfree"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads") = 1, nb::arg("rotation_axis") = -1,
      "The LM of section 5 over (omega, tau, sigma)[:nfree] in the given frame (rotation_axis 0, 1, 2: "
      "omega_k only, free parameters (omega_k, tau, sigma)[:nfree - 2]): (R, tau, sigma, acc row, "
      "iterations, status).");

  m.def(
      "fit_batch",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int method, int npar,
         int max_iter, double gtol, int threads, std::optional<CountArray> counts) {
        BatchInput in = batch_input(src, dst, Vs, Vd);
        if (counts) {
          if (counts->shape(0) != src.shape(0)) throw nb::value_error("counts must have one entry per problem");
          for (size_t b = 0; b < counts->shape(0); ++b)
            if (counts->data()[b] < 0 || counts->data()[b] > static_cast<int64_t>(src.shape(1)))
              throw nb::value_error("counts must lie in [0, N]");
          in.counts = counts->data();
        }
        const size_t B = static_cast<size_t>(in.B);
        const size_t k = static_cast<size_t>(npar);
        NumpyArray R = new_array({B, 3, 3}), t = new_array({B, 3}), s = new_array({B}), cost = new_array({B}),
                   cov = new_array({B, k, k}), cov_post = new_array({B, k, k}), grad = new_array({B, 7});
        // diagnostics per problem: code, index, defect, ratio, iterations, status, nbad, reflection,
        // collinearity, singular_h
        NumpyArray info = new_array({B, 10});
        // Method 2's FNS run per problem: iterations, reweighting, status, dq, J, best J, floor, mu
        NumpyArray fns_runs = new_array({B, 8});
        double* pf = fns_runs.data();
        double *pR = R.data(), *pt = t.data(), *ps = s.data(), *pc = cost.data(), *pv = cov.data(),
               *pp = cov_post.data(), *pg = grad.data(), *pi = info.data();
        {
          nb::gil_scoped_release release;
          fit_batch(in, method, npar, max_iter, gtol, threads, [&](int64_t b, const FitResult& r, const FnsResult& f) {
            const double run[8] = {double(f.iterations), double(f.reweighting), double(f.status), f.dq, f.J,
                                   f.best_J, f.floor, f.mu};
            std::copy(run, run + 8, pf + 8 * b);
            std::copy(&r.R[0][0], &r.R[0][0] + 9, pR + 9 * b);
            std::copy(r.t, r.t + 3, pt + 3 * b);
            ps[b] = r.s;
            // as for one fit (fit_fields): inf, never NaN, where J or H⁻¹ is not finite
            bool finite = std::isfinite(r.cost);
            for (int i = 0; i < npar; ++i)
              for (int j = 0; j < npar; ++j) finite = finite && std::isfinite(r.cov[7 * i + j]);
            pc[b] = std::isfinite(r.cost) ? r.cost : std::numeric_limits<double>::infinity();
            const double dof = static_cast<double>(3 * (in.counts ? in.counts[b] : in.N) - npar);
            const double eps2 = finite ? 2.0 * r.cost / dof : 0.0;
            for (int i = 0; i < npar; ++i)
              for (int j = 0; j < npar; ++j) {
                const double v = finite ? r.cov[7 * i + j] : std::numeric_limits<double>::infinity();
                pv[(b * npar + i) * npar + j] = v;
                pp[(b * npar + i) * npar + j] = finite ? eps2 * v : v;
              }
            std::copy(r.grad, r.grad + 7, pg + 7 * b);
            const FitInfo& i = r.info;
            const double row[10] = {double(i.code),   double(i.index),  double(i.defect), i.ratio,
                                    double(i.iterations), double(i.status), i.nbad,
                                    double(i.reflection), i.collinearity, double(i.singular_h)};
            std::copy(row, row + 10, pi + 10 * b);
          });
        }
        nb::dict out;
        out["R"] = R;
        out["t"] = t;
        out["s"] = s;
        out["cost"] = cost;
        out["cov"] = cov;
        out["cov_post"] = cov_post;
        out["grad"] = grad;
        out["info"] = info;
        out["fns"] = fns_runs;
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("method"), nb::arg("npar"),
      nb::arg("max_iter"), nb::arg("gtol"), nb::arg("threads"), nb::arg("counts") = nb::none(),
      "B problems in parallel by method 0 (Method 3), 1 (Method 1) or 2 (Method 2), one per thread "
      "(problem b its first counts[b] points, when counts (B,) int64 is given): a "
      "dict of stacked R, t, s, cost (inf where not finite), cov "
      "(a priori) and cov_post (a posteriori), npar x npar, inf where not finite, grad and info rows "
      "(code, index, defect, ratio, iterations, status, nbad, reflection, collinearity, singular_h), and "
      "fns rows of Method 2's runs (iterations, reweighting, status, dq, J, best J, floor, mu).");
}

