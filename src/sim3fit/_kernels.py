"""Private compiled kernels for the Mahalanobis cost (9) and its Levenberg–Marquardt minimisation (§5).

All compiled code of the estimator lives in this one file on purpose: numba invalidates its cache
per source file, and a kernel cached against an older version of a kernel it calls in another file
can crash. No policy lives here: inputs are validated C-contiguous float64 arrays, and trouble is returned as
a status code that the public layer turns into a message.

Frame. The kernels work in a *normalised* frame, u = (r - c)/a and u' = (r' - c')/b, computed on
the fly from the user's arrays (no copies of the inputs). In that frame the model is
u' = σ·R·u + τ with σ = s·a/b and τ = (s·R·c + t - c')/b, the covariances become V/a² and V'/b²,
and J is *exactly* the same number as in the user's frame (the factor b² cancels between e and W).
The centred, unit-RMS frame keeps J, its gradient and H well conditioned for ECEF-size data.

Parameters are ordered (ω, τ, σ) as in eq. (30); ω is a left perturbation R <- exp([ω]×)R (32).
A problem with `nfree` = 7 estimates all of them, 6 keeps σ fixed (rigid), 3 keeps τ and σ fixed
(rotation only).

Covariances are passed as (N, 3, 3) arrays or as one shared (1, 3, 3) array; only the upper triangle
is read (the public layer checks symmetry).
"""

import numpy as np
from numba import njit, prange

# Layout of one accumulator row: J, J-scale, number of singular points, gradient (7), H (7x7).
_J, _JSCALE, _NBAD, _G = 0, 1, 2, 3
_H = _G + 7
NACC = _H + 49

# Status codes of the LM driver.
CONVERGED = 0
MAX_ITER = 1
STALLED = 2
SINGULAR_WEIGHT = 3
NONFINITE = 4
SINGULAR_HESSIAN = 5

# J below this multiple of eps²·(the size J would have if residuals were as large as the data) is
# rounding noise: the data fit exactly as far as float64 can tell.
_FLOOR_FACTOR = 1e4 * np.finfo(np.float64).eps ** 2
_PIVOT_TOL = 1e-14
# Relative rounding of a sum of N positive terms (J), generously: changes below it are noise.
_JROUND = 64 * np.finfo(np.float64).eps
# When rounding stops LM before the requested gtol, the gradient must still satisfy this.
_GTOL_LIMIT = 1e-8
_POLISH_STEPS = 6
# Correct the Gauss–Newton model by secant updates (_secant_update).
_SECANT = True
# Iterations of Gauss–Newton LM before the exact Hessian takes over.
_EXACT_AFTER = 12


# Reassociation lets LLVM vectorise the sums over points (SIMD across points); no other
# fast-math flag is set, so NaN and infinity keep their meaning (the checks depend on it).
_FASTMATH = {"reassoc", "contract"}


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, start, stop, out):
    """One fused pass over points [start, stop): J (9), its exact gradient and the Gauss–Newton H.

    Per point, with q = R u, e = u' - σq - τ, P = R V Rᵀ, W = (σ²P + V')⁻¹ (8), y = W e:
      J     += ½ eᵀ W e                                   (9)
      ∇ω J  += σ y × (q + σ P y)                          (19)
      ∇τ J  += -y                                         (20)
      ∂J/∂σ += -(q·y) - σ yᵀ P y      (20) plus the term from ∂W/∂σ that (20) omits (NOTES, erratum 1)
      H     += Aᵀ W A,  A = ∂e/∂(ω, τ, σ) = [σ[q]×, -I, -q]   (22), (23), (27), (28), (29) without
               the spurious factor s in (29) (NOTES, erratum 2)
    Written out block by block, AᵀWA is: ττ: W; τσ: Wq; σσ: qᵀWq; ωτ: σ[q]×W; ωσ: σ q×(Wq);
    ωω: -σ²[q]×W[q]×. Only sums of per-point terms are accumulated, σ and σ² are applied once.

    The loop body has no branches and no temporaries, so that it vectorises across points: W is
    the cofactor inverse of M = σ²P + V' scaled to unit trace (no overflow or underflow for any
    covariance size the checks admit), and a point whose M is singular (a Cholesky pivot of the
    scaled M at or below _PIVOT_TOL) gets W = 0 and is counted in nbad.
    """
    r00 = R[0, 0]; r01 = R[0, 1]; r02 = R[0, 2]
    r10 = R[1, 0]; r11 = R[1, 1]; r12 = R[1, 2]
    r20 = R[2, 0]; r21 = R[2, 1]; r22 = R[2, 2]
    ia2 = inv_a * inv_a
    ib2 = inv_b * inv_b
    s2 = sigma * sigma
    ss = 0 if Vs.shape[0] == 1 else 1
    sd = 0 if Vd.shape[0] == 1 else 1
    cs0 = csrc[0]; cs1 = csrc[1]; cs2 = csrc[2]
    cd0 = cdst[0]; cd1 = cdst[1]; cd2 = cdst[2]
    t0 = tau[0]; t1 = tau[1]; t2 = tau[2]
    tol = _PIVOT_TOL
    J = 0.0; jscale = 0.0; nbad = 0.0
    g0 = 0.0; g1 = 0.0; g2 = 0.0; g3 = 0.0; g4 = 0.0; g5 = 0.0; g6 = 0.0
    W00 = 0.0; W01 = 0.0; W02 = 0.0; W11 = 0.0; W12 = 0.0; W22 = 0.0
    P0 = 0.0; P1 = 0.0; P2 = 0.0; Q = 0.0
    X00 = 0.0; X01 = 0.0; X02 = 0.0; X10 = 0.0; X11 = 0.0; X12 = 0.0; X20 = 0.0; X21 = 0.0; X22 = 0.0
    C0 = 0.0; C1 = 0.0; C2 = 0.0
    Y00 = 0.0; Y01 = 0.0; Y02 = 0.0; Y11 = 0.0; Y12 = 0.0; Y22 = 0.0
    for i in range(start, stop):
        ux = (src[i, 0] - cs0) * inv_a
        uy = (src[i, 1] - cs1) * inv_a
        uz = (src[i, 2] - cs2) * inv_a
        vx = (dst[i, 0] - cd0) * inv_b
        vy = (dst[i, 1] - cd1) * inv_b
        vz = (dst[i, 2] - cd2) * inv_b
        qx = r00 * ux + r01 * uy + r02 * uz
        qy = r10 * ux + r11 * uy + r12 * uz
        qz = r20 * ux + r21 * uy + r22 * uz
        ex = vx - sigma * qx - t0
        ey = vy - sigma * qy - t1
        ez = vz - sigma * qz - t2
        j = i * ss
        c00 = Vs[j, 0, 0] * ia2; c01 = Vs[j, 0, 1] * ia2; c02 = Vs[j, 0, 2] * ia2
        c11 = Vs[j, 1, 1] * ia2; c12 = Vs[j, 1, 2] * ia2; c22 = Vs[j, 2, 2] * ia2
        a00 = r00 * c00 + r01 * c01 + r02 * c02
        a01 = r00 * c01 + r01 * c11 + r02 * c12
        a02 = r00 * c02 + r01 * c12 + r02 * c22
        a10 = r10 * c00 + r11 * c01 + r12 * c02
        a11 = r10 * c01 + r11 * c11 + r12 * c12
        a12 = r10 * c02 + r11 * c12 + r12 * c22
        a20 = r20 * c00 + r21 * c01 + r22 * c02
        a21 = r20 * c01 + r21 * c11 + r22 * c12
        a22 = r20 * c02 + r21 * c12 + r22 * c22
        p00 = a00 * r00 + a01 * r01 + a02 * r02
        p01 = a00 * r10 + a01 * r11 + a02 * r12
        p02 = a00 * r20 + a01 * r21 + a02 * r22
        p11 = a10 * r10 + a11 * r11 + a12 * r12
        p12 = a10 * r20 + a11 * r21 + a12 * r22
        p22 = a20 * r20 + a21 * r21 + a22 * r22
        k = i * sd
        m00 = s2 * p00 + Vd[k, 0, 0] * ib2
        m01 = s2 * p01 + Vd[k, 0, 1] * ib2
        m02 = s2 * p02 + Vd[k, 0, 2] * ib2
        m11 = s2 * p11 + Vd[k, 1, 1] * ib2
        m12 = s2 * p12 + Vd[k, 1, 2] * ib2
        m22 = s2 * p22 + Vd[k, 2, 2] * ib2
        # scale to unit trace, inverse by cofactors
        f = 1.0 / (m00 + m11 + m22)
        n00 = m00 * f; n01 = m01 * f; n02 = m02 * f; n11 = m11 * f; n12 = m12 * f; n22 = m22 * f
        k00 = n11 * n22 - n12 * n12
        k01 = n02 * n12 - n01 * n22
        k02 = n01 * n12 - n02 * n11
        k11 = n00 * n22 - n02 * n02
        k12 = n01 * n02 - n00 * n12
        k22 = n00 * n11 - n01 * n01
        det = n00 * k00 + n01 * k01 + n02 * k02
        ok = (n00 > tol) & (k22 > tol * n00) & (det > tol * k22)
        h = f / det
        if not ok:
            h = 0.0
        nbad += 0.0 if ok else 1.0
        w00 = k00 * h; w01 = k01 * h; w02 = k02 * h; w11 = k11 * h; w12 = k12 * h; w22 = k22 * h
        yx = w00 * ex + w01 * ey + w02 * ez
        yy = w01 * ex + w11 * ey + w12 * ez
        yz = w02 * ex + w12 * ey + w22 * ez
        J += ex * yx + ey * yy + ez * yz
        jscale += (vx * vx + vy * vy + vz * vz + s2 * (qx * qx + qy * qy + qz * qz)) * (w00 + w11 + w22)
        pyx = p00 * yx + p01 * yy + p02 * yz
        pyy = p01 * yx + p11 * yy + p12 * yz
        pyz = p02 * yx + p12 * yy + p22 * yz
        zx = qx + sigma * pyx
        zy = qy + sigma * pyy
        zz = qz + sigma * pyz
        g0 += yy * zz - yz * zy
        g1 += yz * zx - yx * zz
        g2 += yx * zy - yy * zx
        g3 -= yx
        g4 -= yy
        g5 -= yz
        g6 -= qx * yx + qy * yy + qz * yz + sigma * (yx * pyx + yy * pyy + yz * pyz)
        W00 += w00; W01 += w01; W02 += w02; W11 += w11; W12 += w12; W22 += w22
        wq0 = w00 * qx + w01 * qy + w02 * qz
        wq1 = w01 * qx + w11 * qy + w12 * qz
        wq2 = w02 * qx + w12 * qy + w22 * qz
        P0 += wq0; P1 += wq1; P2 += wq2
        Q += qx * wq0 + qy * wq1 + qz * wq2
        # X = [q]x W
        x00 = qy * w02 - qz * w01; x01 = qy * w12 - qz * w11; x02 = qy * w22 - qz * w12
        x10 = qz * w00 - qx * w02; x11 = qz * w01 - qx * w12; x12 = qz * w02 - qx * w22
        x20 = qx * w01 - qy * w00; x21 = qx * w11 - qy * w01; x22 = qx * w12 - qy * w02
        X00 += x00; X01 += x01; X02 += x02; X10 += x10; X11 += x11; X12 += x12; X20 += x20; X21 += x21; X22 += x22
        C0 += qy * wq2 - qz * wq1; C1 += qz * wq0 - qx * wq2; C2 += qx * wq1 - qy * wq0
        # Y = X [q]x (H_ww = -sigma^2 Y)
        Y00 += x01 * qz - x02 * qy
        Y01 += -x00 * qz + x02 * qx
        Y02 += x00 * qy - x01 * qx
        Y11 += -x10 * qz + x12 * qx
        Y12 += x10 * qy - x11 * qx
        Y22 += x20 * qy - x21 * qx
    out[_J] = 0.5 * J
    out[_JSCALE] = jscale / 6.0
    out[_NBAD] = nbad
    g = out[_G:_G + 7]
    g[0] = sigma * g0; g[1] = sigma * g1; g[2] = sigma * g2
    g[3] = g3; g[4] = g4; g[5] = g5; g[6] = g6
    H = out[_H:_H + 49].reshape(7, 7)
    s2 = sigma * sigma
    H[0, 0] = -s2 * Y00; H[0, 1] = -s2 * Y01; H[0, 2] = -s2 * Y02
    H[1, 1] = -s2 * Y11; H[1, 2] = -s2 * Y12; H[2, 2] = -s2 * Y22
    H[0, 3] = sigma * X00; H[0, 4] = sigma * X01; H[0, 5] = sigma * X02
    H[1, 3] = sigma * X10; H[1, 4] = sigma * X11; H[1, 5] = sigma * X12
    H[2, 3] = sigma * X20; H[2, 4] = sigma * X21; H[2, 5] = sigma * X22
    H[0, 6] = sigma * C0; H[1, 6] = sigma * C1; H[2, 6] = sigma * C2
    H[3, 3] = W00; H[3, 4] = W01; H[3, 5] = W02; H[4, 4] = W11; H[4, 5] = W12; H[5, 5] = W22
    H[3, 6] = P0; H[4, 6] = P1; H[5, 6] = P2; H[6, 6] = Q
    for r in range(7):
        for c in range(r):
            H[r, c] = H[c, r]


# ==================================================================================================
# Reverse communication. Every pass over the points is done by a *driver*, never by the pipeline
# itself: the pipelines below (_lm_steps, _ml_steps, _iso_steps) are generators that yield a
# request kind (REQ_*) with its parameters in the buffers rv, rR whenever they need a pass, and
# read the per-chunk results from `parts` when they resume. The serial drivers run the chunks in
# a loop, the threaded drivers in a prange. This is how the threads over points are made safe
# from numba's cache: a cached function that calls a parallel=True one crashes when reloaded
# (numba issue #8578, seen here in CI), so the prange must sit in the body of a top-level kernel,
# while the logic of the fit exists once, serial.
#
# The points are cut into fixed chunks of CHUNK and the chunk results are summed in chunk order,
# so a fit gives bit-identical results on any number of threads.
#
# The generators themselves are not cached (their callers are, with the generator code inside):
# numba does not register a generator loaded from its cache, and compiling a new caller of it
# then fails with a KeyError in get_generator_impl (numba 0.68).
# ==================================================================================================

CHUNK = 4096

REQ_EVAL = 1      # J, gradient, H at (rR[0], rv[RV_TAU], σ) in the frame of rv: accumulate_range
REQ_CHECK = 2     # input checks and sums of points and covariances: _check_chunk
REQ_SCATTER = 3   # scatter of src and dst about the centroids and their cross moment: _scatter_chunk
REQ_ALONG = 4     # spreads along the principal axes rR[1] (src) and rR[2] (dst): _along_chunk
REQ_COV1 = 5      # Method 1's first-order covariance: _cov1_chunk

# rows of the request buffer rv (8, 3)
RV_C, RV_CP, RV_TAU, RV_SCAL, RV_ISO, RV_RC = 0, 1, 2, 3, 4, 5
NRV = 8


@njit(cache=True, nogil=True, error_model="numpy")
def n_chunks(n):
    return max(1, (n + CHUNK - 1) // CHUNK)


@njit(cache=True, nogil=True, error_model="numpy")
def _sum_rows(parts, nch, width, out):
    """out[:width] = Σ_k parts[k, :width], in chunk order."""
    for j in range(width):
        out[j] = 0.0
    for k in range(nch):
        for j in range(width):
            out[j] += parts[k, j]


@njit(cache=True, nogil=True, error_model="numpy")
def evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, out):
    """J, gradient and H at (R, τ, σ), over all points, chunk by chunk exactly as the drivers
    sum them (so the same state gives the same bits here and in a fit)."""
    n = src.shape[0]
    if n <= CHUNK:  # one chunk: its row is the sum (0 + x == x, so the same bits as the drivers)
        accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, 0 * n, n, out)
        return
    part = np.empty(NACC)
    for j in range(NACC):
        out[j] = 0.0
    for k in range(n_chunks(n)):
        accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma,
                         k * CHUNK, min(n, (k + 1) * CHUNK), part)
        for j in range(NACC):
            out[j] += part[j]


@njit(cache=True, nogil=True, error_model="numpy")
def rodrigues(w, out):
    """exp([ω]×) by Rodrigues' formula (33); a Taylor form below 1e-8 rad avoids 0/0."""
    th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
    th = np.sqrt(th2)
    if th < 1e-8:
        a = 1.0 - th2 / 6.0
        b = 0.5 - th2 / 24.0
    else:
        a = np.sin(th) / th
        b = (1.0 - np.cos(th)) / th2
    out[0, 0] = 1.0 - b * (w[1] * w[1] + w[2] * w[2])
    out[1, 1] = 1.0 - b * (w[0] * w[0] + w[2] * w[2])
    out[2, 2] = 1.0 - b * (w[0] * w[0] + w[1] * w[1])
    out[0, 1] = -a * w[2] + b * w[0] * w[1]
    out[1, 0] = a * w[2] + b * w[0] * w[1]
    out[0, 2] = a * w[1] + b * w[0] * w[2]
    out[2, 0] = -a * w[1] + b * w[0] * w[2]
    out[1, 2] = -a * w[0] + b * w[1] * w[2]
    out[2, 1] = a * w[0] + b * w[1] * w[2]


@njit(cache=True, nogil=True, error_model="numpy")
def cholesky_solve(A, b, n, x, L):
    """Solve A[:n,:n] x = b[:n] for symmetric positive-definite A; False if A is not PD.
    L (at least n×n) is workspace for the factor, so that the LM's loop allocates nothing."""
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not (acc > 1e-300):
                    return False
                L[i, i] = np.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    for i in range(n):  # L y = b, y kept in x
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * x[k]
        x[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):  # Lᵀ x = y, in place
        acc = x[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _jtol(J, jscale):
    """Changes of J below this are rounding: relative rounding of the sum, the cross term of the
    residuals' own rounding (e is computed to ~eps of the centred data: 2·|e|·δe), and the floor."""
    eps = 2.220446049250313e-16
    return _JROUND * J + 8.0 * eps * np.sqrt(max(J, 0.0) * jscale) + _FLOOR_FACTOR * jscale


@njit(cache=True, nogil=True, error_model="numpy")
def _decrement(Hs, g, n, work, L):
    """Newton decrement gᵀHs⁻¹g (twice the decrease a Newton step predicts); -1 if Hs is not PD."""
    if not cholesky_solve(Hs, g, n, work, L):
        return -1.0
    d = 0.0
    for i in range(n):
        d += g[i] * work[i]
    return d


@njit(cache=True, nogil=True, error_model="numpy")
def _move(R, tau, sigma, delta, Rt, taut):
    """The update (32): Rt = exp([δω]×)R, taut = τ + δτ; returns σ + δσ."""
    dR = np.empty((3, 3))
    rodrigues(delta[0:3], dR)
    for r in range(3):
        for c in range(3):
            Rt[r, c] = dR[r, 0] * R[0, c] + dR[r, 1] * R[1, c] + dR[r, 2] * R[2, c]
        taut[r] = tau[r] + delta[3 + r]
    return sigma + delta[6]


@njit(cache=True, nogil=True, error_model="numpy")
def _model_hessian(acc, S, out):
    """out = H_GN(acc) + S, the corrected Gauss–Newton model (no temporary array)."""
    for i in range(7):
        for j in range(7):
            out[i, j] = acc[_H + 7 * i + j] + S[i, j]


@njit(cache=True, nogil=True, error_model="numpy")
def _secant_update(S, acc, trial, delta, n):
    """Structured secant update of the correction S to the Gauss–Newton model (after Dennis, Gay &
    Welsch's NL2SOL): make (H_GN(new) + S) δ = y hold for the accepted step δ, y the change of the
    exact gradient, by a symmetric rank-2 change of S, sized down first when S overshoots.

    Gauss–Newton misses the curvature from W's dependence on R and s, which is of the order of the
    residuals; it converges linearly at a rate of that order. The correction learns the missing
    part from the gradients the LM computes anyway, making the convergence superlinear."""
    y = np.empty(n)
    z = np.empty(n)
    Sd = np.empty(n)
    ys = 0.0
    yy = 0.0
    dd = 0.0
    for i in range(n):
        y[i] = trial[_G + i] - acc[_G + i]
        hd = 0.0
        for j in range(n):
            hd += trial[_H + 7 * i + j] * delta[j]
        z[i] = y[i] - hd  # what S δ should be
        ys += y[i] * delta[i]
        yy += y[i] * y[i]
        dd += delta[i] * delta[i]
    if not (ys > 1e-12 * np.sqrt(yy * dd)):
        return
    dz = 0.0
    dSd = 0.0
    for i in range(n):
        acc_i = 0.0
        for j in range(n):
            acc_i += S[i, j] * delta[j]
        Sd[i] = acc_i
        dz += delta[i] * z[i]
        dSd += delta[i] * acc_i
    if dSd != 0.0:
        size = min(1.0, abs(dz / dSd))
        for i in range(n):
            Sd[i] *= size
            for j in range(n):
                S[i, j] *= size
    vd = 0.0
    v = np.empty(n)
    for i in range(n):
        v[i] = z[i] - Sd[i]
        vd += v[i] * delta[i]
    for i in range(n):
        for j in range(n):
            S[i, j] += (v[i] * y[j] + y[i] * v[j]) / ys - vd * y[i] * y[j] / (ys * ys)


@njit(cache=True, nogil=True, error_model="numpy")
def _frame(c, inv_a, cp, inv_b):
    """The normalising frame as _ask_eval takes it: rows c, c', (1/a, 1/b, -)."""
    frame = np.zeros((3, 3))
    frame[0] = c
    frame[1] = cp
    frame[2, 0] = inv_a
    frame[2, 1] = inv_b
    return frame


@njit(cache=True, nogil=True, error_model="numpy")
def _pass_buffers(n):
    """(number of chunks, parts, rv, rR): what a driver and its pipeline share for n points."""
    nch = n_chunks(n)
    return nch, np.empty((nch, NACC)), np.zeros((NRV, 3)), np.zeros((3, 3, 3))


@njit(cache=True, nogil=True, error_model="numpy")
def _ask_eval(direct, P, Q, V1, V2, frame, R, tau, sigma, rv, rR, out):
    """J, gradient and H at (R, τ, σ) of the points (P, Q, V1, V2) in `frame` (rows c, c',
    (1/a, 1/b, -)), or a request for them. `direct`: computed here, serially, into out, and False
    is returned. Otherwise the request for one REQ_EVAL pass is written into rv, rR and True is
    returned: the caller yields REQ_EVAL and then sums the parts into out (same sums either way)."""
    if direct:
        evaluate(P, Q, V1, V2, frame[0], frame[2, 0], frame[1], frame[2, 1], R, tau, sigma, out)
        return False
    for k in range(3):
        rv[RV_C, k] = frame[0, k]
        rv[RV_CP, k] = frame[1, k]
        rv[RV_TAU, k] = tau[k]
        for j in range(3):
            rR[0, k, j] = R[k, j]
    rv[RV_SCAL, 0] = frame[2, 0]
    rv[RV_SCAL, 1] = frame[2, 1]
    rv[RV_SCAL, 2] = sigma
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def _ask_pass(kind, direct, src, dst, Vs, Vd, rv, rR, parts, nch):
    """The pass `kind` over all chunks, done here serially when `direct` (False returned), or
    left to the caller to yield (True returned)."""
    if not direct:
        return True
    n = src.shape[0]
    for k in range(nch):
        _service(kind, src, dst, Vs, Vd, rv, rR, k * CHUNK, min(n, (k + 1) * CHUNK), parts[k])
    return False


@njit(nogil=True, error_model="numpy")  # a generator: see "Reverse communication"
def _fd_hessian_steps(direct, P, Q, V1, V2, frame, R, tau, sigma, nfree, rv, rR, parts, nch, Hs):
    """The exact Hessian, by central differences of the exact gradient through the update (32).

    Used once the Gauss–Newton model converges slowly: it neglects the curvature that comes from
    W depending on R and s, which matters when the residuals are large (a misfitting model).
    The step is small because W can vary quickly: with covariances of condition κ a rotation by h
    changes W by ~h·sqrt(κ), so h = 1e-7 keeps the truncation error small up to κ ~ 1e8 while the
    rounding error, ~eps/h relative, stays near 1e-9."""
    h = 1e-7
    delta = np.zeros(7)
    Rt = np.empty((3, 3))
    taut = np.empty(3)
    gp = np.empty(NACC)
    gm = np.empty(NACC)
    for i in range(nfree):
        delta[:] = 0.0
        delta[i] = h
        sp = _move(R, tau, sigma, delta, Rt, taut)
        if _ask_eval(direct, P, Q, V1, V2, frame, Rt, taut, sp, rv, rR, gp):
            yield REQ_EVAL
            _sum_rows(parts, nch, NACC, gp)
        delta[i] = -h
        sm = _move(R, tau, sigma, delta, Rt, taut)
        if _ask_eval(direct, P, Q, V1, V2, frame, Rt, taut, sm, rv, rR, gm):
            yield REQ_EVAL
            _sum_rows(parts, nch, NACC, gm)
        for j in range(nfree):
            Hs[j, i] = (gp[_G + j] - gm[_G + j]) / (2.0 * h)
    for i in range(nfree):
        for j in range(i):
            v = 0.5 * (Hs[i, j] + Hs[j, i])
            Hs[i, j] = v
            Hs[j, i] = v


@njit(nogil=True, error_model="numpy")  # a generator: see "Reverse communication"
def _lm_steps(direct, P, Q, V1, V2, frame, R0, tau0, sigma0, nfree, max_iter, gtol,
              rv, rR, parts, nch, R, tau, state, acc):
    """Levenberg–Marquardt of §5 on (ω, τ, σ)[:nfree], started at (R0, τ0, σ0); a generator of
    evaluation requests (see _ask_eval). Leaves the final (R, τ) in R, tau, (σ, iterations,
    status) in state and the accumulator row at the final state in acc (never re-evaluated).

    Steps (31)–(33): solve (H + C·D[H]) δ = -∇J with C starting at 1e-4, divided by 10 after an
    accepted step and multiplied by 10 after a rejected one; R <- exp([δω]×)R, τ += δτ, σ += δσ.
    H is the Gauss–Newton Hessian (30); after _EXACT_AFTER iterations without convergence
    (large residuals, where Gauss–Newton is slow) the exact Hessian replaces it.
    The paper's absolute test |J̃ - J| < 1e-10 is replaced by a relative one that also bounds the
    gradient: stop when the Newton decrement gᵀH⁻¹g, twice the decrease of J that a Newton step
    predicts, is below gtol·J (with J at the rounding floor counting as zero); when J can no
    longer be lowered measurably, a few undamped steps polish the gradient.
    """
    trial = np.empty(NACC)
    R[:, :] = R0
    tau[:] = tau0
    sigma = sigma0
    Rt = np.empty((3, 3))
    taut = np.empty(3)
    delta = np.zeros(7)
    work = np.zeros(7)
    Hs = np.zeros((7, 7))
    Hd = np.empty((7, 7))
    Lw = np.empty((7, 7))  # Cholesky workspace
    rhs = np.empty(7)
    state[0] = sigma
    state[1] = 0
    if _ask_eval(direct, P, Q, V1, V2, frame, R, tau, sigma, rv, rR, acc):
        yield REQ_EVAL
        _sum_rows(parts, nch, NACC, acc)
    if acc[_NBAD] > 0:
        state[2] = SINGULAR_WEIGHT
        return
    if not np.isfinite(acc[_J]):
        state[2] = NONFINITE
        return

    C = 1e-4
    status = MAX_ITER
    it = 0
    exact = False
    S = np.zeros((7, 7))  # secant correction of the Gauss–Newton model (see _secant_update)
    while True:
        J = acc[_J]
        floor = _FLOOR_FACTOR * acc[_JSCALE]
        g = acc[_G:_G + 7]
        if it >= _EXACT_AFTER:
            exact = True
        if exact:
            for kind in _fd_hessian_steps(direct, P, Q, V1, V2, frame, R, tau, sigma, nfree,
                                          rv, rR, parts, nch, Hs):
                yield kind
        else:
            _model_hessian(acc, S, Hs)
        dec = _decrement(Hs, g, nfree, work, Lw)
        if dec < 0.0 and not exact and _SECANT:
            # the corrected model is not positive definite here: drop the correction
            S[:, :] = 0.0
            Hs[:, :] = acc[_H:_H + 49].reshape(7, 7)
            dec = _decrement(Hs, g, nfree, work, Lw)
        if dec < 0.0 and exact:
            # Far from the minimum the exact Hessian may be indefinite: measure with Gauss–Newton.
            dec = _decrement(acc[_H:_H + 49].reshape(7, 7), g, nfree, work, Lw)
        if dec < 0.0:
            status = SINGULAR_HESSIAN
            break
        if dec <= gtol * J + floor:
            status = CONVERGED
            break
        if it >= max_iter:
            break
        it += 1
        hmax = 0.0
        for i in range(nfree):
            hmax = max(hmax, abs(Hs[i, i]))
        accepted = False
        while C < 1e16:
            for i in range(nfree):
                for j in range(nfree):
                    Hd[i, j] = Hs[i, j]
                # D[H] of (31), with a tiny floor so that a zero diagonal cannot stall the damping
                Hd[i, i] += C * (abs(Hs[i, i]) + 1e-15 * hmax)
                rhs[i] = -g[i]
            for i in range(nfree, 7):
                delta[i] = 0.0
            if not cholesky_solve(Hd, rhs, nfree, delta, Lw):
                C *= 10.0
                continue
            sigt = _move(R, tau, sigma, delta, Rt, taut)
            if not (sigt > 0.0):
                C *= 10.0
                continue
            if _ask_eval(direct, P, Q, V1, V2, frame, Rt, taut, sigt, rv, rR, trial):
                yield REQ_EVAL
                _sum_rows(parts, nch, NACC, trial)
            Jt = trial[_J]
            # Step (6): accept J̃ < J, or J̃ ≈ J to within the rounding of J itself.
            if trial[_NBAD] == 0 and np.isfinite(Jt) and Jt <= J + _jtol(J, acc[_JSCALE]):
                accepted = True
                break
            C *= 10.0
        if accepted:
            if _SECANT and not exact:
                _secant_update(S, acc, trial, delta, nfree)
            R[:, :] = Rt
            tau[:] = taut
            sigma = sigt
            acc[:] = trial
            C = max(C / 10.0, 1e-12)
            if J - acc[_J] > _jtol(J, acc[_JSCALE]):
                continue
        # J cannot be lowered measurably any more (step (7)'s J̃ ≈ J). Differences of J resolve
        # the optimum only to ~sqrt(eps) of its uncertainty; the gradient resolves it further, so
        # polish with undamped Newton steps while they keep shrinking the decrement.
        g = acc[_G:_G + 7]
        if exact:
            for kind in _fd_hessian_steps(direct, P, Q, V1, V2, frame, R, tau, sigma, nfree,
                                          rv, rR, parts, nch, Hs):
                yield kind
        else:
            _model_hessian(acc, S, Hs)
        dec = _decrement(Hs, g, nfree, work, Lw)
        if dec < 0.0 and not exact:
            S[:, :] = 0.0
            Hs[:, :] = acc[_H:_H + 49].reshape(7, 7)
            dec = _decrement(Hs, g, nfree, work, Lw)
        for _ in range(_POLISH_STEPS):
            if dec < 0.0 or dec <= gtol * acc[_J] + floor or it >= max_iter:
                break
            J = acc[_J]
            for i in range(nfree):
                rhs[i] = -g[i]
            if not cholesky_solve(Hs, rhs, nfree, delta, Lw):
                break
            sigt = _move(R, tau, sigma, delta, Rt, taut)
            if not (sigt > 0.0):
                break
            if _ask_eval(direct, P, Q, V1, V2, frame, Rt, taut, sigt, rv, rR, trial):
                yield REQ_EVAL
                _sum_rows(parts, nch, NACC, trial)
            if trial[_NBAD] > 0 or not (trial[_J] <= J + 2.0 * _jtol(J, acc[_JSCALE])):
                break
            if exact:
                for kind in _fd_hessian_steps(direct, P, Q, V1, V2, frame, Rt, taut, sigt, nfree,
                                              rv, rR, parts, nch, Hd):
                    yield kind
            else:
                _model_hessian(trial, S, Hd)
            dec_t = _decrement(Hd, trial[_G:_G + 7], nfree, work, Lw)
            if not (0.0 <= dec_t < 0.5 * dec):
                break
            it += 1
            R[:, :] = Rt
            tau[:] = taut
            sigma = sigt
            acc[:] = trial
            Hs[:, :] = Hd
            g = acc[_G:_G + 7]
            dec = dec_t
        # At the precision limit, converged when the gradient is negligible by a looser standard
        # (measured with Gauss–Newton where the exact Hessian is not positive definite).
        if dec < 0.0:
            dec = _decrement(acc[_H:_H + 49].reshape(7, 7), acc[_G:_G + 7], nfree, work, Lw)
        if dec >= 0.0 and dec <= _GTOL_LIMIT * acc[_J] + floor:
            status = CONVERGED
        else:
            status = STALLED
        break
    state[0] = sigma
    state[1] = it
    state[2] = status


@njit(cache=True, nogil=True, error_model="numpy")
def lm_fit(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R0, tau0, sigma0, nfree, max_iter, gtol):
    """The LM of _lm_steps on the data in the frame (c, 1/a, c', 1/b), serially.

    Returns (R, τ, σ, acc, iterations, status), acc the accumulator row at the returned state."""
    n = src.shape[0]
    nch, parts, rv, rR = _pass_buffers(n)
    frame = _frame(csrc, inv_a, cdst, inv_b)
    R = np.empty((3, 3))
    tau = np.empty(3)
    state = np.zeros(3)
    acc = np.empty(NACC)
    # `direct` must be typed bool as in _ml_steps, not as the literal True, or numba compiles a
    # second copy of _lm_steps; being direct, the generator never yields
    direct = n >= 0
    for _ in _lm_steps(direct, src, dst, Vs, Vd, frame, R0, tau0, sigma0, nfree, max_iter, gtol,
                       rv, rR, parts, nch, R, tau, state, acc):
        pass
    return R, tau, state[0], acc, int(state[1]), int(state[2])


@njit(cache=True, nogil=True, error_model="numpy")
def evaluate_at(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma):
    """The accumulator row (J, gradient, H, ...) at one state: for costs of other methods and KCR."""
    out = np.empty(NACC)
    evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, out)
    return out


def unpack(acc):
    """(J, jscale, nbad, gradient (7,), H (7, 7)) from an accumulator row."""
    return (float(acc[_J]), float(acc[_JSCALE]), int(acc[_NBAD]),
            np.array(acc[_G:_G + 7]), np.array(acc[_H:_H + 49]).reshape(7, 7))


# ==================================================================================================
# End-to-end Methods 3 and 1: checks, frame, Method-1 start, LM, covariance — one call per fit
# (fit_ml, fit_isotropic; fit_ml_threads, fit_isotropic_threads spread the passes over threads).
#
# Returns codes and numbers that sim3fit.fit turns into messages and results.
# Everything that fit.py's step-by-step numpy path does for methods "ml" and "isotropic" is done
# here in compiled code, and the batch runs one fit_ml per thread. The numpy path remains the
# reference (tests compare the two).
#
# Passes over the data before the LM: REQ_CHECK (checks, centroids, mean covariances; it reads
# every input once), REQ_SCATTER and REQ_ALONG (points only).
# ==================================================================================================



# Problem codes (before fitting); 0 = fine.
OK = 0
SRC_NONFINITE = 1
DST_NONFINITE = 2
SRC_COV_DEFECT = 3
DST_COV_DEFECT = 4
SRC_COINCIDENT = 5
SRC_COLLINEAR = 6
DST_COINCIDENT = 7
DST_COLLINEAR = 8
SINGULAR_START = 9
# covariance defect kinds (as sim3fit._validate)
DEFECT_NONFINITE, DEFECT_ASYMMETRIC, DEFECT_NOT_PSD, DEFECT_RANGE = 1, 2, 3, 4
SRC_RANGE = 10
DST_RANGE = 11
# Magnitudes float64 can square and invert without overflow or denormals (as sim3fit._validate)
RANGE_MIN = 1e-150
RANGE_MAX = 1e150

_SYM_TOL = 1e-9
_PSD_TOL = 1e-10
_COLLINEAR_TOL = 1e-9
_JACOBI_SINGULAR = 1e-13

# Layout of the diagnostics vector `info`.
I_CODE, I_INDEX, I_DEFECT, I_ITER, I_STATUS, I_NBAD, I_REFLECT, I_COLLIN, I_SINGULAR_H, I_RATIO = range(10)
NINFO = 10


@njit(cache=True, nogil=True, error_model="numpy")
def _defect(C):
    """0 if the 3×3 C is finite, symmetric and PSD (relative tolerances), else its defect kind."""
    scale = 0.0
    for i in range(3):
        for j in range(3):
            v = C[i, j]
            if not np.isfinite(v):
                return DEFECT_NONFINITE
            scale = max(scale, abs(v))
    if scale != 0.0 and not (RANGE_MIN <= scale <= RANGE_MAX):
        return DEFECT_RANGE
    if scale == 0.0:
        return 0
    # tests on C / max|C| so that the minors cannot overflow
    inv = 1.0 / scale
    if (abs(C[0, 1] - C[1, 0]) * inv > _SYM_TOL or abs(C[0, 2] - C[2, 0]) * inv > _SYM_TOL
            or abs(C[1, 2] - C[2, 1]) * inv > _SYM_TOL):
        return DEFECT_ASYMMETRIC
    d0, d1, d2 = C[0, 0] * inv, C[1, 1] * inv, C[2, 2] * inv
    o01, o02, o12 = C[0, 1] * inv, C[0, 2] * inv, C[1, 2] * inv
    t = -_PSD_TOL
    det = d0 * (d1 * d2 - o12 * o12) - o01 * (o01 * d2 - o12 * o02) + o02 * (o01 * o12 - d1 * o02)
    if (d0 < t or d1 < t or d2 < t or d0 * d1 - o01 * o01 < t or d0 * d2 - o02 * o02 < t
            or d1 * d2 - o12 * o12 < t or det < t):
        return DEFECT_NOT_PSD
    return 0


@njit(cache=True, nogil=True, error_model="numpy")
def _argsort3(a0, a1, a2):
    """The indices that sort (a0, a1, a2) ascending, ties in index order (a stable argsort)."""
    v = (a0, a1, a2)
    o0, o1, o2 = 0, 1, 2
    if v[o1] < v[o0]:
        o0, o1 = o1, o0
    if v[o2] < v[o1]:
        o1, o2 = o2, o1
        if v[o1] < v[o0]:
            o0, o1 = o1, o0
    return o0, o1, o2


@njit(cache=True, nogil=True, error_model="numpy")
def eigh3(S):
    """Eigen-decomposition of a symmetric 3×3 matrix by cyclic Jacobi rotations.

    Returns (w ascending, E with eigenvectors in columns). Accurate to a few eps of ‖S‖ and much
    cheaper than a LAPACK call for one small matrix."""
    A = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            A[i, j] = 0.5 * (S[i, j] + S[j, i])
    E = np.eye(3)
    for _ in range(50):
        off = A[0, 1] * A[0, 1] + A[0, 2] * A[0, 2] + A[1, 2] * A[1, 2]
        diag = A[0, 0] * A[0, 0] + A[1, 1] * A[1, 1] + A[2, 2] * A[2, 2]
        if off <= 1e-36 * diag or off == 0.0:
            break
        for p in range(2):
            for q in range(p + 1, 3):
                apq = A[p, q]
                if apq == 0.0:
                    continue
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                tt = (1.0 if theta >= 0 else -1.0) / (abs(theta) + np.sqrt(theta * theta + 1.0))
                cs = 1.0 / np.sqrt(tt * tt + 1.0)
                sn = tt * cs
                for k in range(3):
                    akp = A[k, p]
                    akq = A[k, q]
                    A[k, p] = cs * akp - sn * akq
                    A[k, q] = sn * akp + cs * akq
                for k in range(3):
                    apk = A[p, k]
                    aqk = A[q, k]
                    A[p, k] = cs * apk - sn * aqk
                    A[q, k] = sn * apk + cs * aqk
                for k in range(3):
                    ekp = E[k, p]
                    ekq = E[k, q]
                    E[k, p] = cs * ekp - sn * ekq
                    E[k, q] = sn * ekp + cs * ekq
    o0, o1, o2 = _argsort3(A[0, 0], A[1, 1], A[2, 2])
    w = np.array([A[o0, o0], A[o1, o1], A[o2, o2]])
    Eo = np.empty((3, 3))
    for k in range(3):
        Eo[k, 0] = E[k, o0]
        Eo[k, 1] = E[k, o1]
        Eo[k, 2] = E[k, o2]
    return w, Eo


@njit(cache=True, nogil=True, error_model="numpy")
def _mm(A, B, ta=False, tb=False):
    """A·B for 3×3 A, B (Aᵀ with ta, Bᵀ with tb), as a new array (see _matmul3)."""
    out = np.empty((3, 3))
    _matmul3(A, B, out, ta, tb)
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def _mv(A, x):
    """A·x for a 3×3 A, as a new array."""
    out = np.empty(3)
    for r in range(3):
        out[r] = A[r, 0] * x[0] + A[r, 1] * x[1] + A[r, 2] * x[2]
    return out


@njit(cache=True, nogil=True, error_model="numpy")
def svd3(A):
    """A = U·diag(σ)·Vᵀ for a 3×3 A: returns (U, σ descending, Vᵀ), U and V orthogonal.

    One-sided Jacobi (Hestenes): rotations V make the columns of B = A·V orthogonal, then σ_k =
    ‖B[:, k]‖ and U[:, k] = B[:, k]/σ_k. Accurate to a few eps, small singular values included, and
    a tenth of the cost of a LAPACK call at this size. The last column of U is taken as ±U₀ × U₁
    (the sign of B[:, 2]), so U is orthogonal to rounding even when σ₂ is zero; a rank below 2
    gets an arbitrary orthonormal completion (Method 1's rotation is not determined then)."""
    B = A.copy()
    V = np.eye(3)
    eps = 2.220446049250313e-16
    for _ in range(60):
        rotated = False
        for p, q in ((0, 1), (0, 2), (1, 2)):
            alpha = B[0, p] * B[0, p] + B[1, p] * B[1, p] + B[2, p] * B[2, p]
            beta = B[0, q] * B[0, q] + B[1, q] * B[1, q] + B[2, q] * B[2, q]
            gamma = B[0, p] * B[0, q] + B[1, p] * B[1, q] + B[2, p] * B[2, q]
            if gamma == 0.0 or abs(gamma) <= eps * np.sqrt(alpha) * np.sqrt(beta):
                continue
            rotated = True
            zeta = (beta - alpha) / (2.0 * gamma)
            t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + np.sqrt(1.0 + zeta * zeta))
            cs = 1.0 / np.sqrt(1.0 + t * t)
            sn = cs * t
            for k in range(3):
                bp = B[k, p]
                bq = B[k, q]
                B[k, p] = cs * bp - sn * bq
                B[k, q] = sn * bp + cs * bq
                vp = V[k, p]
                vq = V[k, q]
                V[k, p] = cs * vp - sn * vq
                V[k, q] = sn * vp + cs * vq
        if not rotated:
            break
    nrm = np.empty(3)
    for k in range(3):
        nrm[k] = np.sqrt(B[0, k] * B[0, k] + B[1, k] * B[1, k] + B[2, k] * B[2, k])
    o0, o1, o2 = _argsort3(-nrm[0], -nrm[1], -nrm[2])  # descending
    order = (o0, o1, o2)
    sv = np.empty(3)
    U = np.zeros((3, 3))
    Vt = np.empty((3, 3))
    for j in range(3):
        o = order[j]
        sv[j] = nrm[o]
        for k in range(3):
            Vt[j, k] = V[k, o]
    # U₀, U₁ from B (completed where the columns vanish), U₂ = ±U₀ × U₁
    if sv[0] > 0.0:
        for k in range(3):
            U[k, 0] = B[k, o0] / sv[0]
    else:
        U[0, 0] = 1.0
    if sv[1] > 1e-300 * max(sv[0], 1e-300) and sv[1] > 0.0:
        for k in range(3):
            U[k, 1] = B[k, o1] / sv[1]
    else:
        # a unit vector orthogonal to U₀: cross it with the axis it is least aligned with
        m = 0
        for k in range(1, 3):
            if abs(U[k, 0]) < abs(U[m, 0]):
                m = k
        e = np.zeros(3)
        e[m] = 1.0
        x0 = U[1, 0] * e[2] - U[2, 0] * e[1]
        x1 = U[2, 0] * e[0] - U[0, 0] * e[2]
        x2 = U[0, 0] * e[1] - U[1, 0] * e[0]
        xn = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)
        U[0, 1] = x0 / xn
        U[1, 1] = x1 / xn
        U[2, 1] = x2 / xn
    c0 = U[1, 0] * U[2, 1] - U[2, 0] * U[1, 1]
    c1 = U[2, 0] * U[0, 1] - U[0, 0] * U[2, 1]
    c2 = U[0, 0] * U[1, 1] - U[1, 0] * U[0, 1]
    sign = 1.0 if c0 * B[0, o2] + c1 * B[1, o2] + c2 * B[2, o2] >= 0.0 else -1.0
    U[0, 2] = sign * c0
    U[1, 2] = sign * c1
    U[2, 2] = sign * c2
    return U, sv, Vt


@njit(cache=True, nogil=True, error_model="numpy")
def _det3(A):
    return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))


@njit(cache=True, nogil=True, error_model="numpy")
def _frame_jacobian(R, s, c, a, b, npar, Jm):
    """∂(ω, t, s)/∂(ω, τ, σ), as sim3fit.fit.frame_jacobians."""
    for i in range(7):
        for j in range(7):
            Jm[i, j] = 0.0
    for i in range(3):
        Jm[i, i] = 1.0
    Rc = _mv(R, c)
    if npar >= 6:
        Jm[3, 1] = -s * Rc[2]; Jm[3, 2] = s * Rc[1]
        Jm[4, 0] = s * Rc[2]; Jm[4, 2] = -s * Rc[0]
        Jm[5, 0] = -s * Rc[1]; Jm[5, 1] = s * Rc[0]
        for i in range(3):
            Jm[3 + i, 3 + i] = b
    if npar == 7:
        for i in range(3):
            Jm[3 + i, 6] = -(b / a) * Rc[i]
        Jm[6, 6] = b / a


@njit(cache=True, nogil=True, error_model="numpy")
def _inverse_jacobi(H, n, out):
    """out[:n,:n] = H⁻¹ through the Cholesky factor of the Jacobi-scaled (unit-diagonal) H;
    False when a pivot falls below _JACOBI_SINGULAR (numerically singular)."""
    d = np.empty(n)
    for i in range(n):
        if not (H[i, i] > 0.0):
            return False
        d[i] = np.sqrt(H[i, i])
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = 0.5 * (H[i, j] + H[j, i]) / (d[i] * d[j])
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            if i == j:
                if not (acc > _JACOBI_SINGULAR):
                    return False
                L[i, i] = np.sqrt(acc)
            else:
                L[i, j] = acc / L[j, j]
    # inverse of L (lower), then H⁻¹ = L⁻ᵀ L⁻¹, unscaled
    Li = np.zeros((n, n))
    for i in range(n):
        Li[i, i] = 1.0 / L[i, i]
        for j in range(i):
            acc = 0.0
            for k in range(j, i):
                acc -= L[i, k] * Li[k, j]
            Li[i, j] = acc / L[i, i]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(max(i, j), n):
                acc += Li[k, i] * Li[k, j]
            out[i, j] = acc / (d[i] * d[j])
    return True


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # inlined for the vectoriser
def _max2(a, b):
    return a if a > b else b


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # inlined for the vectoriser
def _cov_ok(V, i):
    """_defect(V[i]) == 0, computed without branches (the same tests, in the same arithmetic) so
    that the check of a chunk vectorises; _defect names the defect of the matrices this rejects.

    One shortcut: "every entry finite" is tested on the sum of their magnitudes (NaN and ±inf
    make it non-finite); a sum that overflows has an entry beyond RANGE_MAX, rejected anyway."""
    c00 = V[i, 0, 0]; c01 = V[i, 0, 1]; c02 = V[i, 0, 2]
    c10 = V[i, 1, 0]; c11 = V[i, 1, 1]; c12 = V[i, 1, 2]
    c20 = V[i, 2, 0]; c21 = V[i, 2, 1]; c22 = V[i, 2, 2]
    a00 = abs(c00); a01 = abs(c01); a02 = abs(c02)
    a10 = abs(c10); a11 = abs(c11); a12 = abs(c12)
    a20 = abs(c20); a21 = abs(c21); a22 = abs(c22)
    finite = (a00 + a01 + a02 + a10 + a11 + a12 + a20 + a21 + a22) < np.inf
    scale = _max2(_max2(_max2(a00, a01), _max2(a02, a10)),
                  _max2(_max2(a11, a12), _max2(_max2(a20, a21), a22)))
    in_range = (scale == 0.0) | ((RANGE_MIN <= scale) & (scale <= RANGE_MAX))
    inv = 1.0 / _max2(scale, RANGE_MIN)
    symmetric = ((abs(c01 - c10) * inv <= _SYM_TOL) & (abs(c02 - c20) * inv <= _SYM_TOL)
                 & (abs(c12 - c21) * inv <= _SYM_TOL))
    d0 = c00 * inv
    d1 = c11 * inv
    d2 = c22 * inv
    o01 = c01 * inv
    o02 = c02 * inv
    o12 = c12 * inv
    t = -_PSD_TOL
    det = d0 * (d1 * d2 - o12 * o12) - o01 * (o01 * d2 - o12 * o02) + o02 * (o01 * o12 - d1 * o02)
    psd = ((d0 >= t) & (d1 >= t) & (d2 >= t) & (d0 * d1 - o01 * o01 >= t)
           & (d0 * d2 - o02 * o02 >= t) & (d1 * d2 - o12 * o12 >= t) & (det >= t))
    return finite & in_range & symmetric & psd


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _point_sums(src, dst, start, stop, out):
    """out[:6] = Σ src[start:stop], Σ dst[start:stop] (for the centroids)."""
    s0 = 0.0; s1 = 0.0; s2 = 0.0; d0 = 0.0; d1 = 0.0; d2 = 0.0
    for i in range(start, stop):
        s0 += src[i, 0]; s1 += src[i, 1]; s2 += src[i, 2]
        d0 += dst[i, 0]; d1 += dst[i, 1]; d2 += dst[i, 2]
    out[0] = s0; out[1] = s1; out[2] = s2
    out[3] = d0; out[4] = d1; out[5] = d2


@njit(cache=True, nogil=True, error_model="numpy", fastmath=_FASTMATH)
def _cov_sums(V, start, stop, out):
    """out[:9] = Σ V[start:stop], row-major (for the mean covariance)."""
    s00 = 0.0; s01 = 0.0; s02 = 0.0; s10 = 0.0; s11 = 0.0; s12 = 0.0; s20 = 0.0; s21 = 0.0; s22 = 0.0
    for i in range(start, stop):
        s00 += V[i, 0, 0]; s01 += V[i, 0, 1]; s02 += V[i, 0, 2]
        s10 += V[i, 1, 0]; s11 += V[i, 1, 1]; s12 += V[i, 1, 2]
        s20 += V[i, 2, 0]; s21 += V[i, 2, 1]; s22 += V[i, 2, 2]
    out[0] = s00; out[1] = s01; out[2] = s02
    out[3] = s10; out[4] = s11; out[5] = s12
    out[6] = s20; out[7] = s21; out[8] = s22


@njit(cache=True, nogil=True, error_model="numpy")
def _first_bad_cov(V, start, stop):
    """Index of the first defective covariance in [start, stop), or -1."""
    nbad = 0  # an integer count (not a boolean or) lets the loop vectorise
    for i in range(start, stop):
        nbad += np.int64(not _cov_ok(V, i))
    if nbad:
        for i in range(start, stop):
            if _defect(V[i]) != 0:
                return i
    return -1


@njit(cache=True, nogil=True, error_model="numpy", inline="always")  # inlined for the vectoriser
def _point_ok(src, dst, i):
    """Both points i finite and within RANGE_MAX (NaN fails the comparisons); no branches."""
    return ((abs(src[i, 0]) <= RANGE_MAX) & (abs(src[i, 1]) <= RANGE_MAX) & (abs(src[i, 2]) <= RANGE_MAX)
            & (abs(dst[i, 0]) <= RANGE_MAX) & (abs(dst[i, 1]) <= RANGE_MAX) & (abs(dst[i, 2]) <= RANGE_MAX))


@njit(cache=True, nogil=True, error_model="numpy")
def _check_chunk(src, dst, Vs, Vd, start, stop, out):
    """REQ_CHECK on [start, stop): the first bad point (non-finite or beyond RANGE_MAX), the first
    defective per-point covariance of each set (-1 for none) and the sums of points and covariances.
    Row: [bad point, bad Vs, bad Vd, Σsrc (3), Σdst (3), ΣVs (9), ΣVd (9)]."""
    nbad = 0  # an integer count (not a boolean or) lets the loop vectorise
    for i in range(start, stop):
        nbad += np.int64(not _point_ok(src, dst, i))
    out[0] = -1.0
    if nbad:
        for i in range(start, stop):
            if not _point_ok(src, dst, i):
                out[0] = i
                break
    _point_sums(src, dst, start, stop, out[3:9])
    out[1] = -1.0
    out[2] = -1.0
    for k in range(18):
        out[9 + k] = 0.0
    if Vs.shape[0] > 1:
        out[1] = _first_bad_cov(Vs, start, stop)
        _cov_sums(Vs, start, stop, out[9:18])
    if Vd.shape[0] > 1:
        out[2] = _first_bad_cov(Vd, start, stop)
        _cov_sums(Vd, start, stop, out[18:27])


@njit(cache=True, nogil=True, error_model="numpy")
def _point_problem(src, dst, i, info):
    """info for the bad point i (as the public layer's checks order them: src before dst,
    non-finite before out of range)."""
    info[I_INDEX] = i
    for k in range(3):
        if not np.isfinite(src[i, k]):
            info[I_CODE] = SRC_NONFINITE
            return
        if not np.isfinite(dst[i, k]):
            info[I_CODE] = DST_NONFINITE
            return
        if abs(src[i, k]) > RANGE_MAX or abs(dst[i, k]) > RANGE_MAX:
            info[I_CODE] = SRC_RANGE if abs(src[i, k]) > RANGE_MAX else DST_RANGE
            info[I_RATIO] = max(abs(src[i, k]), abs(dst[i, k]))
            return


@njit(cache=True, nogil=True, error_model="numpy")
def _scatter_chunk(src, dst, c, cp, start, stop, out):
    """REQ_SCATTER on [start, stop): Σ (r - c)(r - c)ᵀ (6: 00 01 02 11 12 22), the same of dst,
    and K = Σ (r' - c')(r - c)ᵀ (9, row-major)."""
    a00 = 0.0; a01 = 0.0; a02 = 0.0; a11 = 0.0; a12 = 0.0; a22 = 0.0
    b00 = 0.0; b01 = 0.0; b02 = 0.0; b11 = 0.0; b12 = 0.0; b22 = 0.0
    k00 = 0.0; k01 = 0.0; k02 = 0.0; k10 = 0.0; k11 = 0.0; k12 = 0.0; k20 = 0.0; k21 = 0.0; k22 = 0.0
    for i in range(start, stop):
        u0 = src[i, 0] - c[0]; u1 = src[i, 1] - c[1]; u2 = src[i, 2] - c[2]
        v0 = dst[i, 0] - cp[0]; v1 = dst[i, 1] - cp[1]; v2 = dst[i, 2] - cp[2]
        a00 += u0 * u0; a01 += u0 * u1; a02 += u0 * u2; a11 += u1 * u1; a12 += u1 * u2; a22 += u2 * u2
        b00 += v0 * v0; b01 += v0 * v1; b02 += v0 * v2; b11 += v1 * v1; b12 += v1 * v2; b22 += v2 * v2
        k00 += v0 * u0; k01 += v0 * u1; k02 += v0 * u2
        k10 += v1 * u0; k11 += v1 * u1; k12 += v1 * u2
        k20 += v2 * u0; k21 += v2 * u1; k22 += v2 * u2
    out[0] = a00; out[1] = a01; out[2] = a02; out[3] = a11; out[4] = a12; out[5] = a22
    out[6] = b00; out[7] = b01; out[8] = b02; out[9] = b11; out[10] = b12; out[11] = b22
    out[12] = k00; out[13] = k01; out[14] = k02; out[15] = k10; out[16] = k11; out[17] = k12
    out[18] = k20; out[19] = k21; out[20] = k22


@njit(cache=True, nogil=True, error_model="numpy")
def _along_chunk(src, dst, c, cp, Es, Ed, start, stop, out):
    """REQ_ALONG on [start, stop): Σ ((r - c)·Es[:, k])² (3) and the same for dst with Ed (3)."""
    for k in range(6):
        out[k] = 0.0
    for i in range(start, stop):
        u0 = src[i, 0] - c[0]; u1 = src[i, 1] - c[1]; u2 = src[i, 2] - c[2]
        v0 = dst[i, 0] - cp[0]; v1 = dst[i, 1] - cp[1]; v2 = dst[i, 2] - cp[2]
        for k in range(3):
            p = u0 * Es[0, k] + u1 * Es[1, k] + u2 * Es[2, k]
            q = v0 * Ed[0, k] + v1 * Ed[1, k] + v2 * Ed[2, k]
            out[k] += p * p
            out[3 + k] += q * q


@njit(cache=True, nogil=True, error_model="numpy")
def _sym3(v, k0, out):
    """out = the symmetric 3×3 from the six entries v[k0:k0+6] (00 01 02 11 12 22)."""
    out[0, 0] = v[k0]; out[0, 1] = v[k0 + 1]; out[0, 2] = v[k0 + 2]
    out[1, 1] = v[k0 + 3]; out[1, 2] = v[k0 + 4]; out[2, 2] = v[k0 + 5]
    out[1, 0] = out[0, 1]; out[2, 0] = out[0, 2]; out[2, 1] = out[1, 2]


@njit(cache=True, nogil=True, error_model="numpy")
def _geometry_code(a, c, axes_s, b, cp, axes_d, info):
    """Coincident or collinear src/dst (cf. _validate.check_geometry); OK otherwise."""
    for which in range(2):
        rms = a if which == 0 else b
        axes = axes_s if which == 0 else axes_d
        cc = c if which == 0 else cp
        mag = max(abs(cc[0]), abs(cc[1]), abs(cc[2]))
        if rms == 0.0 or rms <= 1e-12 * mag:
            return SRC_COINCIDENT if which == 0 else DST_COINCIDENT
        if axes[1] <= _COLLINEAR_TOL * axes[0]:
            info[I_RATIO] = axes[1] / axes[0]
            return SRC_COLLINEAR if which == 0 else DST_COLLINEAR
    return OK


@njit(cache=True, nogil=True, error_model="numpy")
def _prepare_outputs():
    """Arrays for _prepare_steps to fill (a generator cannot return them): c, c', (a, b), Ssrc,
    Sdst, K."""
    return (np.empty(3), np.empty(3), np.empty(2), np.empty((3, 3)), np.empty((3, 3)),
            np.empty((3, 3)))


@njit(nogil=True, error_model="numpy")  # a generator: see "Reverse communication"
def _prepare_steps(direct, src, dst, Vs, Vd, rv, rR, parts, nch, info, c, cp, ab, R1, Ssrc, Sdst,
                   Kc):
    """What Methods 1 and 3 share, as a generator of passes (REQ_CHECK, REQ_SCATTER, REQ_ALONG):
    the checks, the frame (centroids c, c' and RMS sizes a, b in ab), Method 1's SVD rotation R1
    (§6, det +1), the warning flags, and for later use the scatters Ssrc = Σ(r - c)(r - c)ᵀ,
    Sdst (the same of dst) and K = Σ(r' - c')(r - c)ᵀ in the user's units. Leaves info[I_CODE] != OK on a problem."""
    n = src.shape[0]
    row = np.empty(NACC)
    # --- checks (points first, then src_cov, then dst_cov, each in index order) ---------------
    if _ask_pass(REQ_CHECK, direct, src, dst, Vs, Vd, rv, rR, parts, nch):
        yield REQ_CHECK
    for which in range(3):
        for k in range(nch):
            if parts[k, which] >= 0:
                i = int(parts[k, which])
                if which == 0:
                    _point_problem(src, dst, i, info)
                else:
                    info[I_CODE] = SRC_COV_DEFECT if which == 1 else DST_COV_DEFECT
                    info[I_INDEX] = i
                    info[I_DEFECT] = _defect(Vs[i] if which == 1 else Vd[i])
                return
        if which == 0 and Vs.shape[0] == 1 and _defect(Vs[0]) != 0:
            info[I_CODE] = SRC_COV_DEFECT
            info[I_DEFECT] = _defect(Vs[0])
            return
        if which == 1 and Vd.shape[0] == 1 and _defect(Vd[0]) != 0:
            info[I_CODE] = DST_COV_DEFECT
            info[I_DEFECT] = _defect(Vd[0])
            return
    _sum_rows(parts, nch, 27, row)
    Vm = np.empty((3, 3))
    Vdm = np.empty((3, 3))
    for r in range(3):
        c[r] = row[3 + r] / n
        cp[r] = row[6 + r] / n
        for q in range(3):
            Vm[r, q] = row[9 + 3 * r + q] / n if Vs.shape[0] > 1 else Vs[0, r, q]
            Vdm[r, q] = row[18 + 3 * r + q] / n if Vd.shape[0] > 1 else Vd[0, r, q]
    # --- frame: RMS sizes and principal spreads --------------------------------------------------
    for k in range(3):
        rv[RV_C, k] = c[k]
        rv[RV_CP, k] = cp[k]
    if _ask_pass(REQ_SCATTER, direct, src, dst, Vs, Vd, rv, rR, parts, nch):
        yield REQ_SCATTER
    _sum_rows(parts, nch, 21, row)
    _sym3(row, 0, Ssrc)
    _sym3(row, 6, Sdst)
    for r in range(3):
        for q in range(3):
            Kc[r, q] = row[12 + 3 * r + q]
    a = np.sqrt((Ssrc[0, 0] + Ssrc[1, 1] + Ssrc[2, 2]) / n)
    b = np.sqrt((Sdst[0, 0] + Sdst[1, 1] + Sdst[2, 2]) / n)
    # spreads measured along the eigenvectors of the scatter in a pass of their own, so that a
    # spread far below sqrt(eps) of the largest is still resolved (as by a QR of the centred points)
    _, Es = eigh3(Ssrc)
    _, Ed = eigh3(Sdst)
    rR[1] = Es
    rR[2] = Ed
    if _ask_pass(REQ_ALONG, direct, src, dst, Vs, Vd, rv, rR, parts, nch):
        yield REQ_ALONG
    _sum_rows(parts, nch, 6, row)
    axes_s = np.empty(3)
    axes_d = np.empty(3)
    for k in range(3):  # eigh3 is ascending: axes descending
        axes_s[k] = np.sqrt(row[2 - k] / n)
        axes_d[k] = np.sqrt(row[5 - k] / n)
    code = _geometry_code(a, c, axes_s, b, cp, axes_d, info)
    if code != OK:
        info[I_CODE] = code
        return
    ab[0] = a
    ab[1] = b
    # --- Method 1's rotation from the frame u = (r - c)/a, u' = (r' - c')/b ----------------------
    U, Sv, Vt = svd3(Kc / (a * b))
    det = _det3(U) * _det3(Vt)
    if det < 0:
        for j in range(3):
            U[j, 2] = -U[j, 2]
        # a reflection fits far better (cf. _closed_form.reflection_fits_better; Σ‖u‖² = Σ‖u'‖² = n)
        rot = (Sv[0] + Sv[1] - Sv[2]) / n
        ref = (Sv[0] + Sv[1] + Sv[2]) / n
        if 1.0 - ref * ref < 0.5 * (1.0 - rot * rot):
            info[I_REFLECT] = 1.0
    R1[:, :] = _mm(U, Vt)
    # near-collinear on the data whitened by the mean covariance (cf. _validate.whitened_collinearity)
    ss = b / a
    Vm += _mm(_mm(R1, Vdm, ta=True), R1) / (ss * ss)
    Vm = 0.5 * (Vm + Vm.T)
    w, E = eigh3(Vm)
    Sw = Ssrc.copy()
    if w[0] > 1e-12 * w[2]:
        T = np.empty((3, 3))
        for j in range(3):
            for k in range(3):
                T[j, k] = E[j, k] / np.sqrt(w[k])
        Sw = _mm(_mm(T, Ssrc, ta=True), T)
    ew, _ = eigh3(Sw)
    info[I_COLLIN] = np.sqrt(max(ew[1], 0.0) / ew[2]) if ew[2] > 0 else 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _skew_into(w, out):
    """out = [w]× (the diagonal stays as it is: zero)."""
    out[0, 1] = -w[2]; out[0, 2] = w[1]
    out[1, 0] = w[2]; out[1, 2] = -w[0]
    out[2, 0] = -w[1]; out[2, 1] = w[0]


@njit(cache=True, nogil=True, error_model="numpy")
def _matmul3(A, B, out, ta=False, tb=False):
    """out = A·B for 3×3 A, B (Aᵀ with ta, Bᵀ with tb). numba's @ would call BLAS, which costs
    more than the arithmetic at this size and wakes OpenBLAS's threads."""
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                acc += (A[k, r] if ta else A[r, k]) * (B[c, k] if tb else B[k, c])
            out[r, c] = acc


@njit(cache=True, nogil=True, error_model="numpy")
def _cov1_chunk(src, dst, Vs, Vd, c, cp, R, Gi, Rc, s, S, nfree, start, stop, out):
    """REQ_COV1 on [start, stop): Σ_α J_α V0[r_α] J_αᵀ + J'_α V0[r'_α] J'_αᵀ, upper triangle into
    out[7r + q], for the first-order covariance of Method 1 (see fit_isotropic for the formulas)."""
    n = src.shape[0]
    sr = 1.0 if nfree == 6 else s
    for k in range(49):
        out[k] = 0.0
    Js = np.zeros((7, 3))
    Jd = np.zeros((7, 3))
    X = np.empty(3)
    cx = np.zeros((3, 3))
    _skew_into(Rc, cx)
    u = np.empty(3)
    v = np.empty(3)
    Ru = np.empty(3)
    vx = np.zeros((3, 3))
    rx = np.zeros((3, 3))
    M1 = np.empty((3, 3))
    Ws = np.empty((3, 3))
    Wd = np.empty((3, 3))
    Ts = np.empty((3, 3))
    Td = np.empty((3, 3))
    for i in range(start, stop):
        for k in range(3):
            u[k] = src[i, k] - c[k]
            v[k] = dst[i, k] - cp[k]
        for k in range(3):
            Ru[k] = R[k, 0] * u[0] + R[k, 1] * u[1] + R[k, 2] * u[2]
        _skew_into(v, vx)
        _skew_into(Ru, rx)
        # ∂ω: -G⁻¹ [v]× R and G⁻¹ [Ru]×
        _matmul3(vx, R, M1)
        _matmul3(Gi, M1, Ws)
        _matmul3(Gi, rx, Wd)
        for r in range(3):
            for k in range(3):
                Ws[r, k] = -Ws[r, k]
        _matmul3(cx, Ws, Ts)
        _matmul3(cx, Wd, Td)
        for r in range(3):
            for k in range(3):
                Ts[r, k] = (-sr / n) * R[r, k] + sr * Ts[r, k]
                Td[r, k] = (1.0 / n if r == k else 0.0) + sr * Td[r, k]
        for r in range(3):
            for k in range(3):
                Js[r, k] = Ws[r, k]
                Jd[r, k] = Wd[r, k]
        if nfree == 7:
            for k in range(3):
                ds_s = -s * u[k] / S
                ds_d = v[k] / (s * S)
                Js[6, k] = ds_s
                Jd[6, k] = ds_d
                for r in range(3):
                    Ts[r, k] -= Rc[r] * ds_s
                    Td[r, k] -= Rc[r] * ds_d
        for r in range(3):
            for k in range(3):
                Js[3 + r, k] = Ts[r, k]
                Jd[3 + r, k] = Td[r, k]
        for which in range(2):
            J3 = Js if which == 0 else Jd
            V = (Vs[0] if Vs.shape[0] == 1 else Vs[i]) if which == 0 else (Vd[0] if Vd.shape[0] == 1 else Vd[i])
            for r in range(nfree):
                for k in range(3):
                    acc = 0.0
                    for l in range(3):
                        acc += J3[r, l] * V[l, k]
                    X[k] = acc
                for q in range(r, nfree):
                    acc = 0.0
                    for k in range(3):
                        acc += X[k] * J3[q, k]
                    out[7 * r + q] += acc


@njit(cache=True, nogil=True, error_model="numpy")
def _service(kind, src, dst, Vs, Vd, rv, rR, start, stop, out):
    """The pass over points [start, stop) that a pipeline requested (REQ_*), into one row of parts."""
    if kind == REQ_EVAL:
        accumulate_range(src, dst, Vs, Vd, rv[RV_C], rv[RV_SCAL, 0], rv[RV_CP], rv[RV_SCAL, 1],
                         rR[0], rv[RV_TAU], rv[RV_SCAL, 2], start, stop, out)
    elif kind == REQ_CHECK:
        _check_chunk(src, dst, Vs, Vd, start, stop, out)
    elif kind == REQ_SCATTER:
        _scatter_chunk(src, dst, rv[RV_C], rv[RV_CP], start, stop, out)
    elif kind == REQ_ALONG:
        _along_chunk(src, dst, rv[RV_C], rv[RV_CP], rR[1], rR[2], start, stop, out)
    elif kind == REQ_COV1:
        _cov1_chunk(src, dst, Vs, Vd, rv[RV_C], rv[RV_CP], rR[0], rR[1], rv[RV_RC],
                    rv[RV_ISO, 0], rv[RV_ISO, 1], int(rv[RV_ISO, 2]), start, stop, out)


@njit(nogil=True, error_model="numpy")  # a generator: see "Reverse communication"
def _ml_steps(direct, src, dst, Vs, Vd, nfree, max_iter, gtol, rv, rR, parts, nch, info, R, t,
              res, cov, grad):
    """Method 3 for one problem as a generator of passes (the drivers are fit_ml and fit_ml_threads).

    Fills info (see fit_ml), R, t, res = (s, J) and cov (a-priori, (ω, t, s) order), grad (the
    gradient of J over (ω, t, s) in the user's units)."""
    n = src.shape[0]
    c, cp, ab, Ssrc, Sdst, Kc = _prepare_outputs()
    R1 = np.eye(3)
    for kind in _prepare_steps(direct, src, dst, Vs, Vd, rv, rR, parts, nch, info, c, cp, ab, R1,
                               Ssrc, Sdst, Kc):
        yield kind
    if info[I_CODE] != OK:
        return
    a = ab[0]
    b = ab[1]
    inv_a = 1.0 / a
    inv_b = 1.0 / b
    s1 = 1.0 if nfree == 6 else b / a
    sigma1 = s1 * a / b
    frame = _frame(c, inv_a, cp, inv_b)
    # --- LM -------------------------------------------------------------------------------
    tau0 = np.zeros(3)
    # Shared covariances run through the same per-point passes (the stride of Vs/Vd is 0 there).
    # An earlier shortcut replaced the data by 12 pseudo-points built from the eigenvectors of the
    # 6×6 second moment; at ECEF scale the residual information lies far below the float64
    # resolution of that matrix, and J, ε̂ and the covariance came out wrong (issue 10).
    Rf = np.empty((3, 3))
    tau = np.empty(3)
    state = np.zeros(3)
    acc = np.empty(NACC)
    for kind in _lm_steps(direct, src, dst, Vs, Vd, frame, R1, tau0, sigma1, nfree, max_iter,
                          gtol, rv, rR, parts, nch, Rf, tau, state, acc):
        yield kind
    sigma = state[0]
    st = int(state[2])
    info[I_ITER] = state[1]
    info[I_STATUS] = st
    info[I_NBAD] = acc[_NBAD]
    if st == SINGULAR_WEIGHT and state[1] == 0:
        info[I_CODE] = SINGULAR_START
        return
    # --- back to the user's frame ------------------------------------------------------------
    # re-orthonormalise R (products of rotations drift by rounding): one Newton–Schulz step of
    # the polar decomposition, R <- R (3I - RᵀR)/2, squares the (tiny) deviation
    R[:, :] = 0.5 * _mm(Rf, 3.0 * np.eye(3) - _mm(Rf, Rf, ta=True))
    s = 1.0 if nfree == 6 else sigma * b / a
    Rc = _mv(R, c)
    for j in range(3):
        t[j] = b * tau[j] - s * Rc[j] + cp[j]
    res[0] = s
    res[1] = acc[_J]
    Jm = np.zeros((7, 7))
    _frame_jacobian(R, s, c, a, b, nfree, Jm)
    H = acc[_H:_H + 49].reshape(7, 7)
    Hinv = np.zeros((7, 7))
    if _inverse_jacobi(H, nfree, Hinv):
        T = np.zeros((7, 7))  # Jm·H⁻¹, then cov = T·Jmᵀ
        for i in range(nfree):
            for l in range(nfree):
                acc2 = 0.0
                for k in range(nfree):
                    acc2 += Jm[i, k] * Hinv[k, l]
                T[i, l] = acc2
        for i in range(nfree):
            for j in range(nfree):
                acc2 = 0.0
                for l in range(nfree):
                    acc2 += T[i, l] * Jm[j, l]
                cov[i, j] = acc2
        for i in range(nfree):
            for j in range(i):
                v = 0.5 * (cov[i, j] + cov[j, i])
                cov[i, j] = v
                cov[j, i] = v
    else:
        info[I_SINGULAR_H] = 1.0
    # gradient in the user's frame: Jmᵀ g_user = g_normalised, solved block by block
    # (Jm = [[I, 0, 0], [A, bI, c], [0, 0, b/a]])
    g = acc[_G:_G + 7]
    for i in range(3):
        grad[3 + i] = g[3 + i] / b
    if nfree == 7:
        acc3 = 0.0
        for i in range(3):
            acc3 += Jm[3 + i, 6] * grad[3 + i]
        grad[6] = (g[6] - acc3) * a / b
    for i in range(3):
        acc3 = 0.0
        for k in range(3):
            acc3 += Jm[3 + k, i] * grad[3 + k]
        grad[i] = g[i] - acc3


@njit(nogil=True, error_model="numpy")  # a generator: see "Reverse communication"
def _iso_steps(direct, src, dst, Vs, Vd, nfree, rv, rR, parts, nch, info, R, t, res, cov):
    """Method 1 (§6) for one problem as a generator of passes (drivers: fit_isotropic and
    fit_isotropic_threads): checks, closed form, J (9) at the estimate and the first-order
    covariance — the compiled twin of _closed_form.isotropic_covariance (same formulas:
    ∂ω/∂r_α = -G⁻¹[ũ'_α]×R, ∂ω/∂r'_α = G⁻¹[Rũ_α]×, G = tr B·I - B, B = K Rᵀ; ∂s/∂r_α = -s ũ_α/S,
    ∂s/∂r'_α = ũ'_α/(sS); δt = δr'_c - δs·Rr_c + s[Rr_c]×δω). Fills info, R, t, res = (s, J), cov."""
    n = src.shape[0]
    c, cp, ab, Ssrc, Sdst, K3 = _prepare_outputs()
    for kind in _prepare_steps(direct, src, dst, Vs, Vd, rv, rR, parts, nch, info, c, cp, ab, R,
                               Ssrc, Sdst, K3):
        yield kind
    if info[I_CODE] != OK:
        return
    a = ab[0]
    b = ab[1]
    s = 1.0 if nfree == 6 else b / a
    Rc = _mv(R, c)
    for j in range(3):
        t[j] = cp[j] - s * Rc[j]
    # J at the estimate, in the frame (τ = 0 there since t = r'_c - sRr_c)
    frame = _frame(c, 1.0 / a, cp, 1.0 / b)
    acc = np.empty(NACC)
    if _ask_eval(direct, src, dst, Vs, Vd, frame, R, np.zeros(3), s * a / b, rv, rR, acc):
        yield REQ_EVAL
        _sum_rows(parts, nch, NACC, acc)
    if acc[_NBAD] > 0:
        info[I_CODE] = SINGULAR_START
        info[I_NBAD] = acc[_NBAD]
        return
    res[0] = s
    res[1] = acc[_J]
    # B = K Rᵀ with K = Σ ũ'ũᵀ (user units, centred), G = tr B·I - B
    S = Ssrc[0, 0] + Ssrc[1, 1] + Ssrc[2, 2]
    B = _mm(K3, R, tb=True)
    B = 0.5 * (B + B.T)
    G = -B
    tr = B[0, 0] + B[1, 1] + B[2, 2]
    for j in range(3):
        G[j, j] += tr
    rR[0] = R
    rR[1] = np.linalg.inv(G)
    for k in range(3):
        rv[RV_C, k] = c[k]
        rv[RV_CP, k] = cp[k]
        rv[RV_RC, k] = Rc[k]
    rv[RV_ISO, 0] = s
    rv[RV_ISO, 1] = S
    rv[RV_ISO, 2] = nfree
    if _ask_pass(REQ_COV1, direct, src, dst, Vs, Vd, rv, rR, parts, nch):
        yield REQ_COV1
    row = np.empty(NACC)
    _sum_rows(parts, nch, 49, row)
    for r in range(nfree):
        for q in range(r, nfree):
            cov[r, q] = row[7 * r + q]
            cov[q, r] = row[7 * r + q]


# --- drivers -------------------------------------------------------------------------------------
# The serial drivers run the pipelines `direct` (they do every pass themselves and never yield);
# the threaded drivers serve the passes they yield with a prange over the chunks. The prange must
# sit in the body of the top-level function (see "Reverse communication" above). Results do not
# depend on the driver. `direct` is computed, not written as a literal, so that numba types it as
# bool in both and compiles each pipeline once.

@njit(cache=True, nogil=True, error_model="numpy")
def _outputs(n):
    info = np.zeros(NINFO)
    R = np.eye(3)
    t = np.zeros(3)
    res = np.array([1.0, np.inf])
    cov = np.full((7, 7), np.inf)
    grad = np.zeros(7)
    nch, parts, rv, rR = _pass_buffers(n)
    return info, R, t, res, cov, grad, nch, parts, rv, rR


@njit(cache=True, nogil=True, error_model="numpy")
def fit_ml(src, dst, Vs, Vd, nfree, max_iter, gtol):
    """Method 3 for one problem, serially. Returns (info, R, t, s, cost, cov_apriori, gradient_user).

    info[I_CODE] is a problem code (see the top of the module) with info[I_INDEX] the offending
    point and info[I_DEFECT] the covariance defect kind; otherwise info holds the iteration count,
    the LM status, the number of singular points, the warning flags (reflection, near-collinear
    with its whitened ratio) and whether H was singular. nfree: 7 similarity, 6 rigid."""
    n = src.shape[0]
    info, R, t, res, cov, grad, nch, parts, rv, rR = _outputs(n)
    for _ in _ml_steps(n >= 0, src, dst, Vs, Vd, nfree, max_iter, gtol, rv, rR, parts, nch, info,
                       R, t, res, cov, grad):
        pass
    return info, R, t, res[0], res[1], cov, grad


@njit(cache=True, parallel=True, error_model="numpy")
def fit_ml_threads(src, dst, Vs, Vd, nfree, max_iter, gtol):
    """fit_ml with every pass over the points spread over numba's threads (same results)."""
    n = src.shape[0]
    info, R, t, res, cov, grad, nch, parts, rv, rR = _outputs(n)
    for kind in _ml_steps(n < 0, src, dst, Vs, Vd, nfree, max_iter, gtol, rv, rR, parts, nch, info,
                          R, t, res, cov, grad):
        for k in prange(nch):
            _service(kind, src, dst, Vs, Vd, rv, rR, k * CHUNK, min(n, (k + 1) * CHUNK), parts[k])
    return info, R, t, res[0], res[1], cov, grad


@njit(cache=True, nogil=True, error_model="numpy")
def fit_isotropic(src, dst, Vs, Vd, nfree):
    """Method 1 for one problem, serially. Returns (info, R, t, s, cost, cov_apriori)."""
    n = src.shape[0]
    info, R, t, res, cov, _, nch, parts, rv, rR = _outputs(n)
    for _ in _iso_steps(n >= 0, src, dst, Vs, Vd, nfree, rv, rR, parts, nch, info, R, t, res, cov):
        pass
    return info, R, t, res[0], res[1], cov


@njit(cache=True, parallel=True, error_model="numpy")
def fit_isotropic_threads(src, dst, Vs, Vd, nfree):
    """fit_isotropic with every pass over the points spread over numba's threads (same results)."""
    n = src.shape[0]
    info, R, t, res, cov, _, nch, parts, rv, rR = _outputs(n)
    for kind in _iso_steps(n < 0, src, dst, Vs, Vd, nfree, rv, rR, parts, nch, info, R, t, res, cov):
        for k in prange(nch):
            _service(kind, src, dst, Vs, Vd, rv, rR, k * CHUNK, min(n, (k + 1) * CHUNK), parts[k])
    return info, R, t, res[0], res[1], cov


@njit(cache=True, parallel=True, error_model="numpy")
def fit_ml_batch(src, dst, Vs, Vd, nfree, max_iter, gtol):
    """fit_ml for B problems, one per thread: src, dst (B, N, 3); Vs, Vd (Bv, Nv, 3, 3)."""
    B = src.shape[0]
    info = np.zeros((B, NINFO))
    R = np.empty((B, 3, 3))
    t = np.empty((B, 3))
    s = np.empty(B)
    cost = np.empty(B)
    cov = np.empty((B, 7, 7))
    grad = np.empty((B, 7))
    for b in prange(B):
        vs = Vs[b] if Vs.shape[0] > 1 else Vs[0]
        vd = Vd[b] if Vd.shape[0] > 1 else Vd[0]
        ib, Rb, tb, sb, cb, covb, gb = fit_ml(src[b], dst[b], vs, vd, nfree, max_iter, gtol)
        info[b] = ib
        R[b] = Rb
        t[b] = tb
        s[b] = sb
        cost[b] = cb
        cov[b] = covb
        grad[b] = gb
    return info, R, t, s, cost, cov, grad
