"""Geodesy: coordinates on the ellipsoid, Helmert transformations and SINEX solutions.

* :mod:`sim3fit.geodesy.enu`: geodetic ↔ ECEF coordinates, local east/north/up frames, station
  residuals in them (its names are also this package's: ``sim3fit.geodesy.enu_residuals``, ...);
* :mod:`sim3fit.geodesy.helmert`: seven-parameter Helmert (and Molodensky–Badekas) parameters in
  PROJ's conventions, from and to a similarity, with their uncertainties;
* :mod:`sim3fit.geodesy.sinex`: SINEX solutions, station positions (and velocities) with their
  full covariance;
* :mod:`sim3fit.geodesy.ssc`: IERS/ITRF SSC files, the form in which the ITRF is published
  (positions, velocities, sigmas, DOMES numbers, solutions with validity intervals);
* :mod:`sim3fit.geodesy.epochs`: decimal years, positions and velocities moved in time
  (``StationStates``), the pairing of two solutions' stations;
* :mod:`sim3fit.geodesy.rates`: the 14-parameter Helmert transformation with rates and its
  maximum-likelihood estimate from two solutions (``fit_helmert_rates``).

Importing the package imports them all: ``helmert`` provides ``Similarity.to_helmert`` and
``SimilarityFit.helmert`` (sim3fit/_provided.py).
"""

from . import enu, epochs, helmert, rates, sinex, ssc
from .enu import ELLIPSOIDS, StationResiduals, ecef_to_geodetic, enu_residuals, enu_rotation, geodetic_to_ecef

__all__ = ["ELLIPSOIDS", "geodetic_to_ecef", "ecef_to_geodetic", "enu_rotation", "enu_residuals",
           "StationResiduals", "enu", "helmert", "sinex", "ssc", "epochs", "rates"]
