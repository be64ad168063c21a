"""Deprecated: sim3fit.helmert is now sim3fit.geodesy.helmert (its names are the same there)."""

import warnings as _warnings

from ..geodesy.helmert import *  # noqa: F401,F403
from ..geodesy.helmert import __all__  # noqa: F401

# a package rather than helmert.py: the old file's path is then free, and git follows its history
# (and merges edits made to it) to geodesy/helmert.py
_warnings.warn("sim3fit.helmert is now sim3fit.geodesy.helmert; import it from there",
               DeprecationWarning, stacklevel=2)
