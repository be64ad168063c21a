// Array conversion shared by the binding files: numpy in (C-contiguous float64, checked by the
// Python layer), fresh numpy arrays out.
#pragma once

#include <nanobind/ndarray.h>

#include <algorithm>
#include <cstddef>
#include <initializer_list>

#include "bindings.hpp"

using CArray = nb::ndarray<const double, nb::c_contig, nb::device::cpu>;
using NumpyArray = nb::ndarray<nb::numpy, double>;

// A new numpy array of `shape`, owning its memory (filled from `data` when given).
inline NumpyArray new_array(std::initializer_list<size_t> shape, const double* data = nullptr) {
  size_t size = 1;
  for (size_t d : shape) size *= d;
  double* buf = new double[std::max<size_t>(size, 1)];
  if (data) std::copy(data, data + size, buf);
  nb::capsule owner(buf, [](void* p) noexcept { delete[] static_cast<double*>(p); });
  return NumpyArray(buf, shape.size(), shape.begin(), owner);
}

// The stride in doubles between the (3, 3) matrices of covariances of shape (m, 3, 3): 0 when one
// matrix serves every point.
inline int64_t matrix_stride(const CArray& V) { return V.ndim() == 3 && V.shape(0) > 1 ? 9 : 0; }
