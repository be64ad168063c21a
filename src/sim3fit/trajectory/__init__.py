"""Trajectories: TUM, KITTI and EuRoC files, timestamp association, alignment (similarity or rigid,
optionally about a rotation axis: rpg/evo's sim3, se3, posyaw; least squares or maximum likelihood
with per-pose covariances), the absolute trajectory error, the relative pose error and the KITTI
odometry metric.

Model: ref ≈ s·R·est + t (the estimate is moved onto the reference, as evo does); positions in the
files' unit (metres), timestamps in seconds, rotation errors in degrees. See docs/trajectory.md.

    from sim3fit.trajectory import read_tum, evaluate
    ev = evaluate(read_tum("groundtruth.txt"), read_tum("estimate.txt"), parameters="similarity")
    print(ev.ate.translation_stats.rmse, ev.alignment.s, ev.alignment.std_errors)
"""

from ._align import ESTIMATORS, KINDS, align, align_robust, kind_name, kind_parameters, posyaw_closed_form, umeyama
from ._associate import ASSOCIATIONS, Association, associate
from ._kitti import KITTI_LENGTHS, KITTI_STEP, KittiError, kitti_error
from ._ate import ATE, ErrorStatistics, TrajectoryEvaluation, ate, evaluate
from ._plot import plot
from ._readers import COV_COLUMNS, FORMATS, ORIENTATION_COV_COLUMNS, read_euroc, read_kitti, read_trajectory, read_tum
from ._rpe import DELTA_UNITS, RPE, rpe
from ._time_offset import TimeOffset, estimate_time_offset
from ._trajectory import Trajectory, TrajectoryWarning

__all__ = ["align_robust", "Trajectory", "TrajectoryWarning", "read_tum", "read_kitti", "read_euroc", "read_trajectory", "FORMATS", "COV_COLUMNS", "ORIENTATION_COV_COLUMNS",
           "Association", "associate", "ASSOCIATIONS", "align", "umeyama", "posyaw_closed_form", "KINDS", "kind_parameters",
           "kind_name", "ESTIMATORS", "ATE",
           "ErrorStatistics", "ate", "TrajectoryEvaluation", "evaluate", "plot", "RPE", "rpe", "DELTA_UNITS",
           "KittiError", "kitti_error", "KITTI_LENGTHS", "KITTI_STEP", "TimeOffset", "estimate_time_offset"]
