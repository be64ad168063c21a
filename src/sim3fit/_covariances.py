"""A covariance argument, classified once: its form and the array every path reads.

``classify_pair(src_cov, dst_cov, n)`` decides what each argument is — None (the identity), a
scalar, (N,), (N, 3), (3, 3), (N, 3, 3) or one (3N, 3N) matrix over all points — and returns a
:class:`Covariance` for each; the fits hand those on instead of the raw arguments, and a function
given one that is already classified takes it as it is. The messages are ``_validate``'s.
"""

from __future__ import annotations

from operator import itemgetter

import numpy as np

from ._validate import checked_covariances, dense_covariance, is_dense_covariance, per_point_form

__all__ = ["Covariance", "FORMS", "classify", "classify_pair", "is_given"]

#: The forms, in the order of the docstring of fit_similarity.
FORMS = ("identity", "scalar", "variances", "axes", "shared", "per_point", "dense")

_F64 = np.dtype(np.float64)
_ND = np.ndarray


class Covariance(tuple):
    """One classified covariance argument of ``n`` points: ``name`` ("src_cov"), ``form`` (one of
    FORMS) and ``array``: the core's per-point form, (1, 3, 3) or (N, 3, 3), for every form but
    "dense", whose array is the (3N, 3N) matrix (the argument as given until checked).
    ``checked``: the array has passed the defect checks (NaN, range, symmetry, PSD; a checked
    dense one is made exactly symmetric) — unchecked ones are left to the core, which checks what
    it reads. ``factor``: of a checked dense one that is positive definite, the check's Cholesky
    factor (dense_covariance), which the dense fit reuses; else None.

    A tuple underneath, so that making one costs what a small fit can afford (~0.2 µs); it is
    compared by identity, like the arrays it holds would not be."""

    __slots__ = ()
    name = property(itemgetter(0))
    form = property(itemgetter(1))
    array = property(itemgetter(2))
    checked = property(itemgetter(3))
    n = property(itemgetter(4))
    factor = property(itemgetter(5))
    __eq__ = object.__eq__
    __ne__ = object.__ne__
    __hash__ = object.__hash__

    @property
    def is_dense(self):
        return self[1] == "dense"

    @property
    def given(self):
        """False for None (the identity of unknown size), which a missing covariance means."""
        return self[1] != "identity"

    @property
    def is_zero(self):
        """Exact points: every entry 0."""
        return not self[2].any()

    def blocks(self):
        """The (n, 3, 3) C-contiguous per-point matrices: the diagonal blocks of a dense one."""
        a, n = self[2], self[4]
        if self[1] == "dense":
            idx = np.arange(n)
            return np.ascontiguousarray(a.reshape(n, 3, n, 3)[idx, :, idx, :])
        return np.ascontiguousarray(np.broadcast_to(a, (n, 3, 3)))

    def marginal(self):
        """The per-point value of a dense one's diagonal blocks (unchecked as such); else itself."""
        return _make(self[0], "per_point", self.blocks(), False, self[4]) if self[1] == "dense" else self

    def check(self):
        """This covariance with its array checked (itself when it is): the errors of
        as_covariances (per point, with the index) and of dense_covariance."""
        if self[3]:
            return self
        if self[1] == "dense":
            symmetric, factor = dense_covariance(self[2], self[0], self[4])
            return _make(self[0], "dense", symmetric, True, self[4], factor)
        return _make(self[0], self[1], checked_covariances(self[2], self[0]), True, self[4])

    def __repr__(self):
        return f"Covariance({self[0]!r}, {self[1]!r}, shape={np.shape(self[2])}, checked={self[3]}, n={self[4]})"


_tuple_new = tuple.__new__


def _make(name, form, array, checked, n, factor=None):
    return _tuple_new(Covariance, (name, form, array, checked, n, factor))


def per_point(name, a, checked=False):
    """The value of an (n, 3, 3) float64 array a path made itself (no classification needed)."""
    return _make(name, "per_point", a, checked, a.shape[0])


def is_given(c):
    """Whether a raw or classified argument gives a covariance (None and the identity do not)."""
    return c is not None and not (type(c) is Covariance and c[1] == "identity")


def classify(c, name, n, other=None, other_given=False, dense=True, check=False):
    """The Covariance of argument `name` for n points (a Covariance is returned as it is, checked
    if `check`). `other`, `other_given`: the other set's name and whether it is given (a missing
    covariance next to a given one is refused). `dense`: whether a (3N, 3N) matrix is a form here
    (else its shape gets the per-point forms' message). `check`: run the defect checks now, as the
    paths that compute in Python need (the core checks what it reads)."""
    if type(c) is Covariance:
        if c[4] != n:  # a value of another problem: a mistake of the caller, not of the data
            raise ValueError(f"{name} was classified for {c[4]} points, not {n}")
        return c.check() if check else c
    if type(c) is _ND and c.dtype == _F64 and c.shape == (n, 3, 3):
        value = _make(name, "per_point", c, False, n)  # the common case, at once
    elif dense and is_dense_covariance(c):
        value = _make(name, "dense", c, False, n)
    else:
        form, a = per_point_form(c, name, n, other, other_given)
        value = _make(name, form, a, False, n)
    return value.check() if check else value


def classify_pair(src_cov, dst_cov, n, names=("src_cov", "dst_cov"), dense=True, check=False):
    """(Covariance of src_cov, of dst_cov) for n points, in this order (so the first argument's
    error is the one raised); each refuses to be missing next to the other (see classify)."""
    if (type(src_cov) is _ND and type(dst_cov) is _ND and not check and src_cov.dtype == _F64
            and dst_cov.dtype == _F64 and src_cov.shape == (n, 3, 3) and dst_cov.shape == (n, 3, 3)):
        # the common case, (N, 3, 3) float64 both, in a few tests (a small fit costs ~15 µs)
        return (_tuple_new(Covariance, (names[0], "per_point", src_cov, False, n, None)),
                _tuple_new(Covariance, (names[1], "per_point", dst_cov, False, n, None)))
    a, b = names
    return (classify(src_cov, a, n, b, is_given(dst_cov), dense, check),
            classify(dst_cov, b, n, a, is_given(src_cov), dense, check))
