"""Deprecated: sim3fit.helmert is now sim3fit.geodesy.helmert (its names are the same there)."""

import warnings as _warnings

from ..geodesy import helmert as _new

# a package rather than helmert.py: the old file's path is then free, and git follows its history
# (and merges edits made to it) to geodesy/helmert.py
__all__ = list(_new.__all__)
globals().update({name: getattr(_new, name) for name in __all__})

_warnings.warn("sim3fit.helmert is now sim3fit.geodesy.helmert; import it from there", DeprecationWarning, stacklevel=2)
