// sim3fit._core_testing: the core's building blocks, bound for the tests only (against LAPACK,
// the numpy checks and the numpy twins of the robust fit). The package never imports it; it is
// built once, for the base target, beside the cores.
#include <sim3fit/checks.hpp>
#include <sim3fit/linalg.hpp>
#include <sim3fit/robust.hpp>

#include <nanobind/nanobind.h>
#include <nanobind/stl/tuple.h>

#include <cstdint>
#include <vector>

#include "arrays.hpp"

using namespace sim3fit;

namespace {

void as_mat3(const CArray& a, double out[3][3]) {
  for (int r = 0; r < 3; ++r)
    for (int c = 0; c < 3; ++c) out[r][c] = a.data()[3 * r + c];
}

}  // namespace

NB_MODULE(_core_testing, m) {
  m.doc() = "The compiled core's building blocks, for sim3fit's tests only.";

  m.def(
      "svd3",
      [](const CArray& A) {
        double M[3][3], U[3][3], sv[3], Vt[3][3];
        as_mat3(A, M);
        svd3(M, U, sv, Vt);
        return nb::make_tuple(new_array({3, 3}, &U[0][0]), new_array({3}, sv), new_array({3, 3}, &Vt[0][0]));
      },
      nb::arg("A"), "A = U diag(sv) Vt for a 3x3 A (one-sided Jacobi): (U, sv descending, Vt).");
  m.def(
      "eigh3",
      [](const CArray& S) {
        double M[3][3], w[3], E[3][3];
        as_mat3(S, M);
        eigh3(M, w, E);
        return nb::make_tuple(new_array({3}, w), new_array({3, 3}, &E[0][0]));
      },
      nb::arg("S"), "Eigen-decomposition of a symmetric 3x3 S (cyclic Jacobi): (w ascending, E in columns).");
  m.def(
      "eigvalsh3",
      [](const CArray& S) {
        double M[3][3], w[3];
        as_mat3(S, M);
        eigvalsh3(M, w);
        return new_array({3}, w);
      },
      nb::arg("S"), "Eigenvalues of a symmetric 3x3 S in closed form, ascending (accurate to eps of |S|).");
  m.def(
      "covariance_defect", [](const CArray& C) { return static_cast<int>(covariance_defect(C.data())); },
      nb::arg("C"), "The defect code of one 3x3 covariance (DefectKind; 0: usable).");
  m.def(
      "covariance_ok", [](const CArray& C) { return covariance_ok(C.data()); }, nb::arg("C"),
      "covariance_defect(C) == NONE, by the branch-free test of the check pass.");

  // building blocks, for the numpy twins of the tests
  m.def(
      "robust_sizes",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& R, const CArray& t,
         double s) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        const robust_detail::Packed d = robust_detail::pack(p);
        double Rm[3][3];
        for (int k = 0; k < 9; ++k) Rm[k / 3][k % 3] = R.data()[k];
        const robust_detail::Model model = robust_detail::from_user(d, Rm, t.data(), s);
        NumpyArray out = new_array({static_cast<size_t>(p.n)});
        robust_detail::mahalanobis_sizes(d, model, out.data());
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("R"), nb::arg("t"), nb::arg("s"),
      "The inlier test's e^T W e of every point under (R, t, s) (inf where W is singular).");
  m.def(
      "contrario_score",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& R, const CArray& t,
         double s, int64_t k_min) {
        const Problem p = as_problem(src, dst, Vs, Vd);
        const robust_detail::Packed d = robust_detail::pack(p);
        double Rm[3][3];
        for (int k = 0; k < 9; ++k) Rm[k / 3][k % 3] = R.data()[k];
        const robust_detail::Model model = robust_detail::from_user(d, Rm, t.data(), s);
        std::vector<double> m(static_cast<size_t>(p.n)), logdet(static_cast<size_t>(p.n));
        robust_detail::mahalanobis_sizes(d, model, m.data(), logdet.data());
        robust_detail::ContrarioScore score(d, k_min);
        const robust_detail::Contrario c = score(m.data(), logdet.data(), p.n);
        return std::make_tuple(c.log_nfa, c.k, c.delta, score.log_volume());
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("R"), nb::arg("t"), nb::arg("s"),
      nb::arg("k_min"),
      "The a-contrario score of (R, t, s): (log NFA, k, delta, log volume of the background box).");
  m.def(
      "two_scales_statistic",
      [](const CArray& y) {
        std::vector<double> v(y.data(), y.data() + y.shape(0));
        std::vector<uint8_t> inner;
        double statistic = 0.0;
        const bool split = robust_detail::two_scales(v, inner, &statistic);
        return std::make_tuple(split, statistic);
      },
      nb::arg("y"), "two_scales of the sizes y: (split, 2 log LR).");
  m.def(
      "robust_minimal",
      [](const CArray& src, const CArray& dst, int64_t i, int64_t j, int64_t k, int npar) {
        const double V[9] = {1, 0, 0, 0, 1, 0, 0, 0, 1};
        const Problem p{src.data(), dst.data(), V, V, static_cast<int64_t>(src.shape(0)), 0, 0};
        const robust_detail::Packed d = robust_detail::pack(p);
        const int64_t idx[3] = {i, j, k};
        robust_detail::Model model;
        const bool ok = robust_detail::minimal_model(d, idx, npar, model);
        double R[3][3], t[3], s;
        robust_detail::to_user(d, model, R, t, s);
        return nb::make_tuple(ok, new_array({3, 3}, &R[0][0]), new_array({3}, t), s);
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("i"), nb::arg("j"), nb::arg("k"), nb::arg("npar"),
      "The minimal solver (Method 1 on points i, j, k): (ok, R, t, s).");
  m.def(
      "xoshiro_below",
      [](uint64_t seed, uint64_t bound, int64_t count) {
        Xoshiro256 rng(seed);
        std::vector<double> out(static_cast<size_t>(count));
        for (double& x : out) x = static_cast<double>(rng.below(bound));
        return new_array({static_cast<size_t>(count)}, out.data());
      },
      nb::arg("seed"), nb::arg("bound"), nb::arg("count"), "count draws of the robust fit's RNG below bound.");
  m.def(
      "robust_scale",
      [](const CArray& sizes, int64_t k, double chi2) {
        std::vector<double> work;
        return robust_detail::robust_scale(sizes.data(), static_cast<int64_t>(sizes.shape(0)), k, chi2, work);
      },
      nb::arg("sizes"), nb::arg("k"), nb::arg("chi2"),
      "The robust fit's estimate of eps^2 from Mahalanobis sizes (the growing set of the smallest).");
  m.def("chi2_3_truncated_mean", &robust_detail::chi2_3_truncated_mean, nb::arg("y"),
        "E[chi2_3 | chi2_3 <= y].");
  m.def("robust_needed_trials", &robust_detail::needed_trials, nb::arg("n_inliers"), nb::arg("n"),
        nb::arg("confidence"), nb::arg("cap"), "Trials for the confidence at n_inliers of n points.");
}
