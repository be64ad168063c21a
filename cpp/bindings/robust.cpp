// Bindings of the per-point diagnostics (cpp/include/sim3fit/diagnostics.hpp) and of the robust
// fit (robust.hpp), single and batched, and of their building blocks for the numpy twins.
// Inputs are C-contiguous float64 of the shapes the Python layer has checked; masks are uint8.
#include <sim3fit/diagnostics.hpp>
#include <sim3fit/robust.hpp>

#include <nanobind/stl/tuple.h>

#include <cstdint>
#include <vector>

#include "arrays.hpp"
#include "results.hpp"

using namespace sim3fit;

namespace {

using MaskIn = nb::ndarray<const uint8_t, nb::c_contig, nb::device::cpu>;
using MaskOut = nb::ndarray<nb::numpy, uint8_t>;

MaskOut new_mask(std::initializer_list<size_t> shape, const uint8_t* data = nullptr) {
  return owned_array<uint8_t>(shape.begin(), shape.size(), data);
}

// The output arrays of the diagnostics of `count` points (with leading dimensions `lead`).
struct DiagnosticsArrays {
  NumpyArray residual, mahalanobis, src_adjusted, dst_adjusted, residual_cov, redundancy, statistic, rank,
      standardized;
  DiagnosticsArrays(size_t B, size_t n, bool batched) {
    auto shape = [&](std::initializer_list<size_t> tail) {
      std::vector<size_t> s;
      if (batched) s.push_back(B);
      s.push_back(n);
      s.insert(s.end(), tail.begin(), tail.end());
      return s;
    };
    residual = make(shape({3}));
    mahalanobis = make(shape({}));
    src_adjusted = make(shape({3}));
    dst_adjusted = make(shape({3}));
    residual_cov = make(shape({3, 3}));
    redundancy = make(shape({3, 3}));
    statistic = make(shape({}));
    rank = make(shape({}));
    standardized = make(shape({3}));
  }
  static NumpyArray make(const std::vector<size_t>& shape) { return owned_array<double>(shape.data(), shape.size()); }
  // The pointers of problem b's rows (n points each).
  DiagnosticsOut rows(int64_t b, int64_t n) {
    const int64_t o = b * n;
    return DiagnosticsOut{residual.data() + 3 * o,     mahalanobis.data() + o,       src_adjusted.data() + 3 * o,
                          dst_adjusted.data() + 3 * o, residual_cov.data() + 9 * o, redundancy.data() + 9 * o,
                          statistic.data() + o,        rank.data() + o,              standardized.data() + 3 * o};
  }
  nb::dict dict() const {
    nb::dict d;
    d["residual"] = residual;
    d["mahalanobis"] = mahalanobis;
    d["src_adjusted"] = src_adjusted;
    d["dst_adjusted"] = dst_adjusted;
    d["residual_cov"] = residual_cov;
    d["redundancy"] = redundancy;
    d["statistic"] = statistic;
    d["rank"] = rank;
    d["standardized"] = standardized;
    return d;
  }
};

RobustOptions robust_options(int npar, double noise_level, double chi2, double confidence,
                             int64_t max_trials, int64_t min_trials, double min_inlier_ratio, uint64_t seed,
                             int max_iter) {
  RobustOptions o;
  o.npar = npar;
  o.noise_level = noise_level;
  o.chi2 = chi2;
  o.confidence = confidence;
  o.max_trials = max_trials;
  o.min_trials = min_trials;
  o.min_inlier_ratio = min_inlier_ratio;
  o.seed = seed;
  o.max_iter = max_iter;
  return o;
}

}  // namespace

void bind_robust(nb::module_& m) {
  nb::enum_<DiagnosticsStatus>(m, "DiagnosticsStatus", nb::is_arithmetic(), "How the per-point diagnostics went.")
      .value("OK", kDiagOk)
      .value("SINGULAR_HESSIAN", kDiagSingularHessian)
      .value("SINGULAR_WEIGHT", kDiagSingularWeight)
      .value("TOO_FEW_POINTS", kDiagTooFewPoints);
  nb::enum_<RobustStop>(m, "RobustStop", nb::is_arithmetic(), "Why the robust fit stopped sampling.")
      .value("CONFIDENCE", kStopConfidence)
      .value("MAX_TRIALS", kStopMaxTrials)
      .value("NO_MODEL", kStopNoModel)
      .value("FEW_INLIERS", kStopFewInliers);
  m.attr("UNCONTROLLED_TOL") = kUncontrolledTol;
  m.attr("SPLIT_WARN") = robust_detail::kSplitWarn;
  m.attr("SPLIT_ROUNDS") = robust_detail::kSplitRounds;

  m.def(
      "point_diagnostics",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& R,
         const CArray& t, double s, int npar, nb::object in_fit, int threads) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        double Rm[3][3];
        for (int k = 0; k < 9; ++k) Rm[k / 3][k % 3] = R.data()[k];
        const uint8_t* mask = nullptr;
        MaskIn mask_array;
        if (!in_fit.is_none()) {
          mask_array = nb::cast<MaskIn>(in_fit);
          mask = mask_array.data();
        }
        DiagnosticsArrays out(1, static_cast<size_t>(p.n), false);
        DiagnosticsInfo info;
        {
          nb::gil_scoped_release release;
          info = point_diagnostics(p, Rm, t.data(), s, npar, mask, out.rows(0, p.n), threads);
        }
        nb::dict d = out.dict();
        d["status"] = static_cast<DiagnosticsStatus>(info.status);
        d["cost"] = info.cost;
        d["n_fit"] = info.n_fit;
        d["n_singular"] = info.n_singular;
        return d;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("R"), nb::arg("t"), nb::arg("s"),
      nb::arg("npar"), nb::arg("in_fit").none(), nb::arg("threads") = 1,
      "Per-point diagnostics at (R, t, s), the fit over the points of the uint8 mask in_fit (None: all): a "
      "dict of residual (N, 3), mahalanobis, src_adjusted, dst_adjusted, residual_cov (N, 3, 3) and "
      "redundancy per unit eps^2, statistic, rank, standardized (N, 3), status, cost (J over the fit), n_fit, "
      "n_singular.");

  m.def(
      "point_diagnostics_batch",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& R,
         const CArray& t, const CArray& s, int npar, int threads) {
        const BatchInput in = batch_input(src, dst, Vs, Vd);
        const size_t B = static_cast<size_t>(in.B);
        DiagnosticsArrays out(B, static_cast<size_t>(in.N), true);
        NumpyArray status = new_array({B}), cost = new_array({B});
        double *pst = status.data(), *pc = cost.data();
        {
          nb::gil_scoped_release release;
          parallel_for(in.B, threads, [&](int64_t b) {
            double Rm[3][3];
            for (int k = 0; k < 9; ++k) Rm[k / 3][k % 3] = R.data()[9 * b + k];
            const DiagnosticsInfo info =
                point_diagnostics(batch_problem(in, b), Rm, t.data() + 3 * b, s.data()[b], npar, nullptr,
                                  out.rows(b, in.N), 1);
            pst[b] = info.status;
            pc[b] = info.cost;
          });
        }
        nb::dict d = out.dict();
        d["status"] = status;
        d["cost"] = cost;
        return d;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("R"), nb::arg("t"), nb::arg("s"),
      nb::arg("npar"), nb::arg("threads"),
      "point_diagnostics of B problems (all points in each fit) in parallel: the same arrays with a leading "
      "B, status (B) and cost (B).");

  m.def(
      "fit_robust",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, double noise_level,
         double chi2, double confidence, int64_t max_trials, int64_t min_trials,
         double min_inlier_ratio, uint64_t seed, int max_iter) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        const RobustOptions o = robust_options(npar, noise_level, chi2, confidence, max_trials,
                                               min_trials, min_inlier_ratio, seed, max_iter);
        RobustResult r;
        {
          nb::gil_scoped_release release;
          fit_robust(p, o, r);
        }
        MaskOut inliers = new_mask({static_cast<size_t>(p.n)}, r.inlier.empty() ? nullptr : r.inlier.data());
        if (r.inlier.empty()) std::fill(inliers.data(), inliers.data() + p.n, uint8_t(0));
        nb::dict d;
        d["fit"] = CoreFit(r.fit, std::max<int64_t>(r.n_inliers, 3), npar, true);
        d["inliers"] = inliers;
        d["n_inliers"] = r.n_inliers;
        d["trials"] = r.trials;
        d["local_optimisations"] = r.local_optimisations;
        d["stop"] = static_cast<RobustStop>(r.stop);
        d["noise_level"] = r.noise_level;
        d["refinements"] = r.refinements;
        d["refinement_converged"] = r.refinement_converged;
        d["log_nfa"] = r.log_nfa;
        d["rival_log_nfa"] = r.rival_log_nfa;
        d["scale_splits"] = r.scale_splits;
        d["split_statistic"] = r.split_statistic;
        d["tighter_statistic"] = r.tighter_statistic;
        d["tighter_adopted"] = r.tighter_adopted;
        return d;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("noise_level"),
      nb::arg("chi2"), nb::arg("confidence"), nb::arg("max_trials"),
      nb::arg("min_trials"), nb::arg("min_inlier_ratio"), nb::arg("seed"), nb::arg("max_iter"),
      "LO-RANSAC with the per-point inlier test: a dict of fit (the Fit of the final ML fit on the inliers), "
      "inliers (uint8 mask), n_inliers, trials, local_optimisations, stop, noise_level (of the test), "
      "refinements, refinement_converged, log_nfa and rival_log_nfa (epsilon unknown: the scale phase's best "
      "a-contrario log NFA and that of another structure; NaN and inf with epsilon known or kappa given), "
      "scale_splits and split_statistic (two scales in the final inliers' sizes, 2 log LR), tighter_statistic "
      "and tighter_adopted (the second opinion's tightness test, and whether the fit was redone from it).");

  m.def(
      "fit_robust_batch",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, int npar, double noise_level,
         double chi2, double confidence, int64_t max_trials, int64_t min_trials,
         double min_inlier_ratio, uint64_t seed, int max_iter, int threads) {
        const BatchInput in = batch_input(src, dst, Vs, Vd);
        const RobustOptions o = robust_options(npar, noise_level, chi2, confidence, max_trials,
                                               min_trials, min_inlier_ratio, seed, max_iter);
        const size_t B = static_cast<size_t>(in.B), N = static_cast<size_t>(in.N);
        BatchFitArrays fits(B, npar);
        NumpyArray eps = new_array({B}), log_nfa = new_array({B}), rival = new_array({B}), split = new_array({B}),
                   tighter = new_array({B});
        auto adopted = owned_array<bool>(&B, 1);
        auto splits = owned_array<int64_t>(&B, 1);
        auto ints = [&] { return owned_array<int64_t>(&B, 1); };
        auto n_inliers = ints(), trials = ints(), local = ints(), refinements = ints(), stop = ints();
        auto refined = owned_array<bool>(&B, 1);
        MaskOut inliers = new_mask({B, N});
        uint8_t* pm = inliers.data();
        {
          nb::gil_scoped_release release;
          fit_robust_batch(in, o, threads, [&](int64_t b, const RobustResult& r) {
            fits.store(b, CoreFit(r.fit, std::max<int64_t>(r.n_inliers, 3), npar, true));
            eps.data()[b] = r.noise_level;
            log_nfa.data()[b] = r.log_nfa;
            rival.data()[b] = r.rival_log_nfa;
            split.data()[b] = r.split_statistic;
            tighter.data()[b] = r.tighter_statistic;
            adopted.data()[b] = r.tighter_adopted;
            splits.data()[b] = r.scale_splits;
            n_inliers.data()[b] = r.n_inliers;
            trials.data()[b] = r.trials;
            local.data()[b] = r.local_optimisations;
            refinements.data()[b] = r.refinements;
            stop.data()[b] = r.stop;
            refined.data()[b] = r.refinement_converged;
            for (int64_t i = 0; i < in.N; ++i) pm[b * in.N + i] = r.inlier.empty() ? 0 : r.inlier[static_cast<size_t>(i)];
          });
        }
        nb::dict d;
        fits.add_to(d);
        d["noise_level"] = eps;
        d["log_nfa"] = log_nfa;
        d["rival_log_nfa"] = rival;
        d["split_statistic"] = split;
        d["tighter_statistic"] = tighter;
        d["tighter_adopted"] = adopted;
        d["scale_splits"] = splits;
        d["n_inliers"] = n_inliers;
        d["trials"] = trials;
        d["local_optimisations"] = local;
        d["refinements"] = refinements;
        d["stop"] = stop;
        d["refinement_converged"] = refined;
        d["inliers"] = inliers;
        return d;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("npar"), nb::arg("noise_level"),
      nb::arg("chi2"), nb::arg("confidence"), nb::arg("max_trials"),
      nb::arg("min_trials"), nb::arg("min_inlier_ratio"), nb::arg("seed"), nb::arg("max_iter"), nb::arg("threads"),
      "fit_robust of B problems in parallel, problem b with seed + b: a dict of named arrays with a leading B: "
      "the final ML fits' fields as fit_batch has them (R ... singular_h; covariances over the inliers), "
      "noise_level (of the inlier test), log_nfa, rival_log_nfa, split_statistic, tighter_statistic, tighter_adopted, "
      "scale_splits, n_inliers, trials, local_optimisations, refinements, stop "
      "(RobustStop), refinement_converged and inliers (B, N) uint8.");
}
