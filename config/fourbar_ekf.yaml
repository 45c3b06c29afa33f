# kc_node / kc_bag process parameters: the four-bar with the extended Kalman filter.
# Run: kc_node --ros-args --params-file config/fourbar_ekf.yaml
#      kc_bag process IN.mcap OUT.mcap --params config/fourbar_ekf.yaml [--zero-lag]
# Fixed noise values (no frames held for tuning); 'auto' chooses them on the first
# tuning.frames frames instead (kc_compare shows both).
/**:
  ros__parameters:
    model: fourbar.yaml
    method: ekf
    kalman:
      measurement_noise: 0.05   # m; SD of a marker coordinate
      process_noise: 1.2        # m s^-2.5; jerk noise density (a cut-off of about 1 Hz here)
    smoother:
      lag_frames: 0             # frames; 5 publishes frame n - 5 smoothed with frames up to n
