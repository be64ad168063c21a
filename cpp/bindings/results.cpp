// The named result classes of sim3fit._core (results.hpp). Array fields are fresh read-only
// arrays made when read (rv_policy::automatic: each owns its copy, so none refers into the object).
#include "results.hpp"

using namespace sim3fit;

namespace {
constexpr auto kFresh = nb::rv_policy::automatic;
}

void bind_results(nb::module_& m) {
  nb::class_<FnsResult>(m, "FnsRun", "An FNS run (D7)-(D10): its last and best iterates and how it ended.")
      .def_prop_ro("q", [](const FnsResult& f) { return new_readonly({4}, f.q); }, kFresh, "the last iterate (unit)")
      .def_ro("iterations", &FnsResult::iterations, "eigen-solves, warm-up included")
      .def_ro("reweighting", &FnsResult::reweighting, "of which warm-up (reweighting) steps")
      .def_prop_ro("status", [](const FnsResult& f) { return static_cast<int>(f.status); }, "FNS_OK, ...")
      .def_ro("dq", &FnsResult::dq, "the last |q_e - q|")
      .def_ro("cost", &FnsResult::J, "J at q")
      .def_prop_ro("best_q", [](const FnsResult& f) { return new_readonly({4}, f.best_q); }, kFresh,
                   "the iterate of smallest J")
      .def_ro("best_cost", &FnsResult::best_J, "its J")
      .def_ro("floor", &FnsResult::floor, "the rounding level of |q_e - q| at the last step (D8)")
      .def_ro("mu", &FnsResult::mu, "the final step factor (D9)");

  nb::class_<CoreFit>(m, "Fit",
                      "One fit as the core returns it (sim3fit.SimilarityFit is made from it): matrices npar x npar "
                      "over (omega, t, s), read-only, made when read.")
      .def_prop_ro("info", [](CoreFit& f) -> FitInfo& { return f.r.info; }, nb::rv_policy::reference_internal)
      .def_prop_ro("quiet", [](const CoreFit& f) { return quiet(f.r.info); },
                   "fitted, with no geometry warning (frame.hpp, quiet): nothing for the caller to report")
      .def_prop_ro("converged",
                   [](const CoreFit& f) { return f.r.info.status == kConverged && !f.r.info.singular_h; },
                   "the LM converged and H is regular (an LM fit's only message-free outcome)")
      .def_prop_ro("iterations", [](const CoreFit& f) { return f.r.info.iterations; })
      .def_prop_ro("n_points", [](const CoreFit& f) { return f.n; })
      .def_prop_ro("dof", [](const CoreFit& f) { return 3 * f.n - f.nest; }, "3N minus the parameters estimated")
      .def_prop_ro("R", [](const CoreFit& f) { return new_readonly({3, 3}, &f.r.R[0][0]); }, kFresh)
      .def_prop_ro("t", [](const CoreFit& f) { return new_readonly({3}, f.r.t); }, kFresh)
      .def_prop_ro("s", [](const CoreFit& f) { return f.r.s; })
      .def_prop_ro("cost", [](const CoreFit& f) { return f.r.cost; }, "J (inf where not finite)")
      .def_prop_ro("covariance_apriori",
                   [](const CoreFit& f) { return leading_block(f.r.cov, static_cast<size_t>(f.npar)); }, kFresh,
                   "H^-1")
      .def_prop_ro("covariance", [](const CoreFit& f) { return leading_block(f.post, static_cast<size_t>(f.npar)); },
                   kFresh, "eps^2 H^-1, eps^2 = 2J/dof")
      .def_prop_ro(
          "gradient",
          [](const CoreFit& f) -> nb::object {
            if (!f.with_gradient) return nb::none();
            return nb::cast(new_readonly({static_cast<size_t>(f.npar)}, f.r.grad), kFresh);
          },
          "the gradient of J over (omega, t, s), or None (the closed forms)")
      .def_prop_ro("fns", [](const CoreFit& f) -> nb::object { return f.has_fns ? nb::cast(f.fns) : nb::none(); },
                   "the FNS run (Method 2, the rotation by FNS), or None")
      .def_prop_ro("factorizations", [](const CoreFit& f) { return f.dense.factorizations; },
                   "factorizations of Sigma (the (3N, 3N) fit; 0 otherwise)")
      .def_prop_ro("factor_adopted", [](const CoreFit& f) { return f.dense.adopted; },
                   "the (3N, 3N) fit took the check's factor of the dense set (the other exact) instead of factoring")
      .def_prop_ro("sweeps", [](const CoreFit& f) { return f.dense.sweeps; },
                   "sweeps of the split iteration (the (3N, 3N) fit; 0 otherwise)");
}
