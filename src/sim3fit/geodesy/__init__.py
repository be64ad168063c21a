"""Geodesy: coordinates on the ellipsoid, Helmert transformations and SINEX solutions.

* :mod:`sim3fit.geodesy.enu`: geodetic ↔ ECEF coordinates, local east/north/up frames, station
  residuals in them (its names are also this package's: ``sim3fit.geodesy.enu_residuals``, ...);
* :mod:`sim3fit.geodesy.helmert`: seven-parameter Helmert (and Molodensky–Badekas) parameters in
  PROJ's conventions, from and to a similarity, with their uncertainties;
* :mod:`sim3fit.geodesy.sinex`: SINEX solutions, station positions with their full covariance.

Importing the package imports all three: ``helmert`` provides ``Similarity.to_helmert`` and
``SimilarityFit.helmert`` (sim3fit/_provided.py).
"""

from . import enu, helmert, sinex
from .enu import ELLIPSOIDS, StationResiduals, ecef_to_geodetic, enu_residuals, enu_rotation, geodetic_to_ecef

__all__ = ["ELLIPSOIDS", "geodetic_to_ecef", "ecef_to_geodetic", "enu_rotation", "enu_residuals",
           "StationResiduals", "enu", "helmert", "sinex"]
