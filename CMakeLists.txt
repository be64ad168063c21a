# The compiled core of sim3fit: header-only C++17 under cpp/include/sim3fit/, and the nanobind
# extension sim3fit._core built from cpp/bindings/ (by scikit-build-core, from pyproject.toml).
cmake_minimum_required(VERSION 3.18...3.31)
project(sim3fit LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

# sim3fit is built from source where it runs (pip install .): the passes over the points
# vectorise 4-8 wide with this machine's instructions (5x faster than SSE2 here). Turn it off for
# wheels meant for other machines.
option(SIM3FIT_NATIVE "Compile for this machine's CPU (-march=native)" ON)

find_package(Python 3.10 COMPONENTS Interpreter Development.Module REQUIRED)
find_package(nanobind CONFIG REQUIRED)
find_package(OpenMP COMPONENTS CXX)

# The core as a C++ user would take it: headers only.
add_library(sim3fit_core INTERFACE)
target_include_directories(sim3fit_core INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/cpp/include)

nanobind_add_module(_core NOMINSIZE
  cpp/bindings/module.cpp
  cpp/bindings/fit.cpp
  cpp/bindings/fns.cpp
  cpp/bindings/robust.cpp
  cpp/bindings/stereo.cpp)
target_link_libraries(_core PRIVATE sim3fit_core)
if(OpenMP_CXX_FOUND)
  target_link_libraries(_core PRIVATE OpenMP::OpenMP_CXX)
endif()
# -O3 for the vectorised passes; no fast-math: NaN and infinity keep their meaning (the checks
# depend on it), and the sums over points are vectorised by `omp simd` reductions instead.
target_compile_options(_core PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-O3 -fno-math-errno>)
include(CheckCXXCompilerFlag)
check_cxx_compiler_flag(-march=native SIM3FIT_HAS_MARCH_NATIVE)
if(SIM3FIT_NATIVE AND SIM3FIT_HAS_MARCH_NATIVE)
  target_compile_options(_core PRIVATE -march=native)
  # sim3fit._core.NATIVE_BUILD says which build is loaded (make test runs the tests on both)
  target_compile_definitions(_core PRIVATE SIM3FIT_NATIVE_BUILD=1)
endif()

install(TARGETS _core LIBRARY DESTINATION sim3fit)
