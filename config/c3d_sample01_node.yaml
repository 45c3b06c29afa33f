# Parameters for the cluster model of the c3d.org sample 01 trial
# (kc_node --ros-args --params-file config/c3d_sample01_node.yaml, or kc_bag process --params).
/**:
  ros__parameters:
    model: c3d_sample01_clusters_calibrated.yaml   # functional joint centres from the walk itself
    method: kcp
    smoother:
      # The paper's (gamma, beta) = (3.5, 40) is a 2.57 Hz filter at 100 Hz, 1.54 Hz at 60 Hz:
      # too low for gait. 6 Hz (Winter's usual cut-off for walking), critically-ish damped.
      cutoff_hz: 6.0
      damping: 0.707
    outliers:
      threshold: 0.015        # m: the mis-tracked RSK1, LFT3, PV3 samples (50-100 mm) are down-weighted
      iterations: 3
