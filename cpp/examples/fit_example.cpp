// The core used from C++ alone (no Python): Method 3 on a small problem with per-point
// covariances, printing the estimate, J and the standard errors. Build:
//   c++ -std=c++17 -O2 -fopenmp-simd -I cpp/include cpp/examples/fit_example.cpp -o fit_example
// (-fopenmp instead for threads over the points of large problems and over a batch).
#include <sim3fit/fit.hpp>

#include <cmath>
#include <cstdio>
#include <vector>

int main() {
  // dst = s·R·src + t with R = 90° about z, t = (1, 2, 3), s = 2, and exact data.
  const int n = 6;
  const double src[n][3] = {{0, 0, 0}, {1, 0, 0}, {0, 1, 0}, {0, 0, 1}, {1, 1, 0}, {0, 1, 1}};
  std::vector<double> s(3 * n), d(3 * n), V(9 * n, 0.0), W(9 * n, 0.0);
  for (int i = 0; i < n; ++i) {
    const double x = src[i][0], y = src[i][1], z = src[i][2];
    s[3 * i] = x; s[3 * i + 1] = y; s[3 * i + 2] = z;
    d[3 * i] = 2 * -y + 1; d[3 * i + 1] = 2 * x + 2; d[3 * i + 2] = 2 * z + 3;
    for (int k = 0; k < 3; ++k) {
      V[9 * i + 4 * k] = 1e-4 * (1 + k);  // anisotropic, per point
      W[9 * i + 4 * k] = 4e-4;
    }
  }
  d[0] += 1e-3;  // a little noise, so that J > 0
  const sim3fit::Problem p{s.data(), d.data(), V.data(), W.data(), n, 9, 9};
  sim3fit::FitResult r;
  sim3fit::fit_ml(p, 7, 100, 0.0, 1, r);
  if (r.info.code != sim3fit::kOk || r.info.status != sim3fit::kConverged) {
    std::printf("problem %d, status %d\n", r.info.code, r.info.status);
    return 1;
  }
  std::printf("s = %.9f\nt = %.9f %.9f %.9f\nR[0] = %.9f %.9f %.9f\nJ = %.6g (%d iterations)\n", r.s, r.t[0],
              r.t[1], r.t[2], r.R[0][0], r.R[0][1], r.R[0][2], r.cost, r.info.iterations);
  std::printf("a-priori std errors of t: %.3g %.3g %.3g\n", std::sqrt(r.cov[7 * 3 + 3]), std::sqrt(r.cov[7 * 4 + 4]),
              std::sqrt(r.cov[7 * 5 + 5]));
  return 0;
}
