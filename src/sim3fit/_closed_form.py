"""Method 1 of §6 (the isotropic closed form), and the first-order covariances of Methods 1 and 2."""

from __future__ import annotations

import numpy as np

__all__ = ["svd_rotation", "isotropic_fit", "isotropic_covariance", "ml_rotation_covariance", "skew"]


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
