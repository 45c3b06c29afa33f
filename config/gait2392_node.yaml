# Parameters for the gait2392 lower-limb model on the OpenSim subject01 trials
# (kc_node --ros-args --params-file config/gait2392_node.yaml, or kc_bag process --params).
# Every parameter is documented in kc_node.yaml; only those that differ are set here.
/**:
  ros__parameters:
    model: gait2392_lower_calibrated.yaml   # calibrated on the static trial (kc_bag calibrate)
    method: kcp
    smoother:
      # The paper's (gamma, beta) = (3.5, 40) is a 2.57 Hz filter at 100 Hz, 1.54 Hz at 60 Hz:
      # too low for gait. 6 Hz (Winter's usual cut-off for walking), critically-ish damped.
      cutoff_hz: 6.0
      damping: 0.707
    outliers:
      threshold: 0.015        # m: tracking spikes (20-100 mm) are down-weighted, skin motion (1-4 mm) is not
      iterations: 3
