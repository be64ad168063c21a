"""Deprecated: sim3fit.sinex is now sim3fit.geodesy.sinex (its names are the same there)."""

import warnings as _warnings

from ..geodesy.sinex import *  # noqa: F401,F403
from ..geodesy.sinex import __all__  # noqa: F401

# a package rather than sinex.py: the old file's path is then free, and git follows its history
# (and merges edits made to it) to geodesy/sinex.py
_warnings.warn("sim3fit.sinex is now sim3fit.geodesy.sinex; import it from there",
               DeprecationWarning, stacklevel=2)
