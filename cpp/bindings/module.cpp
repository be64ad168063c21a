// sim3fit._core: the compiled estimator behind the Python API. The bindings convert arrays and
// call the core (cpp/include/sim3fit/); they carry no policy — checks' codes become messages in
// the Python layer. Every computing function releases the GIL.
#include "bindings.hpp"

#include <sim3fit/parallel.hpp>

#include <pthread.h>

NB_MODULE(_core, m) {
  m.doc() = "The compiled core of sim3fit (private: use the sim3fit package).";
  // a forked child runs on one thread: OpenMP's pool does not survive fork (parallel.hpp)
  pthread_atfork(nullptr, nullptr, [] { sim3fit::forked_child_flag().store(true); });
  m.def("get_num_threads", &sim3fit::default_threads,
        "Threads used by batches and by single fits of at least THREADS_MIN_POINTS points.");
  m.def("set_num_threads", &sim3fit::set_default_threads, nb::arg("n"));
  m.attr("THREADS_MIN_POINTS") = sim3fit::kThreadsMinPoints;
  m.attr("CHUNK") = sim3fit::kChunk;
#ifdef SIM3FIT_NATIVE_BUILD
  m.attr("NATIVE_BUILD") = true;  // compiled with -march=native: for this CPU family only
#else
  m.attr("NATIVE_BUILD") = false;
#endif
  bind_fit(m);
  bind_fns(m);
  bind_stereo(m);
  bind_robust(m);
}
