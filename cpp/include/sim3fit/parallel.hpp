// The thread layer: passes over the points in fixed chunks, spread over OpenMP threads.
//
// Each chunk writes its own row of partial sums, and the rows are added in chunk order, so that a
// pass — and hence a whole fit — gives the same bits on any number of threads.
#pragma once

#include <algorithm>
#include <atomic>
#include <cstdint>
#include <cstdlib>
#include <thread>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace sim3fit {

constexpr int64_t kChunk = 4096;
// Single fits of at least this many points spread their passes over threads; below it the
// threads cost more than they save (benchmarks/).
constexpr int64_t kThreadsMinPoints = 20000;

inline int64_t n_chunks(int64_t n) { return std::max<int64_t>(1, (n + kChunk - 1) / kChunk); }

// The process-wide default thread count: SIM3FIT_NUM_THREADS if set, else the hardware's.
inline std::atomic<int>& default_threads_slot() {
  static std::atomic<int> slot([] {
    if (const char* env = std::getenv("SIM3FIT_NUM_THREADS")) {
      const int v = std::atoi(env);
      if (v >= 1) return v;
    }
    const unsigned hw = std::thread::hardware_concurrency();
    return hw ? static_cast<int>(hw) : 1;
  }());
  return slot;
}
inline int default_threads() { return default_threads_slot().load(std::memory_order_relaxed); }
inline void set_default_threads(int n) { default_threads_slot().store(std::max(1, n)); }

// OpenMP's thread pool (libgomp's) does not survive fork(): a parallel region in a forked child
// of a process that has used the pool waits forever. A program that forks marks its children
// (the Python module does so with pthread_atfork), and in them every pass runs on one thread.
inline std::atomic<bool>& forked_child_flag() {
  static std::atomic<bool> flag(false);
  return flag;
}
inline int usable_threads(int requested) {
  return forked_child_flag().load(std::memory_order_relaxed) ? 1 : std::max(requested, 1);
}

// The passes over the n points of one problem: fixed chunks of kChunk, one row of partial results
// per chunk, on `threads` threads when n is at least kThreadsMinPoints (serially otherwise).
class Passes {
 public:
  static constexpr int kMaxWidth = 64;

  Passes(int64_t n, int threads)
      : n_(n), nch_(n_chunks(n)), threads_(n >= kThreadsMinPoints ? usable_threads(threads) : 1) {}

  int64_t chunks() const { return nch_; }

  // The rows (chunks() of them, `width` doubles each) of body(start, stop, row) over the chunks.
  template <class Body>
  const double* rows(int width, Body&& body) {
    if (nch_ == 1) {  // no allocation for small problems
      body(int64_t(0), n_, small_);
      return small_;
    }
    parts_.resize(static_cast<size_t>(nch_ * width));
    double* rows = parts_.data();
    const int64_t n = n_, nch = nch_;
#ifdef _OPENMP
    const int nt = static_cast<int>(std::min<int64_t>(std::max(threads_, 1), nch));
#pragma omp parallel for schedule(static) num_threads(nt) if (nt > 1)
    for (int64_t k = 0; k < nch; ++k) body(k * kChunk, std::min(n, (k + 1) * kChunk), rows + k * width);
#else
    for (int64_t k = 0; k < nch; ++k) body(k * kChunk, std::min(n, (k + 1) * kChunk), rows + k * width);
#endif
    return rows;
  }

  // out[0:width] = the sum of the rows, in chunk order.
  template <class Body>
  void sum(int width, Body&& body, double* out) {
    if (nch_ == 1) {  // one chunk: its row is the sum (0 + x == x: the same bits as below)
      body(int64_t(0), n_, out);
      return;
    }
    const double* r = rows(width, body);
    for (int j = 0; j < width; ++j) out[j] = 0.0;
    for (int64_t k = 0; k < nch_; ++k)
      for (int j = 0; j < width; ++j) out[j] += r[k * width + j];
  }

 private:
  int64_t n_, nch_;
  int threads_;
  double small_[kMaxWidth];
  std::vector<double> parts_;
};

// body(b) for b in [0, count), on up to `threads` threads (problems of a batch; dynamic schedule,
// since problems converge in different numbers of iterations).
template <class Body>
void parallel_for(int64_t count, int threads, Body&& body) {
#ifdef _OPENMP
  const int nt = static_cast<int>(std::min<int64_t>(usable_threads(threads), std::max<int64_t>(count, 1)));
#pragma omp parallel for schedule(dynamic, 16) num_threads(nt) if (nt > 1)
  for (int64_t b = 0; b < count; ++b) body(b);
#else
  (void)threads;
  for (int64_t b = 0; b < count; ++b) body(b);
#endif
}

}  // namespace sim3fit
