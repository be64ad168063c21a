"""Public estimators: fit_similarity (Methods 1–3 of the paper), fit_rotation, kcr_bound.

Model and conventions (see :mod:`sim3fit.transform`): dst ≈ s·R·src + t; every point α has
covariances ε²·V0[r_α] (src_cov) and ε²·V0[r'_α] (dst_cov), known up to the common factor ε²;
ω is a left perturbation R <- exp([ω]×)R; covariances of estimates are ordered (ω, t, s), in
radians, the user's units, and 1.
"""

from __future__ import annotations

import warnings as _warnings

import numpy as np

from . import _core
from ._core import LmStatus, ProblemCode

from ._arrays import read_only
from ._correlated import fit_similarity_correlated
from ._covariances import classify, classify_pair
from ._fns import fns_outcome
from ._validate import (DEFECT_MESSAGES, LM_STATUS_MESSAGES, MAX_COUNT, NEAR_COLLINEAR_RATIO, RANGE_MAX, GeometryError,
                        GeometryWarning, _as_float_array, as_points, check_gtol, check_max_iter,
                        coincident_message, collinear_message, nonfinite_error, not_psd_problem, parameter_set, point_error, points_shape_message,
                        range_error, thread_count)
from .results import RotationFit, SimilarityFit
from .transform import Similarity

__all__ = ["fit_similarity", "fit_rotation", "kcr_bound", "METHODS", "set_num_threads", "get_num_threads"]

METHODS = ("ml", "isotropic", "ml-rotation")

_DEFAULT_GTOL = 0.0  # iterate to machine precision (the polish phase of lm_fit ends it)


_REFLECTION_WARNING = (
    "dst looks like a mirror image of src: a reflection fits far better than any rotation "
    "(handedness mismatch, e.g. left- vs right-handed frames); the result is the best proper rotation")


def _collinear_warning(ratio):
    return (f"src: the points are nearly collinear (whitened spread across/along the line = "
            f"{ratio:.2e} < {NEAR_COLLINEAR_RATIO:g}); the rotation about that line is poorly "
            "determined — see std_errors")


def _singular_start_message(nbad):
    return (f"src_cov/dst_cov: s²·R·V0[r]·Rᵀ + V0[r'] is singular for {nbad} point(s) at the "
            "initial estimate (both covariances vanish in a common direction); give at least "
            "one of them a positive variance there")


# Single fits of at least this many points spread their passes over the core's threads (the
# result is bit for bit the same on any number of threads; below this the threads cost more
# than they save, see benchmarks/).
THREADS_MIN_POINTS = _core.THREADS_MIN_POINTS


def set_num_threads(n):
    """Set the number of threads of batches and of single fits of at least THREADS_MIN_POINTS
    points, for the whole process (default: the environment variable SIM3FIT_NUM_THREADS, else
    the number of CPUs). Results do not depend on it. In a child made by fork() sim3fit runs on
    one thread whatever is set (OpenMP's thread pool does not survive fork); processes started by
    spawn or forkserver have their own threads."""
    if not (isinstance(n, (int, np.integer)) and not isinstance(n, bool) and n >= 1):
        raise ValueError(f"n must be a positive integer, got {n!r}")
    _core.set_num_threads(int(n))


def get_num_threads():
    """The number of threads of batches and large single fits (see set_num_threads)."""
    return _core.get_num_threads()


# Counts beyond these are the same as these (the core takes C ints): an iteration limit of 2³¹ − 1
# never binds, and no machine has more threads than this.




def _check_options(method, max_iter, gtol=0.0):
    """The options every fit shares; returns max_iter as the core takes it."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    check_gtol(gtol)
    return check_max_iter(max_iter)






def _check_init(init):
    """A start the core can use: finite numbers whose squares and inverses stay normal."""
    if not isinstance(init, Similarity):
        raise ValueError(f"init must be a sim3fit.Similarity, got {type(init).__name__}")
    if not (1e-100 <= init.s <= 1e100):
        raise ValueError(f"init.s = {init.s!r} is not a usable starting scale (expected within [1e-100, 1e100])")
    big = float(np.abs(init.t).max())
    if big > RANGE_MAX:
        raise ValueError(f"init.t has components of magnitude {big:.3g} > {RANGE_MAX:g}; rescale the data")


def fit_similarity(src, dst, src_cov=None, dst_cov=None, *, method="ml", fix_scale=None,
                   init=None, max_iter=100, gtol=_DEFAULT_GTOL, threads=None, rotation_axis=None,
                   covariance_model=None, max_reevaluations=20, parameters=None) -> SimilarityFit:
    """Estimate the similarity dst ≈ s·R·src + t from corresponding points with covariances.

    Parameters
    ----------
    src, dst : (N, 3) array_like, N >= 3
        Corresponding points r_α and r'_α.
    src_cov, dst_cov : array_like or None
        Normalised covariances V0[r_α], V0[r'_α] (the true ones are ε² times these, ε unknown), in
        any of these forms: (N, 3, 3) one per point; (3, 3) one for every point (also when N = 3);
        (N, 3) per-axis variances; (N,) one variance per point; a scalar variance for all (0: exact
        points). None for both means the identity (equal isotropic noise of unknown size); None
        for one set only is refused (ambiguous: pass 0 for exact points). Either may be zero as
        long as s²·R·V0[r]·Rᵀ + V0[r'] is invertible for every point. Or, for method "ml", one
        (3N, 3N) matrix correlating all points, point-major (rows 3α..3α+2 are point α; see
        docs/sinex.md): the fit then minimises ½eᵀ(s²(I⊗R)V(I⊗R)ᵀ + V')⁻¹e, in O(N³).
    method : {"ml", "isotropic", "ml-rotation"}
        "ml": Method 3, the maximum-likelihood (R, t, s) jointly, minimising J of eq. (9) by
        Levenberg–Marquardt over so(3) × R³ × R (§5), started from Method 1.
        "isotropic": Method 1 of §6, the closed form (centroids, RMS scale, SVD rotation).
        "ml-rotation": Method 2 of §6, Method 1's t and s with the ML rotation.
    parameters : {"similarity", "rigid", "translation"}, optional
        Which parameters to estimate (default "similarity"):
        the 7 of (R, t, s), the 6 of (R, t) with s = 1, or the 3 of t with R = I and s = 1
        (dst ≈ src + t). "translation" is method "ml"'s closed form, the weighted mean
        t = (Σ W_α)⁻¹ Σ W_α (r'_α − r_α) with W_α = (V0[r_α] + V0[r'_α])⁻¹ (or its (3N, 3N)
        analogue), exact rather than first-order; it needs 2 points and no geometry, has
        dof = 3N − 3, and its covariances are (6, 6) over (ω, t) with zero ω rows and columns
        (docs/conventions.md). It takes no init or rotation_axis.
    init : Similarity, optional
        Starting value for "ml" instead of Method 1 (refused for the other methods, which have
        none).
    max_iter : int
        Iteration limit of the LM.
    fix_scale : bool, deprecated
        The older switch: True is ``parameters="rigid"`` (a DeprecationWarning; both given must
        agree).
    gtol : float
        Stop when the Newton decrement gᵀH⁻¹g (twice the predicted remaining decrease of J)
        is below gtol·J; the default 0 iterates until float64 allows no further progress.
    threads : int, optional
        Threads for a fit of at least ``THREADS_MIN_POINTS`` points (default: see
        :func:`set_num_threads`). The result does not depend on it.
    rotation_axis : (3,) array_like, optional
        Restrict R to rotations about this fixed axis (e.g. (0, 0, 1): yaw about gravity for
        trajectories of visual-inertial odometry), "ml" only: one rotation parameter θ instead of
        ω, so dof = 3N − 5 (similarity) or 3N − 4 (rigid). The covariances stay over (ω, t, s),
        with ω = θ·a (a the unit axis): the ω block is var(θ)·a·aᵀ. Started from the closed-form
        rotation about the axis (2-D Procrustes across it), or from ``init``, whose R must turn
        about the axis. Axes other than ±x, ±y, ±z are fitted in a frame whose z is the axis.
    covariance_model : callable, optional
        For covariances that depend on where a point is (a stereo triangulation, a range
        sensor): ``covariance_model(src_points, dst_points) -> (src_cov, dst_cov)``, (N, 3)
        arrays in, covariances in any form above out. "ml" then re-evaluates the covariances at
        its own estimates of the true points (the ML r̂_α, r̂'_α that eq. (9) eliminates) and
        refits from the last estimate, until no parameter moves by more than 1e-6 of its
        standard error; ``reevaluations`` on the result counts the rounds. The first fit uses
        src_cov and dst_cov, or the model at the measured points when both are None.
    max_reevaluations : int
        Rounds of re-evaluation before giving up (converged=False, with a message).

    Returns
    -------
    SimilarityFit
        Immutable; see its documentation for the fields. Numerical trouble (no convergence) is
        reported with ``converged=False`` and a message, not raised.

    Raises
    ------
    ValueError
        Bad shapes, fewer than 3 points, NaN/Inf, covariances not symmetric positive
        semi-definite, s²RVRᵀ + V' singular, coincident or collinear points.

    Notes
    -----
    Threads: "ml" and "isotropic" fits of at least ``THREADS_MIN_POINTS`` (20 000) points spread
    their passes over the data across the core's threads. The points are summed in fixed chunks,
    so the result is bit for bit the same on any number of threads. The GIL is released while
    the core computes.
    """
    if (type(src_cov) is _ND and type(dst_cov) is _ND and parameters is None and fix_scale is None and init is None
            and threads is None and rotation_axis is None and covariance_model is None and type(max_iter) is int
            and 1 <= max_iter <= MAX_COUNT and type(gtol) is float and 0.0 <= gtol < _INF
            and (method == "ml" or method == "isotropic")):
        # The common call: Method 3 or 1 on float64 C-contiguous src, dst (N, 3) and covariances
        # (N, 3, 3), the form the core reads as it is, with no option that changes the path. The
        # core checks the arrays' forms too (_core.fit_common: None for any other input, which
        # then takes the general path below, whose checks say what is wrong) and everything else;
        # the result, warnings and errors are the general path's (tests/test_fit_paths.py).
        core = _core.fit_common(src, dst, src_cov, dst_cov, 0 if method == "ml" else 1, max_iter, gtol)
        if core is not None:
            if core.quiet and (method == "isotropic" or core.converged):
                return SimilarityFit._from_core(core, True, _CLOSED_FORM if method == "isotropic" else _CONVERGED,
                                                method)
            return _compiled_result(core, src_cov, dst_cov, method, max_iter, False, 7, core.n_points)
    parameters = parameter_set(parameters, fix_scale)
    rigid = parameters != "similarity"
    if covariance_model is not None:
        return _fit_reevaluated(src, dst, src_cov, dst_cov, covariance_model, max_reevaluations, method=method,
                                init=init, max_iter=max_iter, gtol=gtol, threads=threads,
                                rotation_axis=rotation_axis, parameters=parameters)
    max_iter = _check_options(method, max_iter, gtol)
    if parameters == "translation":
        return _fit_translation_only(src, dst, src_cov, dst_cov, method, init, rotation_axis, threads)
    if init is not None and method != "ml":
        raise ValueError(f"init is a starting value for the iterative method 'ml'; method {method!r} is a "
                         "closed form (or starts from Method 1 by definition) and takes none")
    if init is not None:
        _check_init(init)
    nthreads = thread_count(threads)
    axis = None
    if rotation_axis is not None:
        if method != "ml":
            raise ValueError(f"rotation_axis is an option of method 'ml', got method {method!r}")
        axis = _unit_axis(rotation_axis)
    # the one classification of the covariances (sim3fit._covariances): every path below takes it
    src, dst = _compiled_points(src, dst)
    n = src.shape[0]
    Vs, Vd = classify_pair(src_cov, dst_cov, n)
    if Vs.is_dense or Vd.is_dense:  # correlated points: _correlated.py
        if axis is not None:
            raise ValueError("rotation_axis is not available with a (3N, 3N) covariance; give per-point covariances")
        fields, start_warnings = fit_similarity_correlated(src, dst, Vs, Vd, per_point_fit=fit_similarity,
                                                           method=method, parameters=parameters, init=init,
                                                           max_iter=max_iter, gtol=gtol)
        return _compiled_result(fields, None, None, "ml", max_iter, rigid, 6 if rigid else 7, n,
                                warnings=start_warnings)
    if axis is not None:
        return _fit_about_axis(src, dst, Vs.array, Vd.array, axis, rigid, init, max_iter, gtol, nthreads)
    Vs, Vd = Vs.array, Vd.array
    npar = 6 if rigid else 7
    if method == "ml":
        if init is None:
            core = _core.fit_ml(src, dst, Vs, Vd, npar, int(max_iter), float(gtol), nthreads)
        else:
            core = _core.fit_ml_from(src, dst, Vs, Vd, npar, int(max_iter), float(gtol), nthreads,
                                       np.ascontiguousarray(init.R), np.ascontiguousarray(init.t), init.s)
        return _compiled_result(core, Vs, Vd, method, max_iter, rigid, npar, n)
    if method == "isotropic":
        core = _core.fit_isotropic(src, dst, Vs, Vd, npar, nthreads)
        return _compiled_result(core, Vs, Vd, method, 0, rigid, npar, n)
    # Method 2 (§6): the ML rotation of {r̃_α} and {r̃'_α/s} with V0[r_α] and V0[r'_α]/s², by FNS
    core = _core.fit_ml_rotation(src, dst, Vs, Vd, npar, max(int(max_iter), 1), nthreads)
    converged, message = fns_outcome(core.fns, max_iter=max_iter)
    return _compiled_result(core, Vs, Vd, method, max_iter, rigid, npar, n,
                            fns=(converged, f"FNS rotation (Method 2): {message}"))


_ND = np.ndarray
_INF = float("inf")


def _fit_translation_only(src, dst, src_cov, dst_cov, method, init, rotation_axis, threads):
    """fit_similarity(parameters="translation"): the closed form of sim3fit._translation, given the
    points and the covariances classified (and checked: it computes in Python)."""
    from ._translation import MIN_POINTS, fit_translation

    if method != "ml":
        raise ValueError(f"parameters='translation' is fitted by method 'ml' (the weighted mean, a closed form); "
                         f"method {method!r} estimates a rotation")
    if init is not None:
        raise ValueError("init is a starting value for an iterative fit; parameters='translation' is a closed "
                         "form and takes none")
    if rotation_axis is not None:
        raise ValueError("rotation_axis restricts the rotation, which parameters='translation' fixes at R = I")
    thread_count(threads)
    src, dst = as_points(src, "src", MIN_POINTS), as_points(dst, "dst", MIN_POINTS)
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    return fit_translation(src, dst, *classify_pair(src_cov, dst_cov, src.shape[0], check=True))


def _unit_axis(axis):
    """The unit vector of a rotation_axis argument."""
    a = _as_float_array(axis, "rotation_axis")
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"rotation_axis must be 3 finite numbers, got {axis!r}")
    norm = float(np.linalg.norm(a))
    if not norm > 1e-150:
        raise ValueError(f"rotation_axis must be a non-zero vector, got {axis!r}")
    return a / norm


def _axis_frame(axis):
    """(k, Q): the core's axis index k and the rotation Q taking the data to a frame where the axis
    is e_k (Q = None when the axis is ±e_x, ±e_y or ±e_z: no change of frame)."""
    big = int(np.argmax(np.abs(axis)))
    if np.count_nonzero(axis) == 1:  # exactly ±e_k (a component of 1e-9 is an oblique axis)
        return big, None
    from scipy.spatial.transform import Rotation

    # the shortest rotation taking the axis to e_z (the axis is not ±e_z here)
    w = np.cross(axis, [0.0, 0.0, 1.0])
    sin = np.linalg.norm(w)  # atan2, not arccos(axis[2]): an axis 1e-9 from e_z has axis[2] == 1.0
    return 2, Rotation.from_rotvec(w / sin * np.arctan2(sin, axis[2])).as_matrix()


def _fit_about_axis(src, dst, Vs, Vd, axis, rigid, init, max_iter, gtol, nthreads):
    """fit_similarity's "ml" with R turning about `axis` only (see rotation_axis there); the points
    and the per-point covariances (1 or N, 3, 3) as the core reads them."""
    n = src.shape[0]
    npar = 6 if rigid else 7
    if init is not None and not np.allclose(init.R @ axis, axis, rtol=0.0, atol=1e-9):
        raise ValueError("init.R is not a rotation about rotation_axis (init.R @ axis != axis); start from a "
                         "rotation about the axis, or give no init")
    k, Q = _axis_frame(axis)
    if Q is not None:
        # The data about their centroids c, c', then in a frame whose z is the axis: x -> Q·(x − c),
        # x' -> Q·(x' − c'), V -> Q·V·Qᵀ (centred first: rotating ECEF-sized coordinates would
        # round them by ~1e-9 m).
        c, cp = src.mean(axis=0), dst.mean(axis=0)
        src, dst = np.ascontiguousarray((src - c) @ Q.T), np.ascontiguousarray((dst - cp) @ Q.T)
        Vs, Vd = (np.ascontiguousarray(Q @ np.asarray(V) @ Q.T) for V in (Vs, Vd))
    if init is None:
        core = _core.fit_ml(src, dst, Vs, Vd, npar, int(max_iter), float(gtol), nthreads, k)
    else:
        R0, t0 = (init.R, init.t) if Q is None else (Q @ init.R @ Q.T, Q @ (init.s * init.R @ c + init.t - cp))
        core = _core.fit_ml_from(src, dst, Vs, Vd, npar, int(max_iter), float(gtol), nthreads,
                                 np.ascontiguousarray(R0), np.ascontiguousarray(t0), init.s, k)
    R, t, s, cov_ap, cov, grad = core.R, core.t, core.s, core.covariance_apriori, core.covariance, core.gradient
    if Q is not None:
        # back: R = Qᵀ·R'·Q, t = c' − s·R·c + Qᵀ·t'. With R <- exp([ω]×)R and ω = Qᵀω':
        # δt = Qᵀδt' + s·[R·c]×·ω − R·c·δs, so (ω, t, s) = T·(ω', t', s') with T below.
        R = Q.T @ R @ Q
        Rc = R @ c
        t = cp - s * Rc + Q.T @ t
        T = np.eye(npar)
        T[:3, :3] = T[3:6, 3:6] = Q.T
        T[3:6, :3] = s * np.array([[0, -Rc[2], Rc[1]], [Rc[2], 0, -Rc[0]], [-Rc[1], Rc[0], 0]]) @ Q.T
        if npar == 7:
            T[3:6, 6] = -Rc
        grad = np.linalg.solve(T.T, grad)  # g' = Tᵀ·g
        cov_ap, cov = (np.where(np.isfinite(C), T @ np.where(np.isfinite(C), C, 0.0) @ T.T, np.inf)
                       for C in (cov_ap, cov))
    fit = _compiled_result(core, Vs, Vd, "ml", max_iter, rigid, npar, n, nfit=npar - 2,
                           arrays=(R, t, cov_ap, cov, grad))
    object.__setattr__(fit, "rotation_axis", read_only(axis))
    return fit


def _model_covariances(model, src_points, dst_points):
    """covariance_model's (src_cov, dst_cov) at the points, checked — forms and defects (NaN,
    range, symmetry, PSD) — so that its errors say it was the model. The model gets read-only
    copies: it can neither change the caller's data nor keep arrays the fit will change."""
    args = []
    for a in (src_points, dst_points):
        a = np.array(a, dtype=np.float64)
        a.setflags(write=False)
        args.append(a)
    out = model(*args)
    if not (isinstance(out, tuple) and len(out) == 2):
        raise ValueError(f"covariance_model must return a pair (src_cov, dst_cov), got {type(out).__name__}")
    n = src_points.shape[0]
    checked = []
    for value, name, other, other_name in ((out[0], "src_cov", out[1], "dst_cov"),
                                           (out[1], "dst_cov", out[0], "src_cov")):
        try:  # classified when made: the refits take these values as they are
            checked.append(classify(value, name, n, other_name, other is not None, dense=False, check=True))
        except ValueError as e:
            raise ValueError(f"covariance_model returned a bad {name}: {e}") from None
    return tuple(checked)


def _fit_reevaluated(src, dst, src_cov, dst_cov, model, rounds, **options):
    """fit_similarity with the covariances re-evaluated at the estimated true points (_reevaluate)."""
    import dataclasses

    from ._reevaluate import _FIRST_ORDER_LIMIT, _SETTLED, estimated_true_points, parameter_moves

    if not callable(model):
        raise ValueError(f"covariance_model must be callable, got {type(model).__name__}")
    if options["method"] != "ml":
        raise ValueError(f"covariance_model re-evaluates the ML fit (method 'ml'); method {options['method']!r} "
                         "takes the covariances as given")
    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 1:
        raise ValueError(f"max_reevaluations must be an integer >= 1, got {rounds!r}")
    src_pts, dst_pts = as_points(src, "src"), as_points(dst, "dst")
    if src_pts.shape == dst_pts.shape:  # else the fit below says so
        src_cov, dst_cov = classify_pair(src_cov, dst_cov, src_pts.shape[0])
        if src_cov.is_dense or dst_cov.is_dense:
            raise ValueError("covariance_model re-evaluates per-point covariances; a (3N, 3N) covariance is not one")
        if not (src_cov.given or dst_cov.given):
            src_cov, dst_cov = _model_covariances(model, src_pts, dst_pts)
    fit = fit_similarity(src_pts, dst_pts, src_cov, dst_cov, **options)
    if not fit.converged:
        return fit
    Vs, Vd = src_cov.array, dst_cov.array
    first = fit
    moves = []  # of the rounds so far, in standard errors
    for k in range(1, int(rounds) + 1):
        Vs, Vd = _model_covariances(model, *estimated_true_points(fit.R, fit.t, fit.s, src_pts, dst_pts, Vs, Vd))
        if options["parameters"] != "translation":  # a closed form: nothing to start from
            options["init"] = fit.transform
        with _warnings.catch_warnings():  # the first fit has issued the geometry warnings
            _warnings.simplefilter("ignore", GeometryWarning)
            new = fit_similarity(src_pts, dst_pts, Vs, Vd, **options)
        Vs, Vd = Vs.array, Vd.array
        move, from_first = parameter_moves(new, fit, first)
        fit = new
        # Every failure keeps the fit with the covariances as given (never worse than not asking).
        problem = None
        if not fit.converged:
            problem = f"the refit of round {k} failed ({fit.message})"
        elif from_first > _FIRST_ORDER_LIMIT:
            # a fixed point this far away is beyond the first-order regime the covariances describe
            problem = (f"round {k} moved the estimate by {from_first:.3g} standard errors from the "
                       f"fit with the covariances as given (more than {_FIRST_ORDER_LIMIT:g}: beyond first order)")
        elif move <= _SETTLED:
            return dataclasses.replace(fit, reevaluations=k)
        elif len(moves) >= 2 and move >= moves[-2]:
            # no contraction over two rounds (one alone may grow as another parameter takes the
            # lead): the fixed point is unstable or absent
            problem = (f"they diverge (round {k} moved the estimate by {move:.3g} standard errors, round {k - 2} "
                       f"by {moves[-2]:.3g})")
        elif k == rounds:
            problem = f"they did not settle in {rounds} rounds (the last moved the estimate by {move:.3g} standard errors)"
        if problem is not None:
            return dataclasses.replace(
                first, reevaluations=k, converged=False,
                message=f"covariances re-evaluated at the estimated true points: {problem}; this is the fit with the "
                        "covariances as given")
        moves.append(move)
    raise AssertionError("unreachable: the last round returns")


def _light_points(x, name):
    """as_points without the finiteness pass (the core checks that). Any float64 layout is
    taken as it is: the binding copies what is not C-contiguous."""
    a = x if type(x) is np.ndarray and x.dtype == _F64 else _as_float_array(x, name)
    shape = a.shape
    if len(shape) != 2 or shape[1] != 3:
        raise ValueError(points_shape_message(name, shape))
    if shape[0] < 3:
        raise ValueError(f"{name} has {shape[0]} points; at least 3 are needed")
    return a


_F64 = np.dtype(np.float64)




def pipeline_error(info, Vs, Vd, names=("src", "dst"), centred=True):
    """The error of the problem code of a sim3fit._core.FitInfo (None when there is none): a
    GeometryError for the geometry, a PointError (argument, index) for a bad point or covariance,
    else a ValueError. The one place the codes become messages (single fits raise it, batch rows
    report its text)."""
    code = info.code
    i = max(int(info.index), 0)
    if code == ProblemCode.OK:
        return None
    if code in (ProblemCode.SRC_NONFINITE, ProblemCode.DST_NONFINITE):
        return nonfinite_error(names[0] if code == ProblemCode.SRC_NONFINITE else names[1], i)
    if code in (ProblemCode.SRC_RANGE, ProblemCode.DST_RANGE):
        return range_error(names[0] if code == ProblemCode.SRC_RANGE else names[1], info.ratio, i)
    if code in (ProblemCode.SRC_COV_DEFECT, ProblemCode.DST_COV_DEFECT):
        name, V = ("src_cov", Vs) if code == ProblemCode.SRC_COV_DEFECT else ("dst_cov", Vd)
        kind = int(info.defect)
        if kind == _core.DefectKind.NONFINITE:
            return nonfinite_error(name, i)
        if kind == _core.DefectKind.NOT_PSD and np.all(np.isfinite(V[i])):
            return point_error(name, i, not_psd_problem(V[i]))
        return point_error(name, i, DEFECT_MESSAGES[kind])
    if code in (ProblemCode.SRC_COINCIDENT, ProblemCode.DST_COINCIDENT):
        return GeometryError(coincident_message(names[0] if code == ProblemCode.SRC_COINCIDENT else names[1],
                                                centred))
    if code in (ProblemCode.SRC_COLLINEAR, ProblemCode.DST_COLLINEAR):
        return GeometryError(collinear_message(names[0] if code == ProblemCode.SRC_COLLINEAR else names[1],
                                               info.ratio, centred))
    if code == ProblemCode.TOO_FEW_POINTS:
        return ValueError(f"the problem has {i} points; at least 3 are needed")
    if code == ProblemCode.SINGULAR_START:
        return ValueError(_singular_start_message(int(info.nbad)))
    return ValueError(f"unknown problem code {code}")


def pipeline_problem(info, Vs, Vd, names=("src", "dst"), centred=True):
    """The message of the problem code of a sim3fit._core.FitInfo (None when there is none)."""
    err = pipeline_error(info, Vs, Vd, names, centred)
    return None if err is None else str(err)


def pipeline_warnings(info, centred=True):
    """GeometryWarning texts from the flags of a sim3fit._core.FitInfo (the collinearity warning
    is about the centred configuration, so not for a rotation-only fit)."""
    out = []
    if info.reflection:
        out.append(_REFLECTION_WARNING)
    ratio = info.collinearity
    if centred and ratio < NEAR_COLLINEAR_RATIO:
        out.append(_collinear_warning(ratio))
    return tuple(out)


def pipeline_status(info, max_iter):
    """(converged, message) from the LM status of a sim3fit._core.FitInfo."""
    status = info.status
    if status == LmStatus.CONVERGED:
        if info.singular_h:
            return False, LM_STATUS_MESSAGES[LmStatus.SINGULAR_HESSIAN]
        return True, LM_STATUS_MESSAGES[LmStatus.CONVERGED]
    return False, LM_STATUS_MESSAGES[status].format(max_iter=max_iter, nbad=int(info.nbad))


_GEOMETRY_CODES = (ProblemCode.SRC_COINCIDENT, ProblemCode.DST_COINCIDENT, ProblemCode.SRC_COLLINEAR,
                   ProblemCode.DST_COLLINEAR)


def _compiled_points(src, dst):
    """The points as the core reads them (the covariances are classified for their count)."""
    src = _light_points(src, "src")
    dst = _light_points(dst, "dst")
    if src.shape != dst.shape:
        raise ValueError(f"src and dst must have the same shape, got {src.shape} and {dst.shape}")
    return src, dst


def _raise_problem(info, Vs, Vd, names=("src", "dst"), centred=True):
    """Raise the error of a problem code (pipeline_error), if there is one."""
    err = pipeline_error(info, Vs, Vd, names, centred)
    if err is not None:
        raise err


def _compiled_result(core, Vs, Vd, method, max_iter, rigid, npar, n, fns=None, names=("src", "dst"), nfit=None,
                     warnings=(), arrays=None):
    """The SimilarityFit of a core result (a sim3fit._core.Fit, whose arrays are fresh and
    read-only), or the error; `warnings`: geometry warnings already issued (the dense fit's
    start); `arrays`: (R, t, covariance_apriori, covariance, gradient) computed here instead (a
    change of frame), with `nfit` the parameters estimated."""
    dof = 3 * n - (npar if nfit is None else nfit)
    parameters = "rigid" if rigid else "similarity"
    if arrays is not None:  # read-only like the core's
        arrays = tuple(read_only(a) for a in arrays)
    if core.quiet and fns is None and not warnings:  # nothing to report (the common case, at once)
        if method == "isotropic":
            return SimilarityFit._from_core(core, True, _CLOSED_FORM, method, parameters, (), arrays, dof, n)
        if core.converged:
            return SimilarityFit._from_core(core, True, _CONVERGED, method, parameters, (), arrays, dof, n)
    info = core.info
    if info.code != ProblemCode.OK:
        _raise_problem(info, Vs, Vd, names)
    geometry_warnings = tuple(warnings) + _issue_warnings(info)
    if method == "isotropic":
        converged, message = True, _CLOSED_FORM
    elif fns is not None:
        converged, message = fns
    else:
        converged, message = pipeline_status(info, max_iter)
    return SimilarityFit._from_core(core, converged, message, method, parameters, geometry_warnings, arrays, dof, n)


_CLOSED_FORM = "closed form (Method 1)"
_CONVERGED = LM_STATUS_MESSAGES[LmStatus.CONVERGED]


def _issue_warnings(info, centred=True, stacklevel=4):
    """The GeometryWarning texts of a core result, each also issued (stacklevel: the user's call,
    counted from here)."""
    if not info.reflection and (not centred or info.collinearity >= NEAR_COLLINEAR_RATIO):
        return ()
    texts = pipeline_warnings(info, centred)
    for w in texts:
        _warnings.warn(w, GeometryWarning, stacklevel=stacklevel)
    return texts


def fit_rotation(src, dst, src_cov=None, dst_cov=None, *, solver="lm", max_iter=100,
                 gtol=_DEFAULT_GTOL, threads=None) -> RotationFit:
    """Maximum-likelihood rotation dst ≈ R·src (no translation, no scale) with covariances.

    Minimises J(R) = ½ Σ (r'_α - R r_α)ᵀ (R V0[r_α] Rᵀ + V0[r'_α])⁻¹ (r'_α - R r_α).
    solver "lm" (default): the rotation-only case of Method 3's Levenberg–Marquardt, started
    from the SVD rotation of the uncentred points; it decreases J at every step and converges
    on every problem tested. solver "fns": FNS on the quaternion (the authors' previous work;
    derivation in docs/method2.md), which needs no initial value. Where both converge they agree
    to rounding. FNS can fail to converge on few points with very anisotropic covariances —
    about a third of the problems at condition 1e8 with 1 % noise, and at condition 1e4 with
    noise near 30 % of the spread: it then returns converged=False and its lowest-J iterate,
    which may be above the LM's minimum. Covariances take the forms of :func:`fit_similarity`.
    Returns a RotationFit; its covariance is over ω (radians), H⁻¹ of the Gauss–Newton Hessian
    at the estimate (scaled by ε̂² = 2J/dof).
    """
    if solver not in ("lm", "fns"):
        raise ValueError(f"solver must be 'lm' or 'fns', got {solver!r}")
    max_iter = check_max_iter(max_iter)
    check_gtol(gtol)
    nthreads = thread_count(threads)
    src, dst = _compiled_points(src, dst)
    n = src.shape[0]
    Vs, Vd = (c.array for c in classify_pair(src_cov, dst_cov, n, dense=False))
    core = _core.fit_rotation(src, dst, Vs, Vd, 0 if solver == "lm" else 1, int(max_iter), float(gtol), nthreads)
    info = core.info
    if info.code != ProblemCode.OK:
        _raise_problem(info, Vs, Vd, centred=False)
    geometry_warnings = _issue_warnings(info, centred=False, stacklevel=3)
    if solver == "fns":
        converged, message = fns_outcome(core.fns, max_iter=max_iter)
    else:
        converged, message = pipeline_status(info, max_iter)
    if info.singular_h:
        converged, message = False, LM_STATUS_MESSAGES[LmStatus.SINGULAR_HESSIAN]
    return RotationFit(R=core.R, cost=core.cost, dof=3 * n - 3, covariance=core.covariance,
                       covariance_apriori=core.covariance_apriori,
                       iterations=info.iterations, converged=converged, message=message, solver=solver,
                       n_points=n, warnings=geometry_warnings)


def kcr_bound(src_true, src_cov, dst_cov, transform, *, fix_scale=None, rotation_axis=None,
              parameters=None) -> np.ndarray:
    """The KCR lower bound H̄⁻¹ on the covariance of (ω, t, s), per unit ε².

    H̄ is the Gauss–Newton Hessian (30) at the true points and the true similarity, where it is
    the Fisher information: no unbiased estimator has covariance smaller than ε²·H̄⁻¹ to first
    order. Covariances take the forms of :func:`fit_similarity`. Returns (7, 7), or (6, 6) over
    (ω, t) with ``parameters="rigid"`` (``fix_scale=True``, the deprecated spelling). With
    ``rotation_axis`` (a unit axis a, as in fit_similarity) the rotation has one parameter θ
    (ω = θ·a): the bound of (θ, t, s) expressed over (ω, t, s), its ω block var(θ)·a·aᵀ;
    transform.R must turn about the axis.
    """
    if not isinstance(transform, Similarity):
        raise ValueError(f"transform must be a sim3fit.Similarity, got {type(transform).__name__}")
    src = as_points(src_true, "src_true")
    dst = np.ascontiguousarray(transform.apply(src))
    n = src.shape[0]
    Vs, Vd = (c.array for c in classify_pair(src_cov, dst_cov, n, dense=False))
    npar = 6 if parameter_set(parameters, fix_scale, ("similarity", "rigid"), "kcr_bound") == "rigid" else 7
    R, t, k, T = transform.R, transform.t, -1, None
    if rotation_axis is not None:
        axis = _unit_axis(rotation_axis)
        if not np.allclose(R @ axis, axis, rtol=0.0, atol=1e-9):
            raise ValueError("transform.R is not a rotation about rotation_axis (R @ axis != axis)")
        k, Q = _axis_frame(axis)
        if Q is not None:
            src, dst, R, t = src @ Q.T, dst @ Q.T, Q @ R @ Q.T, Q @ t
            Vs, Vd = (Q @ np.asarray(V) @ Q.T for V in (Vs, Vd))
            src, dst, Vs, Vd = (np.ascontiguousarray(a) for a in (src, dst, Vs, Vd))
            T = np.eye(npar)
            T[:3, :3] = T[3:6, 3:6] = Q.T
    at_truth = _core.kcr_bound(src, dst, Vs, Vd, npar, np.ascontiguousarray(R), np.ascontiguousarray(t),
                               transform.s, k)
    info, bound = at_truth.info, at_truth.covariance_apriori
    if info.code != ProblemCode.OK:
        _raise_problem(info, Vs, Vd, ("src_true", "transform.apply(src_true)"))
    if info.singular_h:
        raise ValueError("src_true: the Fisher information is singular; the parameters are not determined")
    return np.array(bound) if T is None else T @ bound @ T.T
