"""
The numerics: model, constraints, smoother, projector, Kalman filters, pipeline, parameters,
per-stream statistics. NumPy, SciPy and numba only: no ROS import (a test checks it).
"""
