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


@njit(cache=True, nogil=True, error_model="numpy")
def accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, start, stop, out):
    """One fused pass over points [start, stop): J (9), its exact gradient and the Gauss–Newton H.

    Per point, with q = R u, e = u' - σq - τ, P = R V Rᵀ, W = (σ²P + V')⁻¹ (8), y = W e:
      J     += ½ eᵀ W e                                   (9)
      ∇ω J  += σ y × (q + σ P y)                          (19)
      ∇τ J  += -y                                         (20)
      ∂J/∂σ += -(q·y) - σ yᵀ P y      (20) plus the term from ∂W/∂σ that (20) omits (NOTES, erratum 1)
      H     += Aᵀ W A,  A = ∂e/∂(ω, τ, σ) = [σ[q]×, -I, -q]   (22), (23), (27), (28), (29) without
               the spurious factor s in (29) (NOTES, erratum 2)
    """
    for k in range(out.shape[0]):
        out[k] = 0.0
    r00 = R[0, 0]; r01 = R[0, 1]; r02 = R[0, 2]
    r10 = R[1, 0]; r11 = R[1, 1]; r12 = R[1, 2]
    r20 = R[2, 0]; r21 = R[2, 1]; r22 = R[2, 2]
    ia2 = inv_a * inv_a
    ib2 = inv_b * inv_b
    s2 = sigma * sigma
    shared_s = Vs.shape[0] == 1
    shared_d = Vd.shape[0] == 1
    A = np.zeros((3, 7))
    WA = np.empty((3, 7))
    A[0, 3] = -1.0
    A[1, 4] = -1.0
    A[2, 5] = -1.0
    J = 0.0
    jscale = 0.0
    nbad = 0.0
    g = np.zeros(7)
    H = np.zeros((7, 7))
    for i in range(start, stop):
        ux = (src[i, 0] - csrc[0]) * inv_a
        uy = (src[i, 1] - csrc[1]) * inv_a
        uz = (src[i, 2] - csrc[2]) * inv_a
        vx = (dst[i, 0] - cdst[0]) * inv_b
        vy = (dst[i, 1] - cdst[1]) * inv_b
        vz = (dst[i, 2] - cdst[2]) * inv_b
        qx = r00 * ux + r01 * uy + r02 * uz
        qy = r10 * ux + r11 * uy + r12 * uz
        qz = r20 * ux + r21 * uy + r22 * uz
        ex = vx - sigma * qx - tau[0]
        ey = vy - sigma * qy - tau[1]
        ez = vz - sigma * qz - tau[2]

        j = 0 if shared_s else i
        c00 = Vs[j, 0, 0] * ia2; c01 = Vs[j, 0, 1] * ia2; c02 = Vs[j, 0, 2] * ia2
        c11 = Vs[j, 1, 1] * ia2; c12 = Vs[j, 1, 2] * ia2; c22 = Vs[j, 2, 2] * ia2
        # T = R V, then P = T Rᵀ (symmetric: six entries)
        t00 = r00 * c00 + r01 * c01 + r02 * c02
        t01 = r00 * c01 + r01 * c11 + r02 * c12
        t02 = r00 * c02 + r01 * c12 + r02 * c22
        t10 = r10 * c00 + r11 * c01 + r12 * c02
        t11 = r10 * c01 + r11 * c11 + r12 * c12
        t12 = r10 * c02 + r11 * c12 + r12 * c22
        t20 = r20 * c00 + r21 * c01 + r22 * c02
        t21 = r20 * c01 + r21 * c11 + r22 * c12
        t22 = r20 * c02 + r21 * c12 + r22 * c22
        p00 = t00 * r00 + t01 * r01 + t02 * r02
        p01 = t00 * r10 + t01 * r11 + t02 * r12
        p02 = t00 * r20 + t01 * r21 + t02 * r22
        p11 = t10 * r10 + t11 * r11 + t12 * r12
        p12 = t10 * r20 + t11 * r21 + t12 * r22
        p22 = t20 * r20 + t21 * r21 + t22 * r22

        k = 0 if shared_d else i
        m00 = s2 * p00 + Vd[k, 0, 0] * ib2
        m01 = s2 * p01 + Vd[k, 0, 1] * ib2
        m02 = s2 * p02 + Vd[k, 0, 2] * ib2
        m11 = s2 * p11 + Vd[k, 1, 1] * ib2
        m12 = s2 * p12 + Vd[k, 1, 2] * ib2
        m22 = s2 * p22 + Vd[k, 2, 2] * ib2

        # W = M⁻¹ (8) through the Cholesky factor M = L Lᵀ; a non-positive pivot means M is singular.
        ptol = _PIVOT_TOL * (m00 + m11 + m22)
        if not (m00 > ptol):
            nbad += 1.0
            continue
        l00 = np.sqrt(m00)
        l10 = m01 / l00
        l20 = m02 / l00
        d1 = m11 - l10 * l10
        if not (d1 > ptol):
            nbad += 1.0
            continue
        l11 = np.sqrt(d1)
        l21 = (m12 - l20 * l10) / l11
        d2 = m22 - l20 * l20 - l21 * l21
        if not (d2 > ptol):
            nbad += 1.0
            continue
        l22 = np.sqrt(d2)
        i00 = 1.0 / l00
        i11 = 1.0 / l11
        i22 = 1.0 / l22
        i10 = -l10 * i00 * i11
        i21 = -l21 * i11 * i22
        i20 = -(l20 * i00 + l21 * i10) * i22
        w00 = i00 * i00 + i10 * i10 + i20 * i20
        w01 = i10 * i11 + i20 * i21
        w02 = i20 * i22
        w11 = i11 * i11 + i21 * i21
        w12 = i21 * i22
        w22 = i22 * i22

        yx = w00 * ex + w01 * ey + w02 * ez
        yy = w01 * ex + w11 * ey + w12 * ez
        yz = w02 * ex + w12 * ey + w22 * ez
        J += 0.5 * (ex * yx + ey * yy + ez * yz)
        # J's size if the residuals were as large as the (centred) data: the scale of J's rounding.
        # The rounding of the centring itself is the same at every evaluation, so it is not noise.
        jscale += (vx * vx + vy * vy + vz * vz + s2 * (qx * qx + qy * qy + qz * qz)) * (w00 + w11 + w22) / 6.0

        pyx = p00 * yx + p01 * yy + p02 * yz
        pyy = p01 * yx + p11 * yy + p12 * yz
        pyz = p02 * yx + p12 * yy + p22 * yz
        zx = qx + sigma * pyx
        zy = qy + sigma * pyy
        zz = qz + sigma * pyz
        g[0] += sigma * (yy * zz - yz * zy)
        g[1] += sigma * (yz * zx - yx * zz)
        g[2] += sigma * (yx * zy - yy * zx)
        g[3] -= yx
        g[4] -= yy
        g[5] -= yz
        g[6] -= qx * yx + qy * yy + qz * yz + sigma * (yx * pyx + yy * pyy + yz * pyz)

        # A = [σ[q]×, -I, -q]; the -I block is constant and set once above.
        A[0, 1] = -sigma * qz; A[0, 2] = sigma * qy
        A[1, 0] = sigma * qz; A[1, 2] = -sigma * qx
        A[2, 0] = -sigma * qy; A[2, 1] = sigma * qx
        A[0, 6] = -qx; A[1, 6] = -qy; A[2, 6] = -qz
        for c in range(7):
            a0 = A[0, c]; a1 = A[1, c]; a2 = A[2, c]
            WA[0, c] = w00 * a0 + w01 * a1 + w02 * a2
            WA[1, c] = w01 * a0 + w11 * a1 + w12 * a2
            WA[2, c] = w02 * a0 + w12 * a1 + w22 * a2
        for r in range(7):
            for c in range(r, 7):
                H[r, c] += A[0, r] * WA[0, c] + A[1, r] * WA[1, c] + A[2, r] * WA[2, c]

    out[_J] = J
    out[_JSCALE] = jscale
    out[_NBAD] = nbad
    for r in range(7):
        out[_G + r] = g[r]
        for c in range(r, 7):
            out[_H + 7 * r + c] = H[r, c]
            out[_H + 7 * c + r] = H[r, c]


@njit(cache=True, nogil=True, error_model="numpy")
def evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, out):
    """J, gradient and H at (R, τ, σ), over all points.

    Serial on purpose: a cached function that calls a parallel=True one crashes when loaded from
    numba's cache (numba issue #8578, seen here in CI), so parallelism lives only in top-level
    kernels over independent problems (lm_fit_batch, fit_ml_batch)."""
    accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, 0, src.shape[0], out)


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
def cholesky_solve(A, b, n, x):
    """Solve A[:n,:n] x = b[:n] for symmetric positive-definite A; False if A is not PD."""
    L = np.zeros((n, n))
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
    y = np.empty(n)
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * y[k]
        y[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = y[i]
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
def _decrement(Hs, g, n, work):
    """Newton decrement gᵀHs⁻¹g (twice the decrease a Newton step predicts); -1 if Hs is not PD."""
    if not cholesky_solve(Hs, g, n, work):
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
def _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nfree, Hs):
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
        evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sp, gp)
        delta[i] = -h
        sm = _move(R, tau, sigma, delta, Rt, taut)
        evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sm, gm)
        for j in range(nfree):
            Hs[j, i] = (gp[_G + j] - gm[_G + j]) / (2.0 * h)
    for i in range(nfree):
        for j in range(i):
            v = 0.5 * (Hs[i, j] + Hs[j, i])
            Hs[i, j] = v
            Hs[j, i] = v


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
def lm_fit(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R0, tau0, sigma0, nfree,
           max_iter, gtol):
    """Levenberg–Marquardt of §5 on (ω, τ, σ)[:nfree], started at (R0, τ0, σ0).

    Steps (31)–(33): solve (H + C·D[H]) δ = -∇J with C starting at 1e-4, divided by 10 after an
    accepted step and multiplied by 10 after a rejected one; R <- exp([δω]×)R, τ += δτ, σ += δσ.
    H is the Gauss–Newton Hessian (30); after _EXACT_AFTER iterations without convergence
    (large residuals, where Gauss–Newton is slow) the exact Hessian replaces it.
    The paper's absolute test |J̃ - J| < 1e-10 is replaced by a relative one that also bounds the
    gradient: stop when the Newton decrement gᵀH⁻¹g, twice the decrease of J that a Newton step
    predicts, is below gtol·J (with J at the rounding floor counting as zero); when J can no
    longer be lowered measurably, a few undamped steps polish the gradient. The final state's J,
    gradient and Gauss–Newton H are returned, so the caller never re-evaluates.

    Returns (R, τ, σ, acc, iterations, status), acc the accumulator row at the returned state.
    """
    acc = np.empty(NACC)
    trial = np.empty(NACC)
    R = R0.copy()
    tau = tau0.copy()
    sigma = sigma0
    Rt = np.empty((3, 3))
    taut = np.empty(3)
    delta = np.zeros(7)
    work = np.zeros(7)
    Hs = np.zeros((7, 7))
    Hd = np.empty((7, 7))
    rhs = np.empty(7)

    evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, acc)
    if acc[_NBAD] > 0:
        return R, tau, sigma, acc, 0, SINGULAR_WEIGHT
    if not np.isfinite(acc[_J]):
        return R, tau, sigma, acc, 0, NONFINITE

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
            _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nfree, Hs)
        else:
            Hs[:, :] = acc[_H:_H + 49].reshape(7, 7) + S
        dec = _decrement(Hs, g, nfree, work)
        if dec < 0.0 and not exact and _SECANT:
            # the corrected model is not positive definite here: drop the correction
            S[:, :] = 0.0
            Hs[:, :] = acc[_H:_H + 49].reshape(7, 7)
            dec = _decrement(Hs, g, nfree, work)
        if dec < 0.0 and exact:
            # Far from the minimum the exact Hessian may be indefinite: measure with Gauss–Newton.
            dec = _decrement(acc[_H:_H + 49].reshape(7, 7), g, nfree, work)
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
            if not cholesky_solve(Hd, rhs, nfree, delta):
                C *= 10.0
                continue
            sigt = _move(R, tau, sigma, delta, Rt, taut)
            if not (sigt > 0.0):
                C *= 10.0
                continue
            evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sigt, trial)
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
            _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nfree, Hs)
        else:
            Hs[:, :] = acc[_H:_H + 49].reshape(7, 7) + S
        dec = _decrement(Hs, g, nfree, work)
        if dec < 0.0 and not exact:
            S[:, :] = 0.0
            Hs[:, :] = acc[_H:_H + 49].reshape(7, 7)
            dec = _decrement(Hs, g, nfree, work)
        for _ in range(_POLISH_STEPS):
            if dec < 0.0 or dec <= gtol * acc[_J] + floor or it >= max_iter:
                break
            J = acc[_J]
            for i in range(nfree):
                rhs[i] = -g[i]
            if not cholesky_solve(Hs, rhs, nfree, delta):
                break
            sigt = _move(R, tau, sigma, delta, Rt, taut)
            if not (sigt > 0.0):
                break
            evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sigt, trial)
            if trial[_NBAD] > 0 or not (trial[_J] <= J + 2.0 * _jtol(J, acc[_JSCALE])):
                break
            if exact:
                _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sigt, nfree, Hd)
            else:
                Hd[:, :] = trial[_H:_H + 49].reshape(7, 7) + S
            dec_t = _decrement(Hd, trial[_G:_G + 7], nfree, work)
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
            dec = _decrement(acc[_H:_H + 49].reshape(7, 7), acc[_G:_G + 7], nfree, work)
        if dec >= 0.0 and dec <= _GTOL_LIMIT * acc[_J] + floor:
            status = CONVERGED
        else:
            status = STALLED
        break
    return R, tau, sigma, acc, it, status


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
# End-to-end Method 3: checks, frame, Method-1 start, LM, covariance — one call per fit.
#
# Returns codes and numbers that sim3fit.fit turns into messages and results.
# Everything that fit.py's step-by-step numpy path does for method "ml" is done here in compiled
# code, so a fit of 10 points costs about as much as a numpy Umeyama, and the batch runs one of
# these per thread. The numpy path remains the reference (tests compare the two).
#
# Shared covariances. When every point has the same V0[r] and the same V0[r'], W is the same for
# all points and J, its gradient and H depend on the data only through the centroids and the 6×6
# second moment M of the stacked centred points (u, u'). Twelve pseudo-points ±sqrt(6/N)·z_k
# (M = Σ z_k z_kᵀ) with covariances scaled by 12/N reproduce every sum exactly, so the LM runs on
# 12 points whatever N is: the cost of the fit is one pass over the data, like Umeyama's.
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
    w = np.array([A[0, 0], A[1, 1], A[2, 2]])
    order = np.argsort(w)
    return w[order], E[:, order]


@njit(cache=True, nogil=True, error_model="numpy")
def _det3(A):
    return (A[0, 0] * (A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1])
            - A[0, 1] * (A[1, 0] * A[2, 2] - A[1, 2] * A[2, 0])
            + A[0, 2] * (A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0]))


@njit(cache=True, nogil=True, error_model="numpy")
def _spreads(P, c, axes):
    """Centroid c, RMS distance from it (returned) and principal RMS spreads (descending) of P.

    The spreads are measured along the eigenvectors of the scatter in a second pass, so a spread
    far below sqrt(eps) of the largest is still resolved (as by a QR of the centred points)."""
    n = P.shape[0]
    for k in range(3):
        acc = 0.0
        for i in range(n):
            acc += P[i, k]
        c[k] = acc / n
    S = np.zeros((3, 3))
    for i in range(n):
        d0 = P[i, 0] - c[0]
        d1 = P[i, 1] - c[1]
        d2 = P[i, 2] - c[2]
        S[0, 0] += d0 * d0; S[0, 1] += d0 * d1; S[0, 2] += d0 * d2
        S[1, 1] += d1 * d1; S[1, 2] += d1 * d2; S[2, 2] += d2 * d2
    S[1, 0] = S[0, 1]; S[2, 0] = S[0, 2]; S[2, 1] = S[1, 2]
    total = S[0, 0] + S[1, 1] + S[2, 2]
    w, E = eigh3(S)
    along = np.zeros(3)
    for i in range(n):
        d0 = P[i, 0] - c[0]
        d1 = P[i, 1] - c[1]
        d2 = P[i, 2] - c[2]
        for k in range(3):
            p = d0 * E[0, k] + d1 * E[1, k] + d2 * E[2, k]
            along[k] += p * p
    # eigh is ascending: axes descending
    for k in range(3):
        axes[k] = np.sqrt(along[2 - k] / n)
    return np.sqrt(total / n), S


@njit(cache=True, nogil=True, error_model="numpy")
def _frame_jacobian(R, s, c, a, b, npar, Jm):
    """∂(ω, t, s)/∂(ω, τ, σ), as sim3fit.fit.frame_jacobians."""
    for i in range(7):
        for j in range(7):
            Jm[i, j] = 0.0
    for i in range(3):
        Jm[i, i] = 1.0
    Rc = R @ c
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


@njit(cache=True, nogil=True, error_model="numpy")
def _check_inputs(src, dst, Vs, Vd, info):
    """Finite points, finite symmetric PSD covariances; True (with info filled) on a problem."""
    n = src.shape[0]
    for i in range(n):
        for k in range(3):
            if not np.isfinite(src[i, k]):
                info[I_CODE] = SRC_NONFINITE
                info[I_INDEX] = i
                return True
            if not np.isfinite(dst[i, k]):
                info[I_CODE] = DST_NONFINITE
                info[I_INDEX] = i
                return True
            if abs(src[i, k]) > RANGE_MAX or abs(dst[i, k]) > RANGE_MAX:
                info[I_CODE] = SRC_RANGE if abs(src[i, k]) > RANGE_MAX else DST_RANGE
                info[I_INDEX] = i
                info[I_RATIO] = max(abs(src[i, k]), abs(dst[i, k]))
                return True
    return _first_defect(Vs, SRC_COV_DEFECT, info) or _first_defect(Vd, DST_COV_DEFECT, info)


@njit(cache=True, nogil=True, error_model="numpy")
def _first_defect(V, code, info):
    """True (info filled with `code`, the index and the kind) at the first defective matrix of V."""
    for i in range(V.shape[0]):
        d = _defect(V[i])
        if d != 0:
            info[I_CODE] = code
            info[I_INDEX] = i
            info[I_DEFECT] = d
            return True
    return False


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
def _prepare(src, dst, Vs, Vd, info, c, cp, ab, R1):
    """What Methods 1 and 3 share: the checks, the frame (centroids c, c' and RMS sizes a, b in ab),
    Method 1's SVD rotation R1 (§6, det +1) and the warning flags. False when info holds a problem."""
    n = src.shape[0]
    if _check_inputs(src, dst, Vs, Vd, info):
        return False
    axes_s = np.empty(3)
    axes_d = np.empty(3)
    a, S_src = _spreads(src, c, axes_s)
    b, _ = _spreads(dst, cp, axes_d)
    code = _geometry_code(a, c, axes_s, b, cp, axes_d, info)
    if code != OK:
        info[I_CODE] = code
        return False
    ab[0] = a
    ab[1] = b
    # Method 1's rotation from the frame u = (r - c)/a, u' = (r' - c')/b
    inv_a = 1.0 / a
    inv_b = 1.0 / b
    Kc = np.zeros((3, 3))
    for i in range(n):
        for j in range(3):
            vj = (dst[i, j] - cp[j]) * inv_b
            for k in range(3):
                Kc[j, k] += vj * (src[i, k] - c[k]) * inv_a
    U, Sv, Vt = np.linalg.svd(Kc)
    det = _det3(U) * _det3(Vt)
    if det < 0:
        for j in range(3):
            U[j, 2] = -U[j, 2]
        # a reflection fits far better (cf. _closed_form.reflection_fits_better; Σ‖u‖² = Σ‖u'‖² = n)
        rot = (Sv[0] + Sv[1] - Sv[2]) / n
        ref = (Sv[0] + Sv[1] + Sv[2]) / n
        if 1.0 - ref * ref < 0.5 * (1.0 - rot * rot):
            info[I_REFLECT] = 1.0
    R1[:, :] = U @ Vt
    # near-collinear on the data whitened by the mean covariance (cf. _validate.whitened_collinearity)
    Vm = np.zeros((3, 3))
    Vdm = np.zeros((3, 3))
    for i in range(Vs.shape[0]):
        for j in range(3):
            for k in range(3):
                Vm[j, k] += Vs[i, j, k]
    for i in range(Vd.shape[0]):
        for j in range(3):
            for k in range(3):
                Vdm[j, k] += Vd[i, j, k]
    Vm /= Vs.shape[0]
    Vdm /= Vd.shape[0]
    ss = b / a
    Vm += R1.T @ Vdm @ R1 / (ss * ss)
    Vm = 0.5 * (Vm + Vm.T)
    w, E = eigh3(Vm)
    Sw = S_src
    if w[0] > 1e-12 * w[2]:
        T = np.empty((3, 3))
        for j in range(3):
            for k in range(3):
                T[j, k] = E[j, k] / np.sqrt(w[k])
        Sw = T.T @ S_src @ T
    ew, _ = eigh3(Sw)
    info[I_COLLIN] = np.sqrt(max(ew[1], 0.0) / ew[2]) if ew[2] > 0 else 0.0
    return True


@njit(cache=True, nogil=True, error_model="numpy")
def fit_ml(src, dst, Vs, Vd, nfree, max_iter, gtol):
    """Method 3 for one problem. Returns (info, R, t, s, cost, cov_apriori, gradient_user).

    info[I_CODE] is a problem code (see the top of the module) with info[I_INDEX] the offending
    point and info[I_DEFECT] the covariance defect kind; otherwise info holds the iteration count,
    the LM status, the number of singular points, the warning flags (reflection, near-collinear
    with its whitened ratio) and whether H was singular. nfree: 7 similarity, 6 rigid."""
    info = np.zeros(NINFO)
    R = np.eye(3)
    t = np.zeros(3)
    cov = np.full((7, 7), np.inf)
    grad = np.zeros(7)
    n = src.shape[0]
    c = np.empty(3)
    cp = np.empty(3)
    ab = np.empty(2)
    R1 = np.eye(3)
    if not _prepare(src, dst, Vs, Vd, info, c, cp, ab, R1):
        return info, R, t, 1.0, np.inf, cov, grad
    a = ab[0]
    b = ab[1]
    inv_a = 1.0 / a
    inv_b = 1.0 / b
    s1 = 1.0 if nfree == 6 else b / a
    sigma1 = s1 * a / b
    # --- LM -------------------------------------------------------------------------------
    tau0 = np.zeros(3)
    shared = Vs.shape[0] == 1 and Vd.shape[0] == 1 and n > 12
    if shared:
        # twelve pseudo-points with the data's centroid (zero) and second moment in the frame
        M = np.zeros((6, 6))
        z = np.empty(6)
        for i in range(n):
            for k in range(3):
                z[k] = (src[i, k] - c[k]) * inv_a
                z[3 + k] = (dst[i, k] - cp[k]) * inv_b
            for j in range(6):
                for k in range(6):
                    M[j, k] += z[j] * z[k]
        lam, Z = np.linalg.eigh(M)
        ps = np.empty((12, 3))
        pd = np.empty((12, 3))
        for kk in range(6):
            f = np.sqrt(max(lam[kk], 0.0) * 6.0 / n)
            for j in range(3):
                ps[2 * kk, j] = f * Z[j, kk]
                ps[2 * kk + 1, j] = -f * Z[j, kk]
                pd[2 * kk, j] = f * Z[3 + j, kk]
                pd[2 * kk + 1, j] = -f * Z[3 + j, kk]
        w12 = 12.0 / n
        Vs_p = np.empty((1, 3, 3))
        Vd_p = np.empty((1, 3, 3))
        Vs_p[0] = Vs[0] * (w12 * inv_a * inv_a)
        Vd_p[0] = Vd[0] * (w12 * inv_b * inv_b)
        zero = np.zeros(3)
        Rf, tau, sigma, acc, it, st = lm_fit(ps, pd, Vs_p, Vd_p, zero, 1.0, zero, 1.0, R1, tau0,
                                              sigma1, nfree, max_iter, gtol)
    else:
        Rf, tau, sigma, acc, it, st = lm_fit(src, dst, Vs, Vd, c, inv_a, cp, inv_b, R1, tau0,
                                              sigma1, nfree, max_iter, gtol)
    info[I_ITER] = it
    info[I_STATUS] = st
    info[I_NBAD] = acc[_NBAD]
    if st == SINGULAR_WEIGHT and it == 0:
        info[I_CODE] = SINGULAR_START
        return info, R, t, 1.0, np.inf, cov, grad
    # --- back to the user's frame ------------------------------------------------------------
    # re-orthonormalise R (products of rotations drift by rounding): one Newton–Schulz step of
    # the polar decomposition, R <- R (3I - RᵀR)/2, squares the (tiny) deviation
    R = 0.5 * Rf @ (3.0 * np.eye(3) - Rf.T @ Rf)
    s = 1.0 if nfree == 6 else sigma * b / a
    Rc = R @ c
    for j in range(3):
        t[j] = b * tau[j] - s * Rc[j] + cp[j]
    Jm = np.zeros((7, 7))
    _frame_jacobian(R, s, c, a, b, nfree, Jm)
    H = acc[_H:_H + 49].reshape(7, 7)
    Hinv = np.zeros((7, 7))
    if _inverse_jacobi(H, nfree, Hinv):
        for i in range(nfree):
            for j in range(nfree):
                acc2 = 0.0
                for k in range(nfree):
                    for l in range(nfree):
                        acc2 += Jm[i, k] * Hinv[k, l] * Jm[j, l]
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
    return info, R, t, s, acc[_J], cov, grad


@njit(cache=True, nogil=True, error_model="numpy")
def _skew_into(w, out):
    """out = [w]× (the diagonal stays as it is: zero)."""
    out[0, 1] = -w[2]; out[0, 2] = w[1]
    out[1, 0] = w[2]; out[1, 2] = -w[0]
    out[2, 0] = -w[1]; out[2, 1] = w[0]


@njit(cache=True, nogil=True, error_model="numpy")
def _matmul3(A, B, out):
    for r in range(3):
        for k in range(3):
            out[r, k] = A[r, 0] * B[0, k] + A[r, 1] * B[1, k] + A[r, 2] * B[2, k]


@njit(cache=True, nogil=True, error_model="numpy")
def fit_isotropic(src, dst, Vs, Vd, nfree):
    """Method 1 (§6) for one problem in one call: checks, closed form, J (9) at the estimate and the
    first-order covariance — the compiled twin of _closed_form.isotropic_covariance (same formulas:
    ∂ω/∂r_α = -G⁻¹[ũ'_α]×R, ∂ω/∂r'_α = G⁻¹[Rũ_α]×, G = tr B·I - B, B = K Rᵀ; ∂s/∂r_α = -s ũ_α/S,
    ∂s/∂r'_α = ũ'_α/(sS); δt = δr'_c - δs·Rr_c + s[Rr_c]×δω). Returns (info, R, t, s, cost, cov)."""
    info = np.zeros(NINFO)
    n = src.shape[0]
    c = np.empty(3)
    cp = np.empty(3)
    ab = np.empty(2)
    R = np.eye(3)
    t = np.zeros(3)
    cov = np.full((7, 7), np.inf)
    if not _prepare(src, dst, Vs, Vd, info, c, cp, ab, R):
        return info, R, t, 1.0, np.inf, cov
    a = ab[0]
    b = ab[1]
    s = 1.0 if nfree == 6 else b / a
    Rc = R @ c
    for j in range(3):
        t[j] = cp[j] - s * Rc[j]
    # J at the estimate, in the frame (τ = 0 there since t = r'_c - sRr_c)
    acc = np.empty(NACC)
    evaluate(src, dst, Vs, Vd, c, 1.0 / a, cp, 1.0 / b, R, np.zeros(3), s * a / b, acc)
    if acc[_NBAD] > 0:
        info[I_CODE] = SINGULAR_START
        info[I_NBAD] = acc[_NBAD]
        return info, R, t, 1.0, np.inf, cov
    # B = K Rᵀ with K = Σ ũ'ũᵀ (user units, centred), G = tr B·I - B
    K3 = np.zeros((3, 3))
    S = 0.0
    for i in range(n):
        for j in range(3):
            uj = src[i, j] - c[j]
            S += uj * uj
            for k in range(3):
                K3[k, j] += (dst[i, k] - cp[k]) * uj
    B = K3 @ R.T
    B = 0.5 * (B + B.T)
    G = -B
    tr = B[0, 0] + B[1, 1] + B[2, 2]
    for j in range(3):
        G[j, j] += tr
    Gi = np.linalg.inv(G)
    sr = 1.0 if nfree == 6 else s
    C = np.zeros((7, 7))
    Js = np.zeros((7, 3))
    Jd = np.zeros((7, 3))
    X = np.empty(3)
    cx = np.array([[0.0, -Rc[2], Rc[1]], [Rc[2], 0.0, -Rc[0]], [-Rc[1], Rc[0], 0.0]])
    eye_n = np.eye(3) / n
    # per-point buffers (no allocation inside the loop)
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
    for i in range(n):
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
                Td[r, k] = eye_n[r, k] + sr * Td[r, k]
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
                    acc2 = 0.0
                    for l in range(3):
                        acc2 += J3[r, l] * V[l, k]
                    X[k] = acc2
                for q in range(r, nfree):
                    acc3 = 0.0
                    for k in range(3):
                        acc3 += X[k] * J3[q, k]
                    C[r, q] += acc3
    for r in range(nfree):
        for q in range(r, nfree):
            cov[r, q] = C[r, q]
            cov[q, r] = C[r, q]
    return info, R, t, s, acc[_J], cov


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
