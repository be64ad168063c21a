// Bindings of the dense (3N, 3N) fit (cpp/include/sim3fit/dense.hpp). Covariances: (3N, 3N)
// dense, (N, 3, 3) per-point blocks, or an empty array for exact points, as sim3fit._correlated
// checks them. BLAS and LAPACK are scipy's, handed in as the capsules of scipy.linalg.cython_lapack
// (dpotrf, dpotrs) and cython_blas (dgemm).
#include <sim3fit/dense.hpp>

#include <nanobind/stl/tuple.h>

#include <string>
#include <vector>

#include "arrays.hpp"
#include "results.hpp"

using namespace sim3fit;

namespace {

CovarianceSide as_side(const CArray& V, const char* name, size_t n, const CArray* factor = nullptr) {
  CovarianceSide s;
  if (V.size() == 0) return s;
  if (V.ndim() == 2 && V.shape(0) == 3 * n && V.shape(1) == 3 * n) {
    s.kind = CovarianceSide::kDense;
  } else if (V.ndim() == 3 && V.shape(0) == n && V.shape(1) == 3 && V.shape(2) == 3) {
    s.kind = CovarianceSide::kBlocks;
  } else {
    throw nb::value_error((std::string(name) + " must be (3N, 3N), (N, 3, 3) or empty").c_str());
  }
  s.data = V.data();
  if (factor != nullptr && factor->size() != 0) {
    if (s.kind != CovarianceSide::kDense || factor->ndim() != 2 || factor->shape(0) != 3 * n ||
        factor->shape(1) != 3 * n)
      throw nb::value_error((std::string(name) + "_factor must be empty or (3N, 3N) beside a (3N, 3N) " + name).c_str());
    s.factor = factor->data();
  }
  return s;
}

Lapack as_lapack(const nb::capsule& potrf, const nb::capsule& potrs, const nb::capsule& gemm) {
  Lapack la;
  la.potrf = reinterpret_cast<decltype(la.potrf)>(potrf.data());
  la.potrs = reinterpret_cast<decltype(la.potrs)>(potrs.data());
  la.gemm = reinterpret_cast<decltype(la.gemm)>(gemm.data());
  return la;
}

}  // namespace

void bind_dense(nb::module_& m) {
  m.def(
      "dense_defect",
      [](const CArray& C, const nb::capsule& potrf, const nb::capsule& potrs, const nb::capsule& gemm) {
        if (C.ndim() != 2 || C.shape(0) != C.shape(1)) throw nb::value_error("C must be square");
        const int64_t m = static_cast<int64_t>(C.shape(0));
        const Lapack la = as_lapack(potrf, potrs, gemm);
        const size_t ms = static_cast<size_t>(m);
        NumpyArray sym = new_array({ms, ms});
        NumpyArray factor = new_array({ms, ms});
        DenseDefect d;
        {
          nb::gil_scoped_release release;
          d = dense_defect(C.data(), m, la, sym.data(), factor.data());
        }
        nb::dict out;
        out["defect"] = static_cast<DefectKind>(d.kind);
        out["row"] = d.row;
        out["col"] = d.col;
        out["order"] = d.order;
        out["asymmetry"] = d.size;
        out["zero"] = d.zero;
        out["symmetric"] = d.kind == kDefectNone ? nb::cast(sym) : nb::none();
        out["factor"] = d.factored ? nb::cast(factor) : nb::none();
        return out;
      },
      nb::arg("C"), nb::arg("potrf"), nb::arg("potrs"), nb::arg("gemm"),
      "The check of one (3N, 3N) covariance: a dict of defect (DefectKind), row, col (the first non-finite "
      "entry, or the worst asymmetry), order (the first leading minor that is not positive, NOT_PSD), "
      "asymmetry (of the largest entry), zero (all entries 0), symmetric (1/2 (C + C^T), when no defect) and "
      "factor (the Cholesky factor of symmetric equilibrated by its diagonal, LAPACK 'L' column-major, when it "
      "is positive definite: fit_dense takes it as the factor of Sigma when the other set is exact; else None).");

  m.def(
      "fit_dense",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& Vs_factor,
         const CArray& Vd_factor, const CArray& R0, const CArray& t0, double s0, int npar, int max_iter, double gtol,
         const nb::capsule& potrf, const nb::capsule& potrs, const nb::capsule& gemm) {
        const size_t n = src.shape(0);
        const CovarianceSide vs = as_side(Vs, "Vs", n, &Vs_factor), vd = as_side(Vd, "Vd", n, &Vd_factor);
        const Lapack la = as_lapack(potrf, potrs, gemm);
        Start start;
        for (int r = 0; r < 3; ++r)
          for (int c = 0; c < 3; ++c) start.R[r][c] = R0.data()[3 * r + c];
        std::copy(t0.data(), t0.data() + 3, start.t);
        start.s = s0;
        FitResult r;
        DenseWork work;
        {
          nb::gil_scoped_release release;
          fit_dense(src.data(), dst.data(), static_cast<int64_t>(n), vs, vd, start, npar, max_iter, gtol, la, r,
                    work);
        }
        CoreFit out(r, static_cast<int64_t>(n), npar, true);
        out.dense = work;
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("Vs_factor"), nb::arg("Vd_factor"),
      nb::arg("R0"), nb::arg("t0"), nb::arg("s0"), nb::arg("npar"), nb::arg("max_iter"), nb::arg("gtol"),
      nb::arg("potrf"), nb::arg("potrs"), nb::arg("gemm"),
      "Method 3 with (3N, 3N) covariances from (R0, t0, s0): a Fit, with the factorizations of Sigma and the "
      "sweeps of the split iteration it took. Vs_factor, Vd_factor: dense_defect's factor of a dense side, or "
      "empty.");

  m.def(
      "dense_evaluate",
      [](const CArray& src, const CArray& dst, const CArray& Vs, const CArray& Vd, const CArray& R, const CArray& t,
         double s, const nb::capsule& potrf, const nb::capsule& potrs, const nb::capsule& gemm) {
        const size_t n = src.shape(0);
        CovarianceSide vs = as_side(Vs, "Vs", n), vd = as_side(Vd, "Vd", n);
        const Lapack la = as_lapack(potrf, potrs, gemm);
        double c[3], cp[3], a, b, Rm[3][3], Rc[3], tau[3], row[acc::SIZE], Jm[49];
        for (int i = 0; i < 3; ++i)
          for (int k = 0; k < 3; ++k) Rm[i][k] = R.data()[3 * i + k];
        {
          nb::gil_scoped_release release;
          const int64_t ni = static_cast<int64_t>(n);
          dense_frame(src.data(), ni, c, a);
          dense_frame(dst.data(), ni, cp, b);
          vs.scale = 1.0 / (a * a);
          vd.scale = 1.0 / (b * b);
          matvec3(Rm, c, Rc);
          for (int j = 0; j < 3; ++j) tau[j] = (s * Rc[j] + t.data()[j] - cp[j]) / b;
          DenseEvaluator eval(src.data(), dst.data(), ni, vs, vd, c, a, cp, b, s * a / b, la);
          eval(Rm, tau, s * a / b, row);
          frame_jacobian(Rm, s, c, a, b, 7, Jm);
        }
        nb::dict out;
        out["cost"] = row[acc::J];
        out["singular"] = row[acc::NBAD] > 0;
        out["gradient"] = new_array({7}, row + acc::G);
        out["hessian"] = new_array({7, 7}, row + acc::H);
        out["frame_jacobian"] = new_array({7, 7}, Jm);
        return out;
      },
      nb::arg("src"), nb::arg("dst"), nb::arg("Vs"), nb::arg("Vd"), nb::arg("R"), nb::arg("t"), nb::arg("s"),
      nb::arg("potrf"), nb::arg("potrs"), nb::arg("gemm"),
      "The dense cost at the similarity (R, t, s): a dict of cost (J), singular (Sigma singular: J inf), "
      "gradient (7) and hessian (7 x 7, Gauss-Newton) over (omega, tau, sigma) in the normalising frame, "
      "and frame_jacobian d(omega, t, s)/d(omega, tau, sigma) (7 x 7).");
}
