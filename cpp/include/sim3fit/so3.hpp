// SO(3) and the update (32). ω is a LEFT perturbation: R ← exp([ω]×)·R, ω in radians.
#pragma once

#include <cmath>

#include "linalg.hpp"

namespace sim3fit {

// exp([ω]×) by Rodrigues' formula (33); a Taylor form below 1e-8 rad avoids 0/0.
inline void rodrigues(const double* w, Mat3 out) {
  const double th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
  const double th = std::sqrt(th2);
  double a, b;
  if (th < 1e-8) {
    a = 1.0 - th2 / 6.0;
    b = 0.5 - th2 / 24.0;
  } else {
    a = std::sin(th) / th;
    b = (1.0 - std::cos(th)) / th2;
  }
  out[0][0] = 1.0 - b * (w[1] * w[1] + w[2] * w[2]);
  out[1][1] = 1.0 - b * (w[0] * w[0] + w[2] * w[2]);
  out[2][2] = 1.0 - b * (w[0] * w[0] + w[1] * w[1]);
  out[0][1] = -a * w[2] + b * w[0] * w[1];
  out[1][0] = a * w[2] + b * w[0] * w[1];
  out[0][2] = a * w[1] + b * w[0] * w[2];
  out[2][0] = -a * w[1] + b * w[0] * w[2];
  out[1][2] = -a * w[0] + b * w[1] * w[2];
  out[2][1] = a * w[0] + b * w[1] * w[2];
}

// One Newton–Schulz step of the polar decomposition, R ← R(3I − RᵀR)/2: squares the (tiny)
// deviation from orthonormality that products of rotations accumulate by rounding.
inline void reorthonormalise(const Mat3 R, Mat3 out) {
  double RtR[3][3], M[3][3];
  matmul3(R, R, RtR, true, false);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) M[i][j] = (i == j ? 3.0 : 0.0) - RtR[i][j];
  matmul3(R, M, out);
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) out[i][j] *= 0.5;
}

}  // namespace sim3fit
