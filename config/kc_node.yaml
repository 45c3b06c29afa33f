# Parameters of kc_node (and of `kc_bag process --params`): DESIGN.md, Parameters.
# Run: kc_node --ros-args --params-file config/kc_node.yaml [-p smoother.gamma:=2.0]
# Floats must be written with a decimal point (40.0, not 40): ROS parameters are typed.
/**:
  ros__parameters:
    # Model file; a relative path resolves against this file's folder, then the
    # package config folder (share/kc_ros/config). Changing it at runtime reloads the model.
    model: fourbar.yaml
    # kcp: the paper, all coordinates projected (penalty augmented Lagrangian)
    # kc:  Silva-Ambrosio baseline, drivers held, Newton-Raphson for the rest
    # ekf: extended Kalman filter on the independent coordinates, markers as measurements,
    #      the rest by the kinematic solver (consistent at all three levels)
    # raw: no projection (smoother only)
    method: kcp
    smoother:
      gamma: 3.5                # Newmark gamma (eq. 6), dimensionless, in [1/2, 1e6] (cutoff_hz 0)
      beta: 40.0                # Newmark beta (eq. 5), dimensionless, >= (1/2 + gamma)^2 / 4
                                # and <= 1e12
      cutoff_hz: 0.0            # Hz; > 0 (0.01 to 1e5) derives gamma and beta from this cut-off
                                # and `damping`; auto: cut-off and damping chosen on the first
                                # tuning.frames frames (best prediction of the markers 30 ms
                                # ahead)
      lag_frames: 0             # frames; N > 0 publishes frame n - N smoothed with frames up to n
                                # (fixed-lag RTS smoother, stamped with frame n - N); 0 = causal;
                                # at most 1000
      damping: 0.707            # damping ratio of the cut-off pole pair, in (0, 1]; chosen with
                                # the cut-off when cutoff_hz is auto
      max_gap: 0.2              # s; a gap between frames longer than this restarts the smoother,
                                # in (0, 3600]
    projection:
      penalty: 1.0e+6           # penalty factor alpha of eqs. (10)-(12), dimensionless,
                                # in (0, 1e12]
      tolerance: 1.0e-10        # relative convergence tolerance (times the model length for |dq|,
                                # its square for |Phi|), dimensionless, in (0, 1]
      max_iterations: 50        # position iterations per frame, in [1, 1000]
    kalman:                     # ekf, and the smoother of kcp/kc/raw when lag_frames > 0
      measurement_noise: auto   # m; SD of a marker coordinate, in (0, 1000]; auto: chosen on the
                                # first frames
      process_noise: auto       # m s^-2.5; jerk noise density of the markers' motion, in (0, 1e9];
                                # auto
    tuning:
      frames: 100               # frames held at the start to choose the auto values, in [30, 1e5]
    input:
      type: pointcloud          # markers topic: pointcloud (sensor_msgs/PointCloud2) or
                                # mocap4r2_markers (mocap4r2_msgs/Markers of the MOCAP4ROS2
                                # drivers); fixed when the node starts; kc_bag process reads
                                # the bag topic's type
      marker_names: []          # pointcloud: the names of the cloud's points in their order
                                # (others ignored, model markers not named are missing);
                                # [] = one point per model marker, in model order
      mapping_file: ''          # mocap4r2_markers: YAML file of marker index -> name ('7': LASI)
                                # for markers published without a name; '' = none
      max_distance: 0.0         # m; a marker farther than this from its last estimate is missing
                                # in that frame (so always is one beyond 1e6 m, or farther from
                                # most other markers than the model allows by 10 model lengths);
                                # 0 = 1e4 times the model length (its longest distance);
                                # at most 1e6
      max_stamp_jump: 1.0       # s; a frame stamped further ahead of the last one is dropped
                                # (stamp_jump) without moving the clock, in [0.001, 86400]
      stamp_jump_frames: 10     # this many stamp_jump frames in a row restart the stream there
      labelling: 'off'          # 'off' (quoted: YAML reads off as false): labelled frames in
                                # model order; repair: labelled, exchanged labels swapped back
                                # by a clear margin; full: unlabelled clouds (any number of
                                # points, any order, ghosts), labelled by the prediction and
                                # the model's distances (README, Unlabelled markers)
    labelling:                  # input.labelling repair and full
      gate: 5.0                 # spreads; a point farther from a marker's prediction is not it,
                                # in [1, 1000]
      min_spread: 0.005         # m; least spread (per coordinate) of a prediction, in (0, 1000]
      distance_tolerance: 0.015 # m; a model distance holds within this, in (0, 1000]
      repair_ratio: 0.5         # repair: exchange labels only at most at this share of the
                                # cost, in (0, 1)
      repair_margin: 0.01       # m; and at least this much cheaper, in (0, 1000]
      reacquire_frames: 10      # full: a marker unseen longer (its body too) is found again by
                                # the distances alone, in [1, 1e5]
    outliers:
      threshold: 0.0            # m; > 0: a marker farther than this from the consistent model is
                                # down-weighted (weight (threshold / distance)^2, 0 beyond 3
                                # thresholds) and the frame
                                # projected again; 0 = off; at most 1e6
      iterations: 3             # reweighting passes per frame, in [1, 20]
    calibration:
      frames: 0                 # frames; > 0 calibrates a model with open lengths from the first
                                # frames of the stream (they are dropped, reason `calibrating`);
                                # 0 = such a model is refused; at most 1e6
    qos_depth: 100              # messages; queue depth of the subscription and publishers,
                                # in [1, 1e4] (read-only: fixed when the node starts)
    diagnostics_period: 1.0     # s between /diagnostics messages, in [1e-6, 3600]; below 0.1 s
                                # one after each frame at most (and every 0.1 s without frames)
    diagnostics:                # /diagnostics is WARN when, in the last period,
      min_converged: 0.95       # a smaller share of the estimates converged, in [0, 1]
      max_dropped: 0.05         # or a larger share of the frames was dropped, in [0, 1]
