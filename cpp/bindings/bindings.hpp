// Shared by the binding files of sim3fit._core: each adds its functions to the module.
#pragma once

#include <nanobind/nanobind.h>

#include <cstdint>

namespace nb = nanobind;

void bind_results(nb::module_& m);
void bind_fit(nb::module_& m);
void bind_fns(nb::module_& m);
void bind_stereo(nb::module_& m);
void bind_robust(nb::module_& m);
void bind_dense(nb::module_& m);
