"""Deprecated: sim3fit.sinex is now sim3fit.geodesy.sinex (its names are the same there)."""

import warnings as _warnings

from ..geodesy import sinex as _new

# a package rather than sinex.py: the old file's path is then free, and git follows its history
# (and merges edits made to it) to geodesy/sinex.py
__all__ = list(_new.__all__)
globals().update({name: getattr(_new, name) for name in __all__})

_warnings.warn("sim3fit.sinex is now sim3fit.geodesy.sinex; import it from there", DeprecationWarning, stacklevel=2)
