"""The numpy reference pipeline of sim3fit: every step of Methods 1–3, the rotation-only fit and the
KCR bound done step by step in numpy around the core's LM and its J/gradient/H evaluation — the
slow, obviously-correct twin of the compiled pipelines (sim3fit._core.fit_ml, fit_isotropic,
fit_ml_rotation, fit_rotation, kcr_bound), which the tests compare with it. Not used by the package.

Its checks are the public layer's numpy checks (sim3fit._validate), its frame is the normalising
frame u = (r − c)/a, u' = (r' − c')/b of the core, its closed forms and first-order covariances
(Methods 1 and 2) are the numpy formulas below.
"""

import warnings as _warnings

import numpy as np

from sim3fit import _core
from sim3fit._core import LmStatus
from sim3fit._fns import fns_rotation
from sim3fit._validate import (LM_STATUS_MESSAGES, NEAR_COLLINEAR_RATIO, GeometryError, GeometryWarning,
                               as_covariances, as_points, coincident_message, collinear_message)
from sim3fit.fit import _DEFAULT_GTOL, _REFLECTION_WARNING, _collinear_warning, _singular_start_message
from twins import unpack
from sim3fit.results import RotationFit, SimilarityFit
from sim3fit.transform import Similarity


# --- the geometry checks (the core's in frame.hpp: coincident, collinear, whitened spread) ---------

# Perpendicular RMS spread below this fraction of the largest one: the points lie on a line.
_COLLINEAR_TOL = _core.COLLINEAR_TOL


def whitened_collinearity(points, mean_cov):
    """Ratio of the second to the first principal spread of the centred points after whitening
    by the mean covariance (the raw points when it is singular): 1 for a round cloud, 0 for a line."""
    d = points - points.mean(axis=0)
    w, U = np.linalg.eigh(0.5 * (mean_cov + mean_cov.T))
    if w[0] > 1e-12 * w[-1]:
        d = d @ (U / np.sqrt(w))  # coordinates in units of the noise's standard deviations
    axes = _principal_spreads(d)
    return float(axes[1] / axes[0])


def _principal_spreads(d):
    """RMS spreads of the rows of d along its principal axes, descending.

    From the singular values of the QR factor of d rather than the eigenvalues of dᵀd, which
    would square the condition and hide spreads below sqrt(eps) of the largest."""
    r = np.linalg.qr(d, mode="r")
    return np.linalg.svd(r, compute_uv=False) / np.sqrt(d.shape[0])


def spread(points):
    """Centroid, RMS distance from it, and the RMS spreads along the principal axes (descending).

    The centroid is taken about the first point, so that its rounding is relative to the spread
    of the points, not to their distance from the origin (as the core does it)."""
    c = points[0] + (points - points[0]).mean(axis=0)
    axes = _principal_spreads(points - c)
    return c, float(np.sqrt((axes**2).sum())), axes


def check_geometry(points, name, centred=True):
    """Raise GeometryError when `points` cannot determine a rotation: all coincident, or collinear.

    With centred=False (rotation only, about the origin) the configuration is taken as it is.
    Returns (centroid, RMS distance from it, principal spreads), the centroid zero if not centred."""
    if centred:
        c, rms, axes = spread(points)
        magnitude = float(np.abs(c).max())
    else:
        c = np.zeros(3)
        axes = _principal_spreads(points)
        rms = float(np.sqrt((axes**2).sum()))
        magnitude = 0.0
    # Coincident up to the rounding of the coordinates themselves.
    if rms == 0.0 or rms <= 1e-12 * magnitude:
        raise GeometryError(coincident_message(name, centred))
    if axes[1] <= _COLLINEAR_TOL * axes[0]:
        raise GeometryError(collinear_message(name, axes[1] / axes[0], centred))
    return c, rms, axes


# --- closed forms and first-order covariances (Methods 1 and 2) --------------------------------

def skew(v):
    """[v]×, for one vector (3,) or a stack (..., 3)."""
    v = np.asarray(v, dtype=float)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def svd_rotation(K):
    """The rotation R maximising tr(Rᵀ K), K = Σ r̃'_α r̃_αᵀ (Arun et al.; Umeyama's det fix).

    Returns (R, reflected): reflected is True when the unconstrained optimum is a reflection and
    the sign of the weakest singular direction was flipped to keep det R = +1."""
    U, S, Vt = np.linalg.svd(K)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    if d == 0:
        d = 1.0
    D = np.diag([1.0, 1.0, d])
    return U @ D @ Vt, bool(d < 0)


def reflection_fits_better(u, up):
    """True when the centred data fit far better by a reflection than by any rotation.

    Compares the least-squares residuals of the best similarity with a proper and with an improper
    orthogonal matrix, N·(1 - (σ1+σ2∓σ3)²/N²) for unit-RMS data (σ_i the singular values of K):
    "far better" means less than half. Nearly planar data (σ3 ≈ 0) never qualify."""
    un = u / np.sqrt((u**2).sum())
    upn = up / np.sqrt((up**2).sum())
    U, S, Vt = np.linalg.svd(upn.T @ un)
    if np.linalg.det(U) * np.linalg.det(Vt) >= 0:
        return False
    rss_rotation = 1.0 - (S[0] + S[1] - S[2]) ** 2
    rss_reflection = 1.0 - (S[0] + S[1] + S[2]) ** 2
    return bool(rss_reflection < 0.5 * rss_rotation)


def isotropic_fit(u, up, fix_scale=False):
    """Method 1 on centred data ũ, ũ' (any frame): RMS scale, SVD rotation.

    s = sqrt(Σ‖ũ'‖² / Σ‖ũ‖²) (not Umeyama's least-squares scale), R from {ũ} and {ũ'/s} (the
    1/s does not change R), s = 1 when fix_scale. The translation t = r'_c - s R r_c is formed by
    the caller, who knows the centroids. Returns (R, s, reflected)."""
    s = 1.0 if fix_scale else float(np.sqrt((up**2).sum() / (u**2).sum()))
    R, reflected = svd_rotation(up.T @ u)
    return R, s, reflected


def _propagate(u, up, Vs, Vd, R, s, c, fix_scale, rotation_jacobians, chunk=65536):
    """First-order covariance of (ω, t, s) for estimators that take the centroids, the RMS scale
    and some rotation: Σ_α J_α V_α J_αᵀ + J'_α V'_α J'_αᵀ over the data's covariances.

    u, up: centred data ũ = r - r_c, ũ' = r' - r'_c; c the source centroid r_c.
    rotation_jacobians(lo, hi) gives ∂ω/∂r_α and ∂ω/∂r'_α (m, 3, 3) for α in [lo, hi).
    The rest is common (left perturbation R <- exp([ω]×)R):
      s² = S'/S, S = Σ‖ũ‖²:  ∂s/∂r_α = -s ũ_α / S,   ∂s/∂r'_α = ũ'_α / (s S);
      t = r'_c - sRr_c:  δt = δr'_c - δs·Rr_c + s [Rr_c]× δω.
    Returns (7, 7), or (6, 6) without s when fix_scale (s = 1)."""
    n = u.shape[0]
    S = float((u**2).sum())
    Rc = R @ c
    Rc_x = skew(Rc)
    npar = 6 if fix_scale else 7
    cov = np.zeros((npar, npar))
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        uu, vv = u[lo:hi], up[lo:hi]
        Vs_c = Vs if Vs.shape[0] == 1 else Vs[lo:hi]
        Vd_c = Vd if Vd.shape[0] == 1 else Vd[lo:hi]
        m = hi - lo
        # Jacobians w.r.t. the source point r_α (m, npar, 3) and the destination point r'_α.
        Js = np.zeros((m, npar, 3))
        Jd = np.zeros((m, npar, 3))
        Js[:, 0:3], Jd[:, 0:3] = rotation_jacobians(lo, hi)
        sr = 1.0 if fix_scale else s
        Js[:, 3:6] = -sr * R / n + sr * Rc_x @ Js[:, 0:3]
        Jd[:, 3:6] = np.eye(3) / n + sr * Rc_x @ Jd[:, 0:3]
        if not fix_scale:
            ds_src = -s * uu / S
            ds_dst = vv / (s * S)
            Js[:, 6] = ds_src
            Jd[:, 6] = ds_dst
            Js[:, 3:6] -= Rc[None, :, None] * ds_src[:, None, :]
            Jd[:, 3:6] -= Rc[None, :, None] * ds_dst[:, None, :]
        # Σ_α J_α V_α J_αᵀ as one contraction over (α, k) (faster than einsum's path search)
        cov += np.tensordot(Js @ Vs_c, Js, axes=([0, 2], [0, 2]))
        cov += np.tensordot(Jd @ Vd_c, Jd, axes=([0, 2], [0, 2]))
    return 0.5 * (cov + cov.T)


def isotropic_covariance(u, up, Vs, Vd, R, s, c, fix_scale=False):
    """First-order covariance (per unit ε²) of Method 1's (ω, t, s) under the given covariances.

    R maximises tr(RᵀK), K = Σ ũ'_α ũ_αᵀ; stationarity makes B = K Rᵀ symmetric, and linearising
    it gives (tr B·I - B) δω = vee(δK Rᵀ - R δKᵀ) with δK = ũ'_α δr_αᵀ or δr'_α ũ_αᵀ (the
    centring terms cancel since Σ ũ_α = 0):
        ∂ω/∂r_α = -G⁻¹ [ũ'_α]× R,   ∂ω/∂r'_α = G⁻¹ [R ũ_α]×,   G = tr B·I - B.
    The scale does not enter R. See _propagate for t and s."""
    B = up.T @ u @ R.T
    B = 0.5 * (B + B.T)
    G_inv = np.linalg.inv(np.trace(B) * np.eye(3) - B)

    def rotation_jacobians(lo, hi):
        return -G_inv @ skew(up[lo:hi]) @ R, G_inv @ skew(u[lo:hi] @ R.T)

    return _propagate(u, up, Vs, Vd, R, s, c, fix_scale, rotation_jacobians)


def ml_rotation_covariance(u, up, Vs, Vd, R, s, c, fix_scale=False):
    """First-order covariance (per unit ε²) of Method 2's (ω, t, s): the ML rotation of
    x_α = ũ_α, y_α = ũ'_α/s with covariances V_α, V'_α/s², after centring and the RMS scale.

    R solves g(ω) = Σ A_αᵀ W_α e_α = 0 with e_α = y_α - R x_α, A_α = [R x_α]×,
    W_α = (R V_α Rᵀ + V'_α/s²)⁻¹; to first order in the noise (terms in e_α dropped, as in the
    Gauss–Newton H = Σ A_αᵀ W_α A_α) δω = -H⁻¹ Σ_α G_α δe_α with G_α = A_αᵀ W_α and
    δe_α = (δr'_α - δr'_c)/s - ũ'_α δs/s² - R (δr_α - δr_c): centring and scale now matter."""
    sr = 1.0 if fix_scale else s
    n = u.shape[0]
    Vs_all = np.broadcast_to(Vs, (n, 3, 3))
    Vd_all = np.broadcast_to(Vd, (n, 3, 3))
    x = u @ R.T
    W = np.linalg.inv(R @ Vs_all @ R.T + Vd_all / sr**2)
    G = skew(x).transpose(0, 2, 1) @ W  # A_αᵀ W_α
    H_inv = np.linalg.inv(np.einsum("nij,njk->ik", G, skew(x)))
    G_sum = G.sum(axis=0)
    # ∂(Σ G δe)/∂s · ∂s/∂r: the derivative in s of Σ G_α y_α (y = ũ'/s)
    g_s = -np.einsum("nij,nj->i", G, up) / sr**2
    S = float((u**2).sum())

    def rotation_jacobians(lo, hi):
        Gc = G[lo:hi] - G_sum / n
        d_src = -Gc @ R
        d_dst = Gc / sr
        if not fix_scale:
            d_src = d_src + g_s[None, :, None] * (-s * u[lo:hi] / S)[:, None, :]
            d_dst = d_dst + g_s[None, :, None] * (up[lo:hi] / (s * S))[:, None, :]
        return -H_inv @ d_src, -H_inv @ d_dst

    return _propagate(u, up, Vs, Vd, R, s, c, fix_scale, rotation_jacobians)


# --- the stepwise pipeline ------------------------------------------------------------------------

class _Problem:
    """Validated arrays and the normalising frame u = (r - c)/a, u' = (r' - c')/b."""

    def __init__(self, src, dst, src_cov, dst_cov, centred=True, names=("src", "dst")):
        self.src = as_points(src, names[0])
        self.dst = as_points(dst, names[1])
        if self.src.shape != self.dst.shape:
            raise ValueError(
                f"src and dst must have the same shape, got {self.src.shape} and {self.dst.shape}"
            )
        self.n = self.src.shape[0]
        self.Vs = as_covariances(src_cov, "src_cov", self.n, "dst_cov", dst_cov is not None)
        self.Vd = as_covariances(dst_cov, "dst_cov", self.n, "src_cov", src_cov is not None)
        self.c, self.a, _ = check_geometry(self.src, names[0], centred)
        self.cp, self.b, _ = check_geometry(self.dst, names[1], centred)
        if not centred:
            # rotation only: one common scale keeps σ = 1
            self.a = self.b = float(np.sqrt(0.5 * (self.a**2 + self.b**2)))

    def args(self):
        return (self.src, self.dst, self.Vs, self.Vd, self.c, 1.0 / self.a, self.cp, 1.0 / self.b)

    def to_normalised(self, R, t, s):
        """(τ, σ) of the normalised frame for the user-frame (R, t, s)."""
        return (s * (R @ self.c) + t - self.cp) / self.b, s * self.a / self.b

    def from_normalised(self, R, tau, sigma):
        s = sigma * self.b / self.a
        return self.b * tau - s * (R @ self.c) + self.cp, s

    def jacobian(self, R, s, npar):
        """∂(ω, t, s)/∂(ω, τ, σ): covariances map as Jm Σ Jmᵀ."""
        return frame_jacobians(R[None], np.array([s]), self.c[None], np.array([self.a]),
                               np.array([self.b]), npar)[0]

    def evaluate(self, R, tau, sigma):
        return unpack(_core.evaluate(*self.args(), np.ascontiguousarray(R, dtype=float),
                                     np.ascontiguousarray(tau, dtype=float), float(sigma)))

    @staticmethod
    def singular_point(nbad):
        return _singular_start_message(nbad)


def _geometry_warnings(P, R, s, centred=True):
    """Warnings (strings) about a configuration that determines the transformation only poorly."""
    out = []
    u = P.src - P.c
    up = P.dst - P.cp
    if reflection_fits_better(u, up):
        out.append(_REFLECTION_WARNING)
    if centred:
        mean_cov = P.Vs.mean(axis=0) + R.T @ P.Vd.mean(axis=0) @ R / s**2
        ratio = whitened_collinearity(P.src, mean_cov)
        if ratio < NEAR_COLLINEAR_RATIO:
            out.append(_collinear_warning(ratio))
    for w in out:
        _warnings.warn(w, GeometryWarning, stacklevel=3)
    return tuple(out)


def frame_jacobians(R, s, c, a, b, npar):
    """Stacked ∂(ω, t, s)/∂(ω, τ, σ) for the frames u = (r - c)/a, u' = (r' - c')/b (B problems).

    From t = b·τ - s·R·c + c' and s = σ·b/a, with R <- exp([ω]×)R:
    δt = b·δτ + s·[Rc]×·δω - (b/a)·Rc·δσ,  δs = (b/a)·δσ."""
    B = R.shape[0]
    Jm = np.zeros((B, npar, npar))
    Jm[:, 0:3, 0:3] = np.eye(3)
    if npar >= 6:
        Rc = np.einsum("bij,bj->bi", R, c)
        Jm[:, 3:6, 0:3] = s[:, None, None] * skew(Rc)
        Jm[:, 3:6, 3:6] = b[:, None, None] * np.eye(3)
        if npar == 7:
            Jm[:, 3:6, 6] = -(b / a)[:, None] * Rc
            Jm[:, 6, 6] = b / a
    return Jm


def inverse_hessians(H):
    """Stacked H⁻¹ of symmetric (B, n, n) H, via the Jacobi-scaled (correlation) form; the
    second value flags the problems whose H is numerically singular (their inverse is inf)."""
    H = 0.5 * (H + np.swapaxes(H, -1, -2))
    diag = np.diagonal(H, axis1=-2, axis2=-1)
    ok = np.all(diag > 0, axis=-1)
    scale = np.sqrt(np.where(diag > 0, diag, 1.0))
    Hn = H / (scale[..., :, None] * scale[..., None, :])
    w, U = np.linalg.eigh(np.where(ok[:, None, None], Hn, np.eye(H.shape[-1])))
    ok &= w[:, 0] > 1e-13 * w[:, -1]
    w = np.where(ok[:, None], w, 1.0)
    inv = np.einsum("bik,bk,bjk->bij", U, 1.0 / w, U) / (scale[..., :, None] * scale[..., None, :])
    inv = 0.5 * (inv + np.swapaxes(inv, -1, -2))
    inv[~ok] = np.inf
    return inv, ~ok


def _inverse_hessian(H):
    """H⁻¹ for one symmetric H; None when H is numerically singular."""
    inv, singular = inverse_hessians(H[None])
    return None if singular[0] else inv[0]


def orthonormalise(R):
    """Nearest rotation(s) to R (..., 3, 3): removes the drift of repeated products."""
    U, _, Vt = np.linalg.svd(R)
    return U @ Vt


def fit_stepwise(src, dst, src_cov, dst_cov, method, fix_scale, init, max_iter, gtol):
    """Every method step by step in numpy around the compiled LM: the reference for the
    compiled Method-3 pipeline (sim3fit._kernels), and the path of Methods 1 and 2 and of "ml"
    with an initial value."""
    P = _Problem(src, dst, src_cov, dst_cov)
    npar = 6 if fix_scale else 7
    dof = 3 * P.n - npar
    u = (P.src - P.c) / P.a
    up = (P.dst - P.cp) / P.b
    R1, _, _ = isotropic_fit(u, up, fix_scale=True)  # R only; s follows from the frame
    s1 = 1.0 if fix_scale else P.b / P.a
    tau1, sigma1 = P.to_normalised(R1, P.cp - s1 * (R1 @ P.c), s1)  # t = r'_c - sRr_c
    geometry_warnings = _geometry_warnings(P, R1, P.b / P.a)

    if method == "isotropic":
        return _closed_form_result(P, R1, s1, method, fix_scale, isotropic_covariance, 0, True,
                                   "closed form (Method 1)", geometry_warnings)
    if method == "ml-rotation":
        # Method 2 (§6): the ML rotation of {r̃_α} and {r̃'_α/s} with V0[r_α] and V0[r'_α]/s², by
        # FNS (Method 1's t and s). Lengths divided by a keep the data O(1).
        sa = s1 * P.a
        R2, iters, ok, msg = fns_rotation(u, np.ascontiguousarray((P.dst - P.cp) / sa),
                                          _per_point(P.Vs, P.n) / P.a**2, _per_point(P.Vd, P.n) / sa**2,
                                          max_iter=max(int(max_iter), 1))
        return _closed_form_result(P, R2, s1, method, fix_scale, ml_rotation_covariance, iters, ok,
                                   f"FNS rotation (Method 2): {msg}", geometry_warnings)

    if init is not None:
        if not isinstance(init, Similarity):
            raise ValueError(f"init must be a sim3fit.Similarity, got {type(init).__name__}")
        R0 = np.array(init.R)
        s0 = 1.0 if fix_scale else init.s
        tau0, sigma0 = P.to_normalised(R0, init.t, s0)
    else:
        R0, tau0, sigma0 = R1, tau1, sigma1
    run = _core.lm_fit(*P.args(), np.ascontiguousarray(R0, dtype=float), np.ascontiguousarray(tau0, dtype=float),
                       float(sigma0), npar, int(max_iter), float(gtol))
    R, tau, sigma, iters, status = run.R, run.tau, run.sigma, run.iterations, run.status
    J, _, nbad, g, H = unpack(run.evaluation)
    if status == LmStatus.SINGULAR_WEIGHT and iters == 0:
        raise ValueError(P.singular_point(nbad))
    R = orthonormalise(R)
    t, s = P.from_normalised(R, tau, sigma)
    if fix_scale:
        s = 1.0
    Jm = P.jacobian(R, s, npar)
    Hinv = _inverse_hessian(H[:npar, :npar])
    message = LM_STATUS_MESSAGES[status].format(max_iter=max_iter, nbad=nbad)
    converged = status == LmStatus.CONVERGED
    if Hinv is None:
        cov_ap = np.full((npar, npar), np.inf)
        if converged:
            converged = False
            message = LM_STATUS_MESSAGES[LmStatus.SINGULAR_HESSIAN]
    else:
        cov_ap = Jm @ Hinv @ Jm.T
    gradient = np.linalg.solve(Jm.T, g[:npar])
    eps2 = 2.0 * J / dof
    return SimilarityFit(R=R, t=t, s=s, cost=J, dof=dof, covariance=eps2 * cov_ap,
                         covariance_apriori=cov_ap, iterations=int(iters), converged=converged,
                         message=message, method=method, n_points=P.n, parameters="rigid" if fix_scale else "similarity",
                         gradient=gradient, warnings=geometry_warnings)


def _per_point(V, n):
    """(n, 3, 3) C-contiguous, broadcasting a shared (1, 3, 3) covariance."""
    return np.ascontiguousarray(np.broadcast_to(V, (n, 3, 3)))


def _closed_form_result(P, R, s, method, fix_scale, covariance_of, iterations, converged, message,
                        geometry_warnings):
    """SimilarityFit of the methods that take the centroids and RMS scale (Methods 1 and 2):
    t = r'_c - sRr_c, J (9) at the estimate, first-order covariance by `covariance_of`."""
    npar = 6 if fix_scale else 7
    dof = 3 * P.n - npar
    t = P.cp - s * (R @ P.c)
    tau, sigma = P.to_normalised(R, t, s)
    J, _, nbad, _, _ = P.evaluate(R, tau, sigma)
    if nbad:
        raise ValueError(P.singular_point(nbad))
    cov_ap = covariance_of(P.src - P.c, P.dst - P.cp, P.Vs, P.Vd, R, s, P.c, fix_scale)
    return SimilarityFit(R=R, t=t, s=s, cost=J, dof=dof, covariance=2.0 * J / dof * cov_ap,
                         covariance_apriori=cov_ap, iterations=int(iterations),
                         converged=bool(converged), message=message, method=method, n_points=P.n,
                         parameters="rigid" if fix_scale else "similarity", gradient=None, warnings=geometry_warnings)


def fit_rotation_reference(src, dst, src_cov=None, dst_cov=None, *, solver="lm", max_iter=100,
                 gtol=_DEFAULT_GTOL) -> RotationFit:
    """The rotation-only fit step by step (sim3fit.fit_rotation's twin, same arguments and result)."""
    if solver not in ("lm", "fns"):
        raise ValueError(f"solver must be 'lm' or 'fns', got {solver!r}")
    if not (isinstance(max_iter, (int, np.integer)) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    P = _Problem(src, dst, src_cov, dst_cov, centred=False)
    R0, _ = svd_rotation(P.dst.T @ P.src)
    geometry_warnings = _geometry_warnings(P, R0, 1.0, centred=False)
    if solver == "fns":
        R, iters, converged, message = fns_rotation(
            np.ascontiguousarray(P.src / P.a), np.ascontiguousarray(P.dst / P.a),
            _per_point(P.Vs, P.n) / P.a**2, _per_point(P.Vd, P.n) / P.a**2, max_iter=int(max_iter))
        J, _, nbad, g, H = P.evaluate(R, np.zeros(3), 1.0)
        if nbad:
            raise ValueError(P.singular_point(nbad))
    else:
        run = _core.lm_fit(*P.args(), np.ascontiguousarray(R0, dtype=float), np.zeros(3), 1.0, 3, int(max_iter),
                           float(gtol))
        R, iters, status = run.R, run.iterations, run.status
        J, _, nbad, g, H = unpack(run.evaluation)
        if status == LmStatus.SINGULAR_WEIGHT and iters == 0:
            raise ValueError(P.singular_point(nbad))
        converged = status == LmStatus.CONVERGED
        message = LM_STATUS_MESSAGES[status].format(max_iter=max_iter, nbad=nbad)
    Hinv = _inverse_hessian(H[:3, :3])
    if Hinv is None:
        Hinv = np.full((3, 3), np.inf)
        converged = False
        message = LM_STATUS_MESSAGES[LmStatus.SINGULAR_HESSIAN]
    dof = 3 * P.n - 3
    return RotationFit(R=orthonormalise(R), cost=J, dof=dof, covariance=2.0 * J / dof * Hinv,
                       covariance_apriori=Hinv, iterations=int(iters), converged=converged,
                       message=message, solver=solver, n_points=P.n, warnings=geometry_warnings)


def kcr_bound_reference(src_true, src_cov, dst_cov, transform, *, fix_scale=False) -> np.ndarray:
    """The KCR lower bound H̄⁻¹ on the covariance of (ω, t, s), per unit ε².

    H̄ is the Gauss–Newton Hessian (30) at the true points and the true similarity, where it is
    the Fisher information: no unbiased estimator has covariance smaller than ε²·H̄⁻¹ to first
    order. Returns (7, 7), or (6, 6) over (ω, t) with fix_scale.
    """
    if not isinstance(transform, Similarity):
        raise ValueError(f"transform must be a sim3fit.Similarity, got {type(transform).__name__}")
    src = as_points(src_true, "src_true")
    P = _Problem(src, transform.apply(src), src_cov, dst_cov, names=("src_true", "transform.apply(src_true)"))
    npar = 6 if fix_scale else 7
    tau, sigma = P.to_normalised(transform.R, transform.t, transform.s)
    _, _, nbad, _, H = P.evaluate(transform.R, tau, sigma)
    if nbad:
        raise ValueError(P.singular_point(nbad))
    Hinv = _inverse_hessian(H[:npar, :npar])
    if Hinv is None:
        raise ValueError("src_true: the Fisher information is singular; the parameters are not determined")
    Jm = P.jacobian(transform.R, transform.s, npar)
    return Jm @ Hinv @ Jm.T
