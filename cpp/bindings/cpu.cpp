// sim3fit._cpu: which of the compiled cores this CPU can run (sim3fit/_core.py chooses one). A
// module apart, without types, so that choosing loads no core but the chosen one.
#include <nanobind/nanobind.h>

namespace nb = nanobind;

namespace {

// x86-64-v3 (AVX, AVX2, BMI1, BMI2, FMA, F16C, LZCNT, MOVBE; Haswell 2013, Zen 2017 and later),
// the level of the _core_x86_64_v3 variant. libgcc's and compiler-rt's checks include the OS's
// support of the AVX registers (XGETBV).
bool supports_x86_64_v3() {
#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx") && __builtin_cpu_supports("avx2") && __builtin_cpu_supports("bmi") &&
         __builtin_cpu_supports("bmi2") && __builtin_cpu_supports("fma") && __builtin_cpu_supports("f16c") &&
         __builtin_cpu_supports("movbe");
#else
  return false;
#endif
}

}  // namespace

NB_MODULE(_cpu, m) {
  m.doc() = "Which compiled core of sim3fit this CPU runs (private).";
  m.def("supports_x86_64_v3", &supports_x86_64_v3, "True on an x86-64 CPU with AVX2, FMA and BMI2 (x86-64-v3).");
}
