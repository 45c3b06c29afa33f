"""
kc_ros: kinematically consistent motion-capture kinematics.

Causal Newmark smoothing-differentiation of marker trajectories followed by
projection of positions, velocities and accelerations onto a multibody
model's constraint manifolds, after the seed paper "An integrated
differentiation-projection approach for the kinematic data consistency of
biomechanical systems". The numerics here import no ROS package.
"""

import os

# The matrices of a frame are small: a multi-threaded BLAS only adds overhead, and on a
# shared machine its threads stall (measured: 80 ms instead of 2.6 ms for one least-squares
# solve of the 40-marker model). And a threaded BLAS sums in another order: the EKF on the
# c3d walk restarted 3 times with one thread and 2 with two, its outputs micrometres apart.
# The environment variables act only if numpy is not imported yet; threadpoolctl, below,
# sets the BLAS libraries that numpy and scipy (numba's LAPACK) loaded to one thread
# whatever came first.
for _var in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

from kc_ros.core.errors import BagError, FrameError, KcError, ModelError, ParamError  # noqa: E402
from kc_ros.core.model import calibrate, load_model, Model  # noqa: E402
from kc_ros.core.params import config_path, load_params, Params  # noqa: E402
from kc_ros.core.pipeline import Estimate, Pipeline, Trajectory  # noqa: E402


def _one_blas_thread():
    import scipy.linalg  # noqa: F401 (its BLAS loaded, so that the limit reaches it)
    import threadpoolctl
    threadpoolctl.threadpool_limits(limits=1, user_api='blas')


_one_blas_thread()

__all__ = ['BagError', 'calibrate', 'config_path', 'Estimate', 'FrameError', 'KcError',
           'load_model', 'load_params', 'Model', 'ModelError', 'Params', 'ParamError',
           'Pipeline', 'Trajectory']
