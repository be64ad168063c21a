// Bindings of Method 2's FNS (cpp/include/sim3fit/fns.hpp): the whole iteration, the pass that
// builds the FNS matrices (for fns_cost / fns_matrices), and R(q). Quaternions are scalar first.
#include "arrays.hpp"
#include "results.hpp"

#include <nanobind/ndarray.h>

#include <algorithm>
#include <climits>
#include <cstddef>
#include <cstdint>
#include <initializer_list>

#include <sim3fit/fns.hpp>

namespace {

using Points = nb::ndarray<const double, nb::shape<-1, 3>, nb::c_contig, nb::device::cpu>;
using Covariances = nb::ndarray<const double, nb::shape<-1, 3, 3>, nb::c_contig, nb::device::cpu>;
using Quaternion = nb::ndarray<const double, nb::shape<4>, nb::c_contig, nb::device::cpu>;

sim3fit::FnsData fns_data(const Points& u, const Points& up, const Covariances& V, const Covariances& Vp) {
  const size_t n = u.shape(0);
  if (up.shape(0) != n || V.shape(0) != n || Vp.shape(0) != n)
    throw nb::value_error("u, up, V and Vp must have the same number of points");
  return {u.data(), up.data(), V.data(), Vp.data(), static_cast<int64_t>(n)};
}

sim3fit::FnsResult fns_kernel(const Points& u, const Points& up, const Covariances& V, const Covariances& Vp,
                     const Quaternion& q_init, bool use_init, int64_t max_iter, double tol, double rw_tol,
                     int64_t rw_max) {
  const sim3fit::FnsData data = fns_data(u, up, V, Vp);
  const double start[4] = {q_init(0), q_init(1), q_init(2), q_init(3)};
  sim3fit::FnsOptions options;
  // counts beyond INT_MAX cannot be reached anyway
  options.max_iter = static_cast<int>(std::clamp<int64_t>(max_iter, INT_MIN, INT_MAX));
  options.tol = tol;
  options.reweight_tol = rw_tol;
  options.reweight_max = static_cast<int>(std::clamp<int64_t>(rw_max, INT_MIN, INT_MAX));
  sim3fit::FnsResult r;
  {
    nb::gil_scoped_release release;
    r = sim3fit::fns_solve(data, use_init ? start : nullptr, options);
  }
  return r;
}

nb::dict fns_accumulate(const Points& u, const Points& up, const Covariances& V, const Covariances& Vp,
                         const Quaternion& q) {
  const sim3fit::FnsData data = fns_data(u, up, V, Vp);
  const double unit_q[4] = {q(0), q(1), q(2), q(3)};
  double M[4][4], L[4][4], J = 0.0;
  sim3fit::FnsStatus status;
  {
    nb::gil_scoped_release release;
    status = sim3fit::fns_accumulate(data, unit_q, M, L, J);
  }
  nb::dict out;
  out["M"] = new_array({4, 4}, &M[0][0]);
  out["L"] = new_array({4, 4}, &L[0][0]);
  out["cost"] = J;
  out["status"] = static_cast<int>(status);
  return out;
}

NumpyArray fns_quat_to_matrix(const Quaternion& q) {
  const double unit_q[4] = {q(0), q(1), q(2), q(3)};
  double R[3][3];
  sim3fit::quat_to_matrix(unit_q, R);
  return new_array({3, 3}, &R[0][0]);
}

}  // namespace

void bind_fns(nb::module_& m) {
  m.attr("FNS_OK") = static_cast<int>(sim3fit::kFnsOk);
  m.attr("FNS_MAXITER") = static_cast<int>(sim3fit::kFnsMaxIter);
  m.attr("FNS_SINGULAR") = static_cast<int>(sim3fit::kFnsSingular);
  m.attr("FNS_NONFINITE") = static_cast<int>(sim3fit::kFnsNonfinite);
  m.attr("FNS_DEGENERATE") = static_cast<int>(sim3fit::kFnsDegenerate);

  m.def("fns_kernel", &fns_kernel, nb::arg("u"), nb::arg("up"), nb::arg("V"), nb::arg("Vp"), nb::arg("q_init"),
        nb::arg("use_init"), nb::arg("max_iter"), nb::arg("tol"), nb::arg("rw_tol"), nb::arg("rw_max"),
        "The whole FNS run (D7)-(D10) on O(1)-scaled data, an FnsRun; q_init is used only if use_init.");
  m.def("fns_accumulate", &fns_accumulate, nb::arg("u"), nb::arg("up"), nb::arg("V"), nb::arg("Vp"),
        nb::arg("q"),
        "A dict of M, L, cost (J) and status of (D6) and (D4) at the unit quaternion q (scalar first). When\n"
        "status is FNS_SINGULAR, M, L and J are partial sums.");
  m.def("fns_quat_to_matrix", &fns_quat_to_matrix, nb::arg("q"),
        "R(q) for a unit quaternion q (scalar first, Hamilton).");
}
