// Bindings of the cost, the LM and the end-to-end fits (cpp/include/sim3fit/fit.hpp).
// Input arrays are C-contiguous float64 of the shapes the Python layer has checked: points
// (N, 3); covariances (N, 3, 3) or (1, 3, 3); batches (B, N, 3) and (Bv, Nv, 3, 3).
#include <sim3fit/fit.hpp>

#include <nanobind/stl/optional.h>
#include <nanobind/stl/tuple.h>

#include <cmath>
#include <limits>

#include "arrays.hpp"
#include "results.hpp"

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

// The accumulator row of cost.hpp, named.
struct Evaluation {
  double row[acc::SIZE];
};

// The LM's end state in its frame, named.
struct LmRun {
  LmState st;
};

}  // namespace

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

  nb::class_<Evaluation>(m, "Evaluation", "J, its gradient and the Gauss-Newton H at one state (cost.hpp).")
      .def_prop_ro("cost", [](const Evaluation& e) { return e.row[acc::J]; })
      .def_prop_ro("jscale", [](const Evaluation& e) { return e.row[acc::JSCALE]; },
                   "the size J would have with residuals as large as the data (the rounding floor)")
      .def_prop_ro("nbad", [](const Evaluation& e) { return e.row[acc::NBAD]; }, "points with a singular weight")
      .def_prop_ro("gradient", [](const Evaluation& e) { return new_readonly({7}, e.row + acc::G); },
                   nb::rv_policy::automatic)
      .def_prop_ro("hessian", [](const Evaluation& e) { return new_readonly({7, 7}, e.row + acc::H); },
                   nb::rv_policy::automatic);
  nb::class_<LmRun>(m, "LmRun", "The LM's end state in its frame (R, tau, sigma) and the evaluation there.")
      .def_prop_ro("R", [](const LmRun& l) { return new_readonly({3, 3}, &l.st.R[0][0]); }, nb::rv_policy::automatic)
      .def_prop_ro("tau", [](const LmRun& l) { return new_readonly({3}, l.st.tau); }, nb::rv_policy::automatic)
      .def_prop_ro("sigma", [](const LmRun& l) { return l.st.sigma; })
      .def_prop_ro("iterations", [](const LmRun& l) { return l.st.iterations; })
      .def_prop_ro("status", [](const LmRun& l) { return static_cast<LmStatus>(l.st.status); })
      .def_prop_ro("evaluation", [](const LmRun& l) {
        Evaluation e;
        std::copy(l.st.acc, l.st.acc + acc::SIZE, e.row);
        return e;
      }, nb::rv_policy::automatic);

  // The tolerances of the checks, defined once in the core (checks.hpp, frame.hpp) and read by
  // the public layer's own checks (sim3fit._validate).
  m.attr("RANGE_MIN") = kRangeMin;
  m.attr("RANGE_MAX") = kRangeMax;
  m.attr("SYM_TOL") = kSymTol;
  m.attr("PSD_TOL") = kPsdTol;
  m.attr("COLLINEAR_TOL") = kCollinearTol;
  m.attr("NEAR_COLLINEAR_RATIO") = kNearCollinearRatio;
  m.attr("ACC_SIZE") = acc::SIZE;
  m.attr("GTOL_LIMIT") = lm_detail::kGtolLimit;
  // a Cholesky pivot² of a unit-diagonal (equilibrated) matrix at or below PIVOT_TOL: singular
  // (cost.hpp, dense.hpp); of the Jacobi-scaled H, JACOBI_SINGULAR (linalg.hpp, inverse_jacobi)
  m.attr("PIVOT_TOL") = kPivotTol;
  m.attr("JACOBI_SINGULAR") = kJacobiSingular;

  m.def(
      "covariance_defects",
      [](const CArray& V) {
        if (V.ndim() != 3 || V.shape(1) != 3 || V.shape(2) != 3) throw nb::value_error("V must have shape (M, 3, 3)");
        const size_t M = V.shape(0);
        auto codes = owned_array<int8_t>(&M, 1);
        {
          nb::gil_scoped_release release;
          for (size_t i = 0; i < M; ++i) codes.data()[i] = static_cast<int8_t>(covariance_defect(V.data() + 9 * i));
        }
        return codes;
      },
      nb::arg("V"),
      "The DefectKind of each matrix of V (M, 3, 3) as int8 (0: usable), by the check of checks.hpp that every "
      "fit runs: finite, of a usable size, symmetric and positive semi-definite to the tolerances.");

  m.def(
      "true_points",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& R, const CArray& t,
         double s) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        double Rm[3][3];
        as_mat3(R, Rm);
        const size_t n = static_cast<size_t>(p.n);
        NumpyArray a = new_array({n, 3}), b = new_array({n, 3});
        int64_t nbad;
        {
          nb::gil_scoped_release release;
          nbad = true_points(p, Rm, t.data(), s, a.data(), b.data());
        }
        nb::dict out;
        out["src"] = a;
        out["dst"] = b;
        out["nbad"] = nbad;
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("R"), nb::arg("t"), nb::arg("s"),
      "The ML estimates of the true points at (R, t, s) (cost.hpp: true_points): a dict of src, dst (N, 3) and "
      "nbad, the points whose weight is singular (left as measured).");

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
        return CoreFit(r, p.n, npar, true, rotation_axis);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads"), nb::arg("rotation_axis") = -1,
      "Method 3 for one problem: a Fit. rotation_axis 0, 1, 2: R turns about that axis only "
      "(zero rows and columns of the covariances for the other components of omega).");

  // fit_similarity's common call (sim3fit.fit._common_call): float64 C-contiguous src, dst (N, 3),
  // Vs, Vd (N, 3, 3), N >= 3, method 0 (Method 3) or 1 (Method 1) with seven parameters, on the
  // default threads: its Fit; None for anything else, without converting or raising (the second
  // overload takes what the first refuses: the general path checks it and says what is wrong).
  using Points = nb::ndarray<const double, nb::shape<-1, 3>, nb::c_contig, nb::device::cpu>;
  using PerPoint = nb::ndarray<const double, nb::shape<-1, 3, 3>, nb::c_contig, nb::device::cpu>;
  m.def(
      "fit_common",
      [](const Points& src, const Points& dst, const PerPoint& Vs, const PerPoint& Vd, int method, int max_iter,
         double gtol) -> nb::object {
        const size_t n = src.shape(0);
        if (n < 3 || dst.shape(0) != n || Vs.shape(0) != n || Vd.shape(0) != n || (method != 0 && method != 1))
          return nb::none();
        const Problem p{src.data(), dst.data(), Vs.data(), Vd.data(), static_cast<int64_t>(n), 9, 9};
        FitResult r;
        {
          nb::gil_scoped_release release;
          if (method == 0)
            fit_ml(p, 7, max_iter, gtol, default_threads(), r);
          else
            fit_isotropic(p, 7, default_threads(), r);
        }
        return nb::cast(CoreFit(r, p.n, 7, method == 0));
      },
      nb::arg("src").noconvert(), nb::arg("dst").noconvert(), nb::arg("Vs").noconvert(), nb::arg("Vd").noconvert(),
      nb::arg("method").noconvert(), nb::arg("max_iter").noconvert(), nb::arg("gtol").noconvert(),
      "fit_similarity's common call, Method 3 (method 0) or 1 (method 1) on float64 C-contiguous (N, 3) points and "
      "(N, 3, 3) covariances: a Fit, or None for any other input (the general path's).");
  m.def(
      "fit_common", [](nb::args, nb::kwargs) { return nb::none(); },
      "fit_common's answer to any other input: None.");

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
        return CoreFit(r, p.n, npar, true, rotation_axis);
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
        CoreFit out(r, p.n, npar, false);
        out.has_fns = true;
        out.fns = f;
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("max_iter"),
      nb::arg("threads"),
      "Method 2 for one problem: a Fit (no gradient) with its FNS run.");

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
        CoreFit out(r, p.n, 3, false);
        out.has_fns = solver == 1;
        out.fns = f;
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("solver"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads"),
      "dst ~ R src: solver 0 the LM, 1 FNS. A Fit with 3x3 covariances over omega (and the FNS run).");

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
        return CoreFit(r, p.n, npar, false, rotation_axis);
      },
      nb::arg("src_true"), nb::arg("dst_true"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("R"),
      nb::arg("t"), nb::arg("s"), nb::arg("rotation_axis") = -1,
      "A Fit at the truth whose covariance_apriori is the KCR bound H^-1 over (omega, t, s), npar x npar "
      "(rotation_axis as for fit_ml).");

  m.def(
      "fit_isotropic",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        FitResult r;
        {
          nb::gil_scoped_release release;
          fit_isotropic(p, npar, threads, r);
        }
        return CoreFit(r, p.n, npar, false);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("threads"),
      "Method 1 for one problem: a Fit (no gradient).");

  m.def(
      "evaluate",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& c, double inv_a,
         const CArray& cp, double inv_b, const CArray& R, const CArray& tau, double sigma, int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        const Frame f = as_frame(c, inv_a, cp, inv_b);
        double Rm[3][3];
        Evaluation out;
        as_mat3(R, Rm);
        {
          nb::gil_scoped_release release;
          Passes passes(p.n, threads);
          evaluate(p, f, Rm, tau.data(), sigma, passes, out.row);
        }
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("c"), nb::arg("inv_a"), nb::arg("cp"),
      nb::arg("inv_b"), nb::arg("R"), nb::arg("tau"), nb::arg("sigma"), nb::arg("threads") = 1,
      "The Evaluation (J, J-scale, singular points, gradient, H) at (R, tau, sigma) in the frame "
      "u = (r - c)*inv_a, u' = (r' - cp)*inv_b.");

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
        LmRun out;
        {
          nb::gil_scoped_release release;
          Passes passes(p.n, threads);
          lm_minimise([&](const double R[3][3], const double tau[3], double sigma,
                          double* row) { evaluate(p, f, R, tau, sigma, passes, row); },
                      Rm, tau0.data(), sigma0, opt, out.st);
        }
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("c"), nb::arg("inv_a"), nb::arg("cp"),
      nb::arg("inv_b"), nb::arg("R0"), nb::arg("tau0"), nb::arg("sigma0"), nb::arg("nfree"), nb::arg("max_iter"),
      nb::arg("gtol"), nb::arg("threads") = 1, nb::arg("rotation_axis") = -1,
      "The LM of section 5 over (omega, tau, sigma)[:nfree] in the given frame (rotation_axis 0, 1, 2: "
      "omega_k only, free parameters (omega_k, tau, sigma)[:nfree - 2]): an LmRun.");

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
        BatchFitArrays fits(B, npar);
        // Method 2's FNS run of every problem, one named array per field
        NumpyArray dq = new_array({B}), fns_cost = new_array({B}), best_cost = new_array({B}), floor = new_array({B}),
                   mu = new_array({B});
        auto fns_iterations = owned_array<int64_t>(&B, 1), reweighting = owned_array<int64_t>(&B, 1),
             fns_status = owned_array<int64_t>(&B, 1);
        {
          nb::gil_scoped_release release;
          fit_batch(in, method, npar, max_iter, gtol, threads, [&](int64_t b, const FitResult& r, const FnsResult& f) {
            fits.store(b, CoreFit(r, in.counts ? in.counts[b] : in.N, npar, true));  // inf, never NaN
            fns_iterations.data()[b] = f.iterations;
            reweighting.data()[b] = f.reweighting;
            fns_status.data()[b] = static_cast<int>(f.status);
            dq.data()[b] = f.dq;
            fns_cost.data()[b] = f.J;
            best_cost.data()[b] = f.best_J;
            floor.data()[b] = f.floor;
            mu.data()[b] = f.mu;
          });
        }
        nb::dict out;
        fits.add_to(out);
        out["fns_iterations"] = fns_iterations;
        out["fns_reweighting"] = reweighting;
        out["fns_status"] = fns_status;
        out["fns_dq"] = dq;
        out["fns_cost"] = fns_cost;
        out["fns_best_cost"] = best_cost;
        out["fns_floor"] = floor;
        out["fns_mu"] = mu;
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("method"), nb::arg("npar"),
      nb::arg("max_iter"), nb::arg("gtol"), nb::arg("threads"), nb::arg("counts") = nb::none(),
      "B problems in parallel by method 0 (Method 3), 1 (Method 1) or 2 (Method 2), one per thread "
      "(problem b its first counts[b] points, when counts (B,) int64 is given): a dict of named arrays "
      "with a leading B: the fields of Fit (R, t, s, cost, covariance_apriori, covariance, gradient (B, 7)), "
      "of FitInfo (code, index, defect, ratio, iterations, status, nbad, reflection, collinearity, "
      "singular_h) and of Method 2's FnsRun (fns_iterations, fns_reweighting, fns_status, fns_dq, fns_cost, "
      "fns_best_cost, fns_floor, fns_mu).");
}

