"""Private compiled kernels for the Mahalanobis cost (9) and its Levenberg–Marquardt minimisation (§5).

No policy lives here: inputs are validated C-contiguous float64 arrays, and trouble is returned as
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
# Iterations of Gauss–Newton LM before the exact Hessian takes over.
_EXACT_AFTER = 10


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


@njit(cache=True, parallel=True, error_model="numpy")
def _accumulate_chunks(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nchunks, partial, out):
    n = src.shape[0]
    for c in prange(nchunks):
        accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma,
                         c * n // nchunks, (c + 1) * n // nchunks, partial[c])
    for k in range(out.shape[0]):
        acc = 0.0
        for c in range(nchunks):
            acc += partial[c, k]
        out[k] = acc


@njit(cache=True, nogil=True, error_model="numpy")
def evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nchunks, partial, out):
    """J, gradient and H at (R, τ, σ); over `nchunks` threads when nchunks > 1."""
    if nchunks <= 1:
        accumulate_range(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, 0, src.shape[0], out)
    else:
        _accumulate_chunks(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nchunks, partial, out)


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
def _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nfree, nchunks,
                partial, Hs):
    """The exact Hessian, by central differences of the exact gradient through the update (32).

    Used once the Gauss–Newton model converges slowly: it neglects the curvature that comes from
    W depending on R and s, which matters when the residuals are large (a misfitting model)."""
    h = 1e-5
    delta = np.zeros(7)
    Rt = np.empty((3, 3))
    taut = np.empty(3)
    gp = np.empty(NACC)
    gm = np.empty(NACC)
    for i in range(nfree):
        delta[:] = 0.0
        delta[i] = h
        sp = _move(R, tau, sigma, delta, Rt, taut)
        evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sp, nchunks, partial, gp)
        delta[i] = -h
        sm = _move(R, tau, sigma, delta, Rt, taut)
        evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sm, nchunks, partial, gm)
        for j in range(nfree):
            Hs[j, i] = (gp[_G + j] - gm[_G + j]) / (2.0 * h)
    for i in range(nfree):
        for j in range(i):
            v = 0.5 * (Hs[i, j] + Hs[j, i])
            Hs[i, j] = v
            Hs[j, i] = v


@njit(cache=True, nogil=True, error_model="numpy")
def lm_fit(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R0, tau0, sigma0, nfree,
           max_iter, gtol, nchunks):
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
    partial = np.zeros((max(nchunks, 1), NACC))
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

    evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nchunks, partial, acc)
    if acc[_NBAD] > 0:
        return R, tau, sigma, acc, 0, SINGULAR_WEIGHT
    if not np.isfinite(acc[_J]):
        return R, tau, sigma, acc, 0, NONFINITE

    C = 1e-4
    status = MAX_ITER
    it = 0
    exact = False
    while True:
        J = acc[_J]
        floor = _FLOOR_FACTOR * acc[_JSCALE]
        g = acc[_G:_G + 7]
        if it >= _EXACT_AFTER:
            exact = True
        if exact:
            _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nfree, nchunks,
                        partial, Hs)
        else:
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
            evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sigt, nchunks, partial, trial)
            Jt = trial[_J]
            # Step (6): accept J̃ < J, or J̃ ≈ J to within the rounding of J itself.
            if trial[_NBAD] == 0 and np.isfinite(Jt) and Jt <= J + _JROUND * J + floor:
                accepted = True
                break
            C *= 10.0
        if accepted:
            R[:, :] = Rt
            tau[:] = taut
            sigma = sigt
            acc[:] = trial
            C = max(C / 10.0, 1e-12)
            if J - acc[_J] > _JROUND * J + floor:
                continue
        # J cannot be lowered measurably any more (step (7)'s J̃ ≈ J). Differences of J resolve
        # the optimum only to ~sqrt(eps) of its uncertainty; the gradient resolves it further, so
        # polish with undamped Newton steps while they keep shrinking the decrement.
        g = acc[_G:_G + 7]
        if exact:
            _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nfree, nchunks,
                        partial, Hs)
        else:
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
            evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sigt, nchunks, partial, trial)
            if trial[_NBAD] > 0 or not (trial[_J] <= J + 2.0 * (_JROUND * J + floor)):
                break
            if exact:
                _fd_hessian(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, Rt, taut, sigt, nfree,
                            nchunks, partial, Hd)
            else:
                Hd[:, :] = trial[_H:_H + 49].reshape(7, 7)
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
        # At the precision limit, converged when the gradient is negligible by a looser standard.
        if dec >= 0.0 and dec <= _GTOL_LIMIT * acc[_J] + floor:
            status = CONVERGED
        else:
            status = STALLED
        break
    return R, tau, sigma, acc, it, status


@njit(cache=True, nogil=True, error_model="numpy")
def evaluate_at(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nchunks):
    """The accumulator row (J, gradient, H, ...) at one state: for costs of other methods and KCR."""
    partial = np.zeros((max(nchunks, 1), NACC))
    out = np.empty(NACC)
    evaluate(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R, tau, sigma, nchunks, partial, out)
    return out


def unpack(acc):
    """(J, jscale, nbad, gradient (7,), H (7, 7)) from an accumulator row."""
    return (float(acc[_J]), float(acc[_JSCALE]), int(acc[_NBAD]),
            np.array(acc[_G:_G + 7]), np.array(acc[_H:_H + 49]).reshape(7, 7))


@njit(cache=True, parallel=True, error_model="numpy")
def lm_fit_batch(src, dst, Vs, Vd, csrc, inv_a, cdst, inv_b, R0, tau0, sigma0, active, nfree,
                 max_iter, gtol):
    """lm_fit for B independent problems in parallel (one thread per problem, serial inside).

    src, dst: (B, N, 3); Vs, Vd: (Bv, Nv, 3, 3) with Bv in {1, B} and Nv in {1, N} (shared
    covariances are not copied); per-problem frames csrc, cdst (B, 3), inv_a, inv_b (B,); start
    values R0 (B, 3, 3), tau0 (B, 3), sigma0 (B,); problems with active[b] False are skipped."""
    B = src.shape[0]
    R = np.empty((B, 3, 3))
    tau = np.empty((B, 3))
    sigma = np.empty(B)
    acc = np.zeros((B, NACC))
    iters = np.zeros(B, dtype=np.int64)
    status = np.full(B, -1, dtype=np.int64)
    for b in prange(B):
        if not active[b]:
            R[b] = R0[b]
            tau[b] = tau0[b]
            sigma[b] = sigma0[b]
            continue
        vs = Vs[b] if Vs.shape[0] > 1 else Vs[0]
        vd = Vd[b] if Vd.shape[0] > 1 else Vd[0]
        Rb, taub, sb, accb, itb, stb = lm_fit(src[b], dst[b], vs, vd, csrc[b], inv_a[b], cdst[b],
                                             inv_b[b], R0[b], tau0[b], sigma0[b], nfree, max_iter,
                                             gtol, 1)
        R[b] = Rb
        tau[b] = taub
        sigma[b] = sb
        acc[b] = accb
        iters[b] = itb
        status[b] = stb
    return R, tau, sigma, acc, iters, status
