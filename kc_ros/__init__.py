"""
kc_ros: kinematically consistent motion-capture kinematics.

Causal Newmark smoothing-differentiation of marker trajectories followed by
projection of positions, velocities and accelerations onto a multibody
model's constraint manifolds, after the seed paper "An integrated
differentiation-projection approach for the kinematic data consistency of
biomechanical systems". The numerics here import no ROS package.
"""

from kc_ros.errors import BagError, FrameError, KcError, ModelError, ParamError
from kc_ros.model import calibrate, load_model, Model
from kc_ros.params import config_path, load_params, Params
from kc_ros.pipeline import Estimate, Pipeline, Trajectory

__all__ = ['BagError', 'calibrate', 'config_path', 'Estimate', 'FrameError', 'KcError',
           'load_model', 'load_params', 'Model', 'ModelError', 'Params', 'ParamError',
           'Pipeline', 'Trajectory']
