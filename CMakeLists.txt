# The compiled core of sim3fit: header-only C++17 under cpp/include/sim3fit/, and the nanobind
# extensions sim3fit._core_* built from cpp/bindings/ (by scikit-build-core, from pyproject.toml).
cmake_minimum_required(VERSION 3.18...3.31)
project(sim3fit LANGUAGES CXX)

set(CMAKE_CXX_STANDARD 17)
set(CMAKE_CXX_STANDARD_REQUIRED ON)
if(NOT CMAKE_BUILD_TYPE)
  set(CMAKE_BUILD_TYPE Release)
endif()

# The compiled cores. By default two variants of the same sources, so that one build (a wheel) runs
# on any CPU of its architecture and fast on the common one: _core_base for the compiler's default
# target (x86-64 with SSE2, aarch64 with NEON) and, on x86-64, _core_x86_64_v3 (AVX2, FMA: Haswell
# 2013, Zen 2017 and later). sim3fit/_core.py loads the best one this CPU runs (the tiny _cpu module
# tells), SIM3FIT_CORE=base|x86-64-v3 forces one. SIM3FIT_NATIVE=ON builds a single
# _core_native for this machine's CPU only (-march=native: AVX-512 where there is one).
option(SIM3FIT_NATIVE "Build one core for this machine's CPU only (-march=native) instead of the portable ones" OFF)

find_package(Python 3.10 COMPONENTS Interpreter Development.Module REQUIRED)
find_package(nanobind CONFIG REQUIRED)
find_package(OpenMP COMPONENTS CXX)

# The core as a C++ user would take it: headers only.
add_library(sim3fit_core INTERFACE)
target_include_directories(sim3fit_core INTERFACE ${CMAKE_CURRENT_SOURCE_DIR}/cpp/include)

set(SIM3FIT_BINDINGS
  cpp/bindings/module.cpp
  cpp/bindings/dense.cpp
  cpp/bindings/fit.cpp
  cpp/bindings/fns.cpp
  cpp/bindings/results.cpp
  cpp/bindings/robust.cpp
  cpp/bindings/stereo.cpp)

# One variant of the core: module `name`, `variant` its name in sim3fit._core.VARIANT, the rest
# of the arguments its compile options. Each has its own nanobind domain, so that two variants can
# be loaded side by side (the tests compare them).
function(sim3fit_add_core name variant)
  nanobind_add_module(${name} NOMINSIZE NB_DOMAIN ${name} ${SIM3FIT_BINDINGS})
  target_compile_definitions(${name} PRIVATE SIM3FIT_MODULE_NAME=${name} SIM3FIT_VARIANT="${variant}")
  target_link_libraries(${name} PRIVATE sim3fit_core)
  if(OpenMP_CXX_FOUND)
    target_link_libraries(${name} PRIVATE OpenMP::OpenMP_CXX)
  endif()
  # -O3 for the vectorised passes; no fast-math: NaN and infinity keep their meaning (the checks
  # depend on it), and the sums over points are vectorised by `omp simd` reductions instead.
  target_compile_options(${name} PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-O3 -fno-math-errno> ${ARGN})
  install(TARGETS ${name} LIBRARY DESTINATION sim3fit)
endfunction()

nanobind_add_module(_cpu NOMINSIZE cpp/bindings/cpu.cpp)
install(TARGETS _cpu LIBRARY DESTINATION sim3fit)

# The core's building blocks for the tests (3x3 SVD and eigen, the covariance check, the robust
# fit's pieces), apart so that the cores carry only what the package calls.
nanobind_add_module(_core_testing NOMINSIZE NB_DOMAIN _core_testing cpp/bindings/testing.cpp)
target_link_libraries(_core_testing PRIVATE sim3fit_core)
target_compile_options(_core_testing PRIVATE $<$<CXX_COMPILER_ID:GNU,Clang>:-O2>)
install(TARGETS _core_testing LIBRARY DESTINATION sim3fit)

include(CheckCXXCompilerFlag)
if(SIM3FIT_NATIVE)
  check_cxx_compiler_flag(-march=native SIM3FIT_HAS_MARCH_NATIVE)
  if(NOT SIM3FIT_HAS_MARCH_NATIVE)
    message(FATAL_ERROR "SIM3FIT_NATIVE=ON, but the compiler does not take -march=native")
  endif()
  sim3fit_add_core(_core_native native -march=native)
  set(SIM3FIT_STUB_MODULE _core_native)
else()
  sim3fit_add_core(_core_base base)
  set(SIM3FIT_STUB_MODULE _core_base)
  check_cxx_compiler_flag(-march=x86-64-v3 SIM3FIT_HAS_X86_64_V3)
  if(CMAKE_SYSTEM_PROCESSOR MATCHES "^(x86_64|AMD64|amd64)$" AND SIM3FIT_HAS_X86_64_V3)
    sim3fit_add_core(_core_x86_64_v3 x86-64-v3 -march=x86-64-v3)
  endif()
endif()

# Type stubs of the core for editors and type checkers (nanobind's stubgen on the module just built):
# sim3fit/_core.pyi, the interface of every variant; the package's own py.typed is in src/sim3fit/.
nanobind_add_stub(sim3fit_core_stub MODULE ${SIM3FIT_STUB_MODULE} OUTPUT _core.pyi EXCLUDE_VALUES
                  PYTHON_PATH $<TARGET_FILE_DIR:${SIM3FIT_STUB_MODULE}> DEPENDS ${SIM3FIT_STUB_MODULE})
install(FILES ${CMAKE_CURRENT_BINARY_DIR}/_core.pyi DESTINATION sim3fit)
