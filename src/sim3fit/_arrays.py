"""Arrays as the package hands them on: read-only copies for the immutable results, and arrays as
the compiled core reads them (base layer: used by every layer above)."""

from __future__ import annotations

import numpy as np


def read_only(a, dtype=float):
    """A read-only copy of a (as dtype; None keeps a's): the arrays of the immutable results."""
    a = np.array(a, dtype=dtype)
    a.setflags(write=False)
    return a


def core_array(a):
    """a as the core reads it: C-contiguous and aligned float64 (copied only if it is not)."""
    f = a.flags
    return a if f.c_contiguous and f.aligned else np.array(a, order="C")
