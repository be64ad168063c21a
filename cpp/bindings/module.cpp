// sim3fit._core: the compiled estimator behind the Python API. The bindings convert arrays and
// call the core (cpp/include/sim3fit/); they carry no policy — checks' codes become messages in
// the Python layer. Every computing function releases the GIL.
#include "bindings.hpp"

#include <sim3fit/parallel.hpp>

#include <pthread.h>

// Built once per variant (CMakeLists.txt): SIM3FIT_MODULE_NAME is _core_base, _core_x86_64_v3 or
// _core_native, SIM3FIT_VARIANT its name; sim3fit/_core.py loads one of them.
#ifndef SIM3FIT_MODULE_NAME
#define SIM3FIT_MODULE_NAME _core_base
#define SIM3FIT_VARIANT "base"
#endif

NB_MODULE(SIM3FIT_MODULE_NAME, m) {
  m.doc() = "A compiled core of sim3fit (private: use the sim3fit package; sim3fit._core chooses the variant).";
  // a forked child runs on one thread: OpenMP's pool does not survive fork (parallel.hpp)
  pthread_atfork(nullptr, nullptr, [] { sim3fit::forked_child_flag().store(true); });
  m.def("get_num_threads", &sim3fit::default_threads,
        "Threads used by batches and by single fits of at least THREADS_MIN_POINTS points.");
  m.def("set_num_threads", &sim3fit::set_default_threads, nb::arg("n"));
  m.attr("THREADS_MIN_POINTS") = sim3fit::kThreadsMinPoints;
  m.attr("CHUNK") = sim3fit::kChunk;
  m.attr("VARIANT") = SIM3FIT_VARIANT;
  bind_results(m);
  bind_fit(m);
  bind_fns(m);
  bind_stereo(m);
  bind_robust(m);
  bind_dense(m);
}
