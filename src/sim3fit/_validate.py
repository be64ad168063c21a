"""Input checking of the public layer: every message names the argument and the problem."""

from __future__ import annotations

import math
import warnings

import numpy as np
from scipy.linalg import cython_blas, cython_lapack

from . import _core

__all__ = ["as_points", "as_covariances", "GeometryError", "OptionError", "PointError", "LM_STATUS_MESSAGES"]

class GeometryError(ValueError):
    """The point configuration does not determine the transformation (coincident, collinear)."""


class OptionError(ValueError):
    """Bad input that an option of the call would accept (a SINEX file without a matrix, unmatched
    stations, a matrix a little off a rotation).

    ``message`` has the text ``{how}`` where the remedy goes; ``str()`` fills it with the Python keyword
    ("pass allow_no_matrix=True"), and the command line with its own flag (``naming``), so that a
    message names the interface that was used and no text is rewritten by pattern."""

    def __init__(self, message, option, value=True):
        self.template, self.option, self.value = message, option, value
        super().__init__(message.replace("{how}", f"pass {option}={value!r}"))

    def naming(self, flag):
        """The message with the command line's `flag` as the remedy."""
        return self.template.replace("{how}", f"give {flag}")


class GeometryWarning(UserWarning):
    """The configuration determines the transformation only poorly (nearly collinear points,
    handedness mismatch); the result is still returned, with the warning in `fit.warnings`."""


# The message of each way an LM run ends (the core's LmStatus), for every fit that reports one.
LM_STATUS_MESSAGES = {
    _core.LmStatus.CONVERGED: "converged",
    _core.LmStatus.MAX_ITER: "maximum number of iterations ({max_iter}) reached before convergence",
    _core.LmStatus.STALLED: "stalled: J cannot be decreased further, but the gradient is not negligible",
    _core.LmStatus.SINGULAR_WEIGHT: "s²·R·V0[r]·Rᵀ + V0[r'] became singular for {nbad} point(s) during the iteration",
    _core.LmStatus.NONFINITE: "J is not finite at the initial estimate",
    _core.LmStatus.SINGULAR_HESSIAN: "the Gauss-Newton Hessian is singular: the parameters are not determined by the data",
}

# Whitened perpendicular/along-line spread below this: warn of near-collinearity (frame.hpp).
NEAR_COLLINEAR_RATIO = _core.NEAR_COLLINEAR_RATIO


class PointError(ValueError):
    """Bad input at one point: ``argument`` ("src", "dst", "src_cov", "dst_cov", ...), ``index``
    (0-based) and ``located``, the message without its 0-based index, for a caller that knows
    where the point came from — the command line prefixes the file and line — so that nobody
    reads the place back out of the text."""

    def __init__(self, message, argument, index, located=None):
        super().__init__(message)
        self.argument, self.index = argument, int(index)
        self.located = message if located is None else located


def point_error(name, i, problem):
    """PointError "{name}[{i}] {problem}" (located: "{name} {problem}")."""
    return PointError(f"{name}[{i}] {problem}", name, i, f"{name} {problem}")


def nonfinite_error(name, i):
    """PointError "{name} contains NaN or Inf (first at point {i})"."""
    return PointError(f"{name} contains NaN or Inf (first at point {i})", name, i, f"{name} contains NaN or Inf")


def range_error(name, magnitude, i):
    """PointError of a coordinate beyond RANGE_MAX at point i (the message names no index)."""
    return PointError(range_message(name, magnitude), name, i)


def _as_float_array(x, name):
    if x is None:
        raise ValueError(f"{name} is required, got None")
    try:
        a = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise ValueError(f"{name} cannot be converted to a numeric array: {exc}") from None
    if a.dtype == object:
        try:
            a = a.astype(np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be numeric (got non-numeric or ragged entries)") from None
    if np.iscomplexobj(a):
        raise ValueError(f"{name} must be real, got a complex array")
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name} must be numeric, got dtype {a.dtype}")
    return np.ascontiguousarray(a, dtype=np.float64)


def points_shape_message(name, shape, batch=False, in_file=False):
    """"{name} must have shape (N, 3), got ..." — with the transpose that fixes a (3, N) array
    (column-major points, as MATLAB and Eigen hold them); (B, N, 3) for a batch; `in_file`: the
    array of a file, which the user cannot transpose in the call."""
    shape = tuple(shape)
    if in_file:
        hint = " (the points as columns: save the transpose)" if len(shape) == 2 and shape[0] == 3 != shape[1] else ""
        return f"{name} must have shape (N, 3), got {shape}{hint}"
    if batch:
        hint = f"; did you mean {name}.transpose(0, 2, 1)?" if len(shape) == 3 and shape[1] == 3 != shape[2] else ""
        return f"{name} must have shape (B, N, 3), got {shape}{hint}"
    hint = f"; did you mean {name}.T?" if len(shape) == 2 and shape[0] == 3 != shape[1] else ""
    return f"{name} must have shape (N, 3), got {shape}{hint}"


def as_points(x, name, min_points=3) -> np.ndarray:
    """(N, 3) C-contiguous float64 array of finite values, N >= min_points."""
    a = _as_float_array(x, name)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(points_shape_message(name, a.shape))
    if a.shape[0] < min_points:
        raise ValueError(f"{name} has {a.shape[0]} points; at least {min_points} are needed")
    bad = ~np.isfinite(a)
    if bad.any():
        raise nonfinite_error(name, int(np.argwhere(bad)[0, 0]))
    big = max(float(a.max()), -float(a.min()))
    if big > RANGE_MAX:
        raise range_error(name, big, int(np.argmax(np.abs(a).max(axis=1) > RANGE_MAX)))
    return a


# the core's defect kinds (one source: sim3fit._core.DefectKind)
NONFINITE, ASYMMETRIC, NOT_PSD, OUT_OF_RANGE = (int(_core.DefectKind.NONFINITE), int(_core.DefectKind.ASYMMETRIC),
                                                int(_core.DefectKind.NOT_PSD), int(_core.DefectKind.RANGE))
# Magnitudes whose squares and inverses stay normal float64 numbers (coordinates up to RANGE_MAX,
# covariance matrices either zero or with largest entry in [RANGE_MIN, RANGE_MAX]).
RANGE_MIN = _core.RANGE_MIN
RANGE_MAX = _core.RANGE_MAX
DEFECT_MESSAGES = {NONFINITE: "contains NaN or Inf", ASYMMETRIC: "is not symmetric",
                   NOT_PSD: "is not positive semi-definite",
                   OUT_OF_RANGE: (f"has entries outside [{RANGE_MIN:g}, {RANGE_MAX:g}] in size, where float64 "
                                  "products and inverses over- or underflow; rescale the covariances "
                                  "(only their relative size matters for the estimate)")}


def coincident_message(name, centred=True):
    where = "coincide" if centred else "are all at the origin"
    return f"{name}: all points {where}; the transformation is undetermined"


def collinear_message(name, ratio, centred=True):
    line = "a line" if centred else "a line through the origin"
    return (f"{name}: the points lie on {line} (spread across it / along it = {ratio:.2e}); the "
            "rotation about that line is undetermined")


def not_psd_problem(C):
    ev = np.linalg.eigvalsh(0.5 * (C + C.T))
    return f"is not positive semi-definite (eigenvalues {np.array2string(ev, precision=4)})"


def not_psd_message(name, i, C):
    return f"{name}[{i}] {not_psd_problem(C)}"


def range_message(name, magnitude):
    return (f"{name} has coordinates of magnitude {magnitude:.3g} > {RANGE_MAX:g}, beyond what float64 "
            "can square safely; rescale the data (the estimate is equivariant under scaling)")


def covariance_defects(a):
    """Per matrix of a (M, 3, 3): 0 if symmetric PSD (to a relative tolerance) and of a usable
    size, else NONFINITE, OUT_OF_RANGE, ASYMMETRIC or NOT_PSD — the core's check (checks.hpp),
    the one every fit runs, so that a matrix refused here is refused there and only there."""
    a = np.ascontiguousarray(a, dtype=np.float64)
    return _core.covariance_defects(a.reshape(-1, 3, 3))


COVARIANCE_FORMS = ("a scalar variance", "(N,) variances", "(N, 3) per-axis variances", "(3, 3)",
                    "(N, 3, 3)")


def _missing_message(name, other):
    return (f"{name} is None but {other} is given: a missing covariance next to given ones is "
            f"ambiguous (the identity, in the other set's units², or exact points?); pass {name}=0 "
            "if these points are exact, or their covariances (" + ", ".join(COVARIANCE_FORMS) + ")")


def covariance_array(c, name, n, other=None, other_given=False):
    """The covariances of n points as the core reads them, (n, 3, 3) or one shared (1, 3, 3),
    from the forms users have (no defect checks here):

    * None: the identity for every point (equal isotropic noise of unknown size) — only when the
      other set's covariance is None too (``other_given`` False), else an error;
    * a scalar σ²: σ²·I for every point (0: exact points);
    * (n,): σ_α²·I per point; (n, 3): diag(σ_x², σ_y², σ_z²) per point;
    * (3, 3): one matrix for every point — also when n = 3 (a (3, 3) array is never read as
      three per-axis rows); (n, 3, 3): one per point.
    A (3, n) array gets a hint to transpose it."""
    return per_point_form(c, name, n, other, other_given)[1]


def per_point_form(c, name, n, other=None, other_given=False):
    """(form, array) of :func:`covariance_array`: the form is "identity" (None), "scalar",
    "variances" (n,), "axes" (n, 3), "shared" (3, 3) or (1, 3, 3), or "per_point" (n, 3, 3)."""
    if c is None:
        if other_given:
            raise ValueError(_missing_message(name, other))
        return "identity", np.eye(3).reshape(1, 3, 3)
    a = c if type(c) is np.ndarray and c.dtype == np.float64 else _as_float_array(c, name)
    if a.ndim == 3:
        if a.shape[1:] == (3, 3) and a.shape[0] in (1, n):
            # any layout: C order is made where it is read (the binding, np.ascontiguousarray)
            return ("per_point" if a.shape[0] == n else "shared"), a
    elif a.shape == (3, 3):
        return "shared", np.ascontiguousarray(a).reshape(1, 3, 3)
    elif a.ndim == 0 or a.shape == (1,):
        v = float(a.reshape(()))
        if not (v >= 0.0) or not np.isfinite(v):
            raise ValueError(f"{name} as a scalar is a variance and must be finite and >= 0, got {v!r}")
        return "scalar", (v * np.eye(3)).reshape(1, 3, 3)
    elif a.shape == (n,):
        out = np.zeros((n, 3, 3))
        for k in range(3):
            out[:, k, k] = a
        return "variances", out
    elif a.shape == (n, 3):
        out = np.zeros((n, 3, 3))
        for k in range(3):
            out[:, k, k] = a[:, k]
        return "axes", out
    hint = ""
    if a.shape == (3, n) or a.shape == (3, 3, n):
        hint = f"; did you mean {name}.T?" if a.ndim == 2 else f"; did you mean {name}.transpose(2, 0, 1)?"
    raise ValueError(f"{name} must be " + ", ".join(COVARIANCE_FORMS[:-1]) + f" or ({n}, 3, 3) for "
                     f"{n} points, got shape {a.shape}" + hint)


def as_covariances(c, name, n, other=None, other_given=False) -> np.ndarray:
    """(n, 3, 3) or shared (1, 3, 3) C-contiguous float64 symmetric PSD matrices from any form of
    :func:`covariance_array`, checked (NaN, range, symmetry, PSD) with the offending index."""
    return checked_covariances(covariance_array(c, name, n, other, other_given), name)


def checked_covariances(a, name) -> np.ndarray:
    """a (M, 3, 3) as a C-contiguous array, checked (NaN, range, symmetry, PSD); the error names
    `name` and the offending index."""
    a = np.ascontiguousarray(a)
    codes = covariance_defects(a)
    if codes.any():
        i = int(np.argmax(codes > 0))
        if codes[i] == NONFINITE:
            raise nonfinite_error(name, i)
        if codes[i] == OUT_OF_RANGE:
            raise point_error(name, i, DEFECT_MESSAGES[OUT_OF_RANGE])
        if codes[i] == ASYMMETRIC:
            asym = np.abs(a[i] - a[i].T).max()
            raise point_error(name, i, f"is not symmetric (|C - Cᵀ| = {asym:.3g})")
        raise point_error(name, i, not_psd_problem(a[i]))
    return a


# --- one (3N, 3N) covariance over all points (correlated points: the fit of _correlated.py) ------

# scipy's LAPACK and BLAS for the core's dense (3N, 3N) paths (dense.hpp), as the function
# pointers Cython modules import: the core links no BLAS of its own
BLAS_LAPACK = (cython_lapack.__pyx_capi__["dpotrf"], cython_lapack.__pyx_capi__["dpotrs"],
               cython_blas.__pyx_capi__["dgemm"])


def is_dense_covariance(c) -> bool:
    """True when c looks like one full (3N, 3N) matrix over all points (square, 2-D, side a
    multiple of 3 and at least 9): the form fit_similarity hands to this module. Anything else
    (None, scalars, (N,), (N, 3), (3, 3), (N, 3, 3), unconvertible input) is left to the
    per-point checks. Called by sim3fit._covariances.classify only: every other module asks the
    classified value (Covariance.is_dense)."""
    if c is None:
        return False
    if type(c) is np.ndarray:
        shape = c.shape
        return len(shape) == 2 and shape[0] == shape[1] and shape[0] % 3 == 0 and shape[0] >= 9
    shape = getattr(c, "shape", None)
    if shape is None:
        try:
            shape = np.shape(c)
        except Exception:  # ragged lists: the per-point path reports them
            return False
    return len(shape) == 2 and shape[0] == shape[1] and shape[0] % 3 == 0 and shape[0] >= 9


def _point(i):
    return f"point {i // 3}, {'xyz'[i % 3]}"


def dense_covariance(c, name, n):
    """c as a checked (3n, 3n) float64 array, made exactly symmetric (½(C + Cᵀ)): finite, of a usable
    size, symmetric and positive semi-definite to the per-point tolerances (relative to its largest
    entry: asymmetry ≤ 1e-9, smallest eigenvalue ≥ −1e-10, tested by one Cholesky factorisation of
    C/max|C| + 1e-10·I). The check is the core's (dense.hpp: dense_defect).

    Returns (the symmetric array, its Cholesky factor equilibrated by its diagonal or None):
    where the matrix is positive definite the check's factorisation is that factor, which the dense
    fit reuses when the other set is exact."""
    a = np.ascontiguousarray(_as_float_array(c, name))
    if a.shape != (3 * n, 3 * n):
        raise ValueError(f"{name} must be a scalar variance, (N,) variances, (N, 3) per-axis variances, (3, 3), "
                         f"({n}, 3, 3) or, correlated, ({3 * n}, {3 * n}) for {n} points, got shape {a.shape}")
    found = _core.dense_defect(a, *BLAS_LAPACK)
    defect, i, j = found["defect"], found["row"], found["col"]
    if defect == _core.DefectKind.NONFINITE:
        raise ValueError(f"{name} contains NaN or Inf (first at row {i}, column {j}: {_point(int(i))})")
    if defect == _core.DefectKind.RANGE:
        raise ValueError(f"{name} has entries outside [{RANGE_MIN:g}, {RANGE_MAX:g}] in size, where float64 "
                         "products and inverses over- or underflow; rescale the covariances (only their relative "
                         "size matters for the estimate)")
    if defect == _core.DefectKind.ASYMMETRIC:
        raise ValueError(f"{name} is not symmetric (|C - Cᵀ| = {found['asymmetry']:.3g} of its largest entry at "
                         f"row {i}, column {j}: {_point(int(i))} with {_point(int(j))})")
    if defect == _core.DefectKind.NOT_PSD:
        k = int(found["order"])  # the leading minor of order k is the first that is not positive
        lead = a[:k, :k]
        ev = float(np.linalg.eigvalsh(0.5 * (lead + lead.T))[0] / np.abs(a).max()) if k <= 1500 else None
        detail = f" (smallest eigenvalue {ev:.3g} of its largest entry)" if ev is not None else ""
        raise ValueError(f"{name} is not positive semi-definite: its leading {k}×{k} block, through "
                         f"{_point(k - 1)}, has a negative eigenvalue beyond rounding{detail}")
    return found["symmetric"], found["factor"]


# --- the options every fit shares ----------------------------------------------------------------

MAX_COUNT = 2**31 - 1  # what the core's int counts hold
_MAX_THREADS = 4096


def thread_count(threads):
    """The thread count of one call: `threads` if given, else the process default."""
    if threads is None:
        return _core.get_num_threads()
    if not (isinstance(threads, (int, np.integer)) and not isinstance(threads, bool) and threads >= 1):
        raise ValueError(f"threads must be a positive integer or None, got {threads!r}")
    return int(min(threads, _MAX_THREADS))


def check_max_iter(max_iter):
    if type(max_iter) is int and 1 <= max_iter <= MAX_COUNT:  # the common case, at once
        return max_iter
    if not (isinstance(max_iter, (int, np.integer)) and not isinstance(max_iter, bool) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive integer, got {max_iter!r}")
    return int(min(max_iter, MAX_COUNT))


def check_gtol(gtol):
    if type(gtol) is float and 0.0 <= gtol < math.inf:  # the common case, at once
        return
    if not (isinstance(gtol, (int, float, np.integer, np.floating)) and not isinstance(gtol, bool)
            and math.isfinite(gtol) and gtol >= 0):
        raise ValueError(f"gtol must be a finite number >= 0, got {gtol!r}")


#: The parameter sets of ``parameters=``: 7, 6 (s = 1) or 3 (R = I, s = 1) free parameters.
PARAMETER_SETS = ("similarity", "rigid", "translation")


def deprecated(old, new, stacklevel=3):
    """Warn that the spelling `old` is deprecated in favour of `new` (docs/conventions.md,
    "Vocabulary"). stacklevel 3: the caller of the public function that calls this."""
    warnings.warn(f"{old} is deprecated: use {new} (docs/conventions.md, 'Vocabulary')", DeprecationWarning,
                  stacklevel=stacklevel)


def parameter_set(parameters, fix_scale=None, allowed=PARAMETER_SETS, where="fit_similarity", stacklevel=4):
    """The parameter set of ``parameters=`` (default "similarity") and of the deprecated
    ``fix_scale`` (a warning; both given must agree). `allowed`: the sets `where` fits."""
    if fix_scale is not None:
        deprecated(f"{where}(fix_scale=...)", "parameters='rigid' (or 'similarity')", stacklevel)
        fix_scale = bool(fix_scale)
    if parameters is None:
        return "rigid" if fix_scale else "similarity"
    if not isinstance(parameters, str) or parameters not in PARAMETER_SETS:
        raise ValueError(f"parameters must be one of {PARAMETER_SETS}, got {parameters!r}")
    if parameters not in allowed:
        raise ValueError(f"{where} estimates parameters {' or '.join(map(repr, allowed))}; parameters={parameters!r} "
                         "is fitted by sim3fit.fit_similarity")
    if fix_scale is not None and fix_scale != (parameters != "similarity"):
        raise ValueError(f"fix_scale={fix_scale} and parameters={parameters!r} disagree (fix_scale=True is "
                         "parameters='rigid'); give parameters only")
    return parameters
