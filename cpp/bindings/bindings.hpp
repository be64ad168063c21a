// Shared by the binding files of sim3fit._core: each adds its functions to the module.
#pragma once

#include <nanobind/nanobind.h>

#include <cstdint>

namespace nb = nanobind;

namespace sim3fit {
struct FitResult;
}

void bind_fit(nb::module_& m);
void bind_fns(nb::module_& m);
void bind_stereo(nb::module_& m);
void bind_robust(nb::module_& m);
void bind_dense(nb::module_& m);

// The fields of a SimilarityFit from a core result (fit.cpp).
nb::tuple fit_fields(sim3fit::FitResult& r, int64_t n, int npar, bool with_gradient, int rotation_axis = -1);
