"""Synthetic problems with known truth, shared by the tests, the benchmarks and the examples."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .transform import Similarity

__all__ = ["Problem", "random_covariances", "random_problem", "random_problems", "sample_noise", "add_blunders",
           "ray_problem"]


@dataclass(frozen=True, eq=False)
class Problem:
    """Noisy correspondences with their covariances and the truth they were drawn from."""

    src: np.ndarray
    dst: np.ndarray
    src_cov: np.ndarray
    dst_cov: np.ndarray
    truth: Similarity
    src_true: np.ndarray
    dst_true: np.ndarray


def random_covariances(rng, n, scale=1.0, condition=10.0):
    """n random SPD matrices with eigenvalues spread log-uniformly over `condition`, times scale²."""
    rot = Rotation.random(n, random_state=rng).as_matrix().reshape(n, 3, 3)
    logc = np.log(condition)
    ev = np.exp(rng.uniform(-logc, 0.0, size=(n, 3)))
    ev[:, 0] = 1.0
    ev[:, 1] = np.exp(-logc)  # make the extreme condition actually attained
    rng.permuted(ev, axis=1, out=ev)
    C = np.einsum("nij,nj,nkj->nik", rot, ev, rot) * scale**2
    return 0.5 * (C + C.transpose(0, 2, 1))


def sample_noise(rng, cov):
    """One draw of N(0, cov) for each of the (n, 3, 3) covariances (PSD allowed)."""
    w, U = np.linalg.eigh(cov)
    z = rng.standard_normal(cov.shape[:-1]) * np.sqrt(np.clip(w, 0.0, None))
    return np.einsum("nij,nj->ni", U, z)


def random_problem(rng, n=20, *, noise=0.01, condition=10.0, angle=None, scale=None,
                   offset=0.0, extent=1.0, exact_src=False, truth=None):
    """Random anisotropic problem: src spread over `extent` around `offset`, dst = s·R·src + t.

    noise: the RMS size of the point noise (0 gives exact data, covariances still random).
    angle: rotation angle in radians (random axis); None draws a uniformly random rotation.
    exact_src: src is exact (src_cov = 0), all the noise is in dst.
    """
    rng = np.random.default_rng(rng)
    src_true = offset + extent * rng.standard_normal((n, 3))
    if truth is None:
        if angle is None:
            R = Rotation.random(random_state=rng).as_matrix()
        else:
            axis = rng.standard_normal(3)
            R = Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix()
        s = float(np.exp(rng.uniform(-0.5, 0.5))) if scale is None else float(scale)
        t = extent * rng.standard_normal(3)
        truth = Similarity(R, t, s)
    dst_true = truth.apply(src_true)
    unit = max(extent, 1e-300)
    Vs = np.zeros((n, 3, 3)) if exact_src else random_covariances(rng, n, unit, condition)
    Vd = random_covariances(rng, n, unit * truth.s, condition)
    src = src_true + (noise * sample_noise(rng, Vs) if noise else 0.0)
    dst = dst_true + (noise * sample_noise(rng, Vd) if noise else 0.0)
    return Problem(src=src, dst=dst, src_cov=Vs, dst_cov=Vd, truth=truth, src_true=src_true,
                   dst_true=dst_true)


def random_problems(rng, count, n, *, noise=0.01, condition=100.0):
    """count problems of n points at once, stacked for the batch API: src, dst (count, n, 3) and
    src_cov, dst_cov (count, n, 3, 3), random similarities (uniform rotation, s = e^U(−½, ½),
    t ~ N(0, I)), points N(0, I), per-point covariances of `condition` in both sets, noise ε."""
    rng = np.random.default_rng(rng)
    src_true = rng.standard_normal((count, n, 3))
    R = Rotation.random(count, random_state=rng).as_matrix().reshape(count, 3, 3)
    s = np.exp(rng.uniform(-0.5, 0.5, count))
    t = rng.standard_normal((count, 3))
    dst_true = s[:, None, None] * np.einsum("bij,bnj->bni", R, src_true) + t[:, None]
    Vs = random_covariances(rng, count * n, 1.0, condition)
    Vd = random_covariances(rng, count * n, 1.0, condition)
    src = src_true + noise * sample_noise(rng, Vs).reshape(count, n, 3)
    dst = dst_true + noise * sample_noise(rng, Vd).reshape(count, n, 3)
    return {"src": src, "dst": dst, "src_cov": Vs.reshape(count, n, 3, 3), "dst_cov": Vd.reshape(count, n, 3, 3)}


BLUNDER_PLACEMENTS = ("along", "across", "mixed")


def add_blunders(rng, dst, src_cov, dst_cov, truth, fraction, *, noise=1.0, placement="mixed",
                 sizes=(10.0, 100.0)):
    """dst with gross errors on round(fraction·N) random points, and the mask of those points.

    A blunder moves dst_α along an axis of the point's combined covariance
    M_α = s²·R·V0[r_α]·Rᵀ + V0[r'_α] (at the truth), by k·noise·sqrt(λ) with λ the variance on
    that axis and k log-uniform in `sizes`: k is the blunder's size in σ of its own direction (its
    Mahalanobis size). placement "along": the largest axis (where the noise is largest, so the
    blunder is large in metres but hides from a metric that knows the ellipsoid less well);
    "across": the smallest axis (small in metres: invisible to one isotropic threshold); "mixed":
    each blunder one of the two at random. The sign is random.
    """
    rng = np.random.default_rng(rng)
    if placement not in BLUNDER_PLACEMENTS:
        raise ValueError(f"placement must be one of {BLUNDER_PLACEMENTS}, got {placement!r}")
    n = dst.shape[0]
    k_out = int(round(fraction * n))
    mask = np.zeros(n, bool)
    mask[rng.choice(n, size=k_out, replace=False)] = True
    Vs = np.broadcast_to(src_cov, (n, 3, 3))
    Vd = np.broadcast_to(dst_cov, (n, 3, 3))
    M = truth.s**2 * truth.R @ Vs[mask] @ truth.R.T + Vd[mask]
    lam, E = np.linalg.eigh(M)
    largest = {"along": np.ones(k_out, bool), "across": np.zeros(k_out, bool),
               "mixed": rng.random(k_out) < 0.5}[placement]
    axis = np.where(largest, 2, 0)
    size = np.exp(rng.uniform(np.log(sizes[0]), np.log(sizes[1]), k_out)) * rng.choice([-1.0, 1.0], k_out)
    direction = E[np.arange(k_out), :, axis]
    out = np.array(dst, dtype=float)
    out[mask] += (noise * size * np.sqrt(lam[np.arange(k_out), axis]))[:, None] * direction
    return out, mask


def ray_covariances(points, across, ratio=10.0):
    """(N, 3, 3) covariances of σ = `across` across each point's viewing ray from the origin and
    `ratio`·σ along it, what a stereo or depth sensor gives."""
    u = points / np.linalg.norm(points, axis=1, keepdims=True)
    return across**2 * (np.eye(3) + (ratio**2 - 1.0) * u[:, :, None] * u[:, None, :])


def ray_problem(rng, n=200, *, blunder_fraction=0.8, across=0.005, ratio=10.0, blunder_size=(0.2, 1.0)):
    """The stereo-like scene of issue 25: n points 4–6 m in front of a camera at the origin (x, y
    in ±1 m), dst = 1.1·R·src + (0.1, −0.2, 0.3) m with R a random rotation of ~0.35 rad, ray
    covariances (:func:`ray_covariances`, σ = 5 mm across, 10:1) in both sets, absolute (ε = 1).
    `blunder_fraction` of dst are moved by a uniform `blunder_size` (metres) across their rays.
    Returns (Problem, blunder mask)."""
    rng = np.random.default_rng(rng)
    src_true = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(4, 6, n)]
    R = Rotation.from_rotvec(rng.normal(size=3) * 0.2).as_matrix()
    truth = Similarity(R, np.array([0.1, -0.2, 0.3]), 1.1)
    dst_true = truth.apply(src_true)
    Vs, Vd = ray_covariances(src_true, across, ratio), ray_covariances(dst_true, across, ratio)
    src = src_true + (np.linalg.cholesky(Vs) @ rng.normal(size=(n, 3, 1)))[..., 0]
    dst = dst_true + (np.linalg.cholesky(Vd) @ rng.normal(size=(n, 3, 1)))[..., 0]
    out = np.zeros(n, bool)
    out[rng.choice(n, int(round(blunder_fraction * n)), replace=False)] = True
    ray = dst_true[out] / np.linalg.norm(dst_true[out], axis=1, keepdims=True)
    d = np.cross(ray, rng.normal(size=ray.shape))
    dst[out] += rng.uniform(*blunder_size, out.sum())[:, None] * d / np.linalg.norm(d, axis=1, keepdims=True)
    return Problem(src=src, dst=dst, src_cov=Vs, dst_cov=Vd, truth=truth, src_true=src_true,
                   dst_true=dst_true), out
