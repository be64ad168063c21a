"""sim3fit: maximum-likelihood 3-D similarity from points with inhomogeneous, anisotropic noise.

Estimates dst ≈ s·R·src + t (R a proper rotation, s > 0) from corresponding points whose every
point carries its own covariance in both sets, by minimising the Mahalanobis cost of Hara,
Niitsuma & Kanatani (2011), eq. (9).

Conventions, used everywhere in the package:
  * dst ≈ s·R·src + t; covariances are the paper's normalised V0 (true = ε²·V0, ε unknown);
  * rotation perturbations are on the left, R <- exp([ω]×)R (eq. 32), ω in radians;
  * parameter / covariance order (ω, t, s) as in eq. (30), in radians, the user's units and 1.
"""

from .batch import DaskArrayWarning, SimilarityFitBatch, fit_similarity_batch
from .fit import (METHODS, THREADS_MIN_POINTS, fit_rotation, fit_similarity, get_num_threads, kcr_bound,
                  set_num_threads)
from .results import PARAMETER_NAMES, RotationFit, SimilarityFit
from .robust import RobustFit, fit_similarity_robust
from .diagnostics import PointDiagnostics, data_snooping
from .transform import Similarity, rotation_angle, rotation_from_rotvec
from ._validate import GeometryError, GeometryWarning
from .geodesy.helmert import HelmertEstimate, HelmertParameters, parse_proj_helmert
from .geodesy import enu_residuals
from . import geodesy, problems
from .geodesy import helmert, sinex  # their old homes, sim3fit.helmert and sim3fit.sinex, are deprecated

__version__ = "0.1.0"

__all__ = [
    "fit_similarity",
    "fit_rotation",
    "fit_similarity_batch",
    "fit_similarity_robust",
    "RobustFit",
    "data_snooping",
    "PointDiagnostics",
    "SimilarityFitBatch",
    "kcr_bound",
    "Similarity",
    "SimilarityFit",
    "RotationFit",
    "GeometryError",
    "GeometryWarning",
    "DaskArrayWarning",
    "METHODS",
    "PARAMETER_NAMES",
    "rotation_angle",
    "rotation_from_rotvec",
    "problems",
    "HelmertParameters",
    "HelmertEstimate",
    "parse_proj_helmert",
    "enu_residuals",
    "helmert",
    "geodesy",
    "sinex",
    "set_num_threads",
    "get_num_threads",
    "THREADS_MIN_POINTS",
]
