"""
The estimators a `kc_ros.core.pipeline.Pipeline` holds, one per configuration:

* `NewmarkPath`: the causal Newmark smoother, then the projection (kcp, kc, raw with
  ``smoother.lag_frames`` 0; the seed paper);
* `KalmanPath`: a constant-acceleration Kalman smoother per coordinate, then the
  projection (kcp, kc, raw with a lag, or zero-lag);
* `EkfPath`: the EKF on the model's independent coordinates (``method: ekf``; causal,
  fixed-lag or zero-lag).

Each owns its state and has the interface of `Estimator` (``advance``, ``flush``,
``reset``, ``report``); what they share, the stream's last output and the projection of a
frame with its outlier reweighting, are the helper objects `Track` and `FrameProjection`
the pipeline gives them.
"""

from kc_ros.core.estimators.base import Estimator, Track
from kc_ros.core.estimators.ekf_path import EkfPath
from kc_ros.core.estimators.kalman_path import KalmanPath
from kc_ros.core.estimators.newmark_path import NewmarkPath
from kc_ros.core.estimators.projection import FrameProjection, outlier_factors

__all__ = ['EkfPath', 'Estimator', 'FrameProjection', 'KalmanPath', 'NewmarkPath',
           'outlier_factors', 'Track']
