# Parameters for the cluster model of the OpenSim walking5 trial (opensim_walking5.c3d, 250 Hz)
# (kc_node --ros-args --params-file config/walking5_node.yaml, or kc_bag process --params).
/**:
  ros__parameters:
    model: walking5_clusters_calibrated.yaml   # functional joint centres from the walk itself
    method: kcp
    smoother:
      # 6 Hz (Winter's usual cut-off for walking) at 250 Hz: the paper's (3.5, 40) would be a
      # 1.0 Hz filter at this rate. gamma and beta are re-derived for each frame interval.
      cutoff_hz: 6.0
      damping: 0.707
    outliers:
      threshold: 0.015        # m, as for the other gait trials
      iterations: 3
