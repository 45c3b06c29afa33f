# Lower-limb model for the OpenSim gait2392 marker set (subject01 trials in ../shared/data).
# Segments: pelvis, thighs, shanks, feet as rigid marker clusters; hips, knees and ankles as
# spherical joints: each joint centre is an unmeasured point shared by the two segments.
# Joint centres are placed for calibration from the static trial: hips by Bell's regression
# on the pelvis width, knees and ankles midway between the epicondyle and malleolus markers,
# which the static trial has and the walking trial does not (calibration_markers).
# Angles (radians): flexion-extension of hip, knee and ankle, each the angle of the distal
# segment's axis from the proximal one's about the joint's medio-lateral axis (pointing to
# the subject's right for both legs). TRC files are Y up; lengths in metres.
# Calibrate with: kc_bag calibrate STATIC --model gait2392_lower.yaml -o gait2392_lower_calibrated.yaml
name: gait2392_lower
dimension: 3
markers:
  - R.ASIS
  - L.ASIS
  - V.Sacral
  - R.Thigh.Upper
  - R.Thigh.Front
  - R.Thigh.Rear
  - R.Shank.Upper
  - R.Shank.Front
  - R.Shank.Rear
  - R.Heel
  - R.Midfoot.Sup
  - R.Midfoot.Lat
  - R.Toe.Tip
  - R.Toe.Lat
  - R.Toe.Med
  - L.Thigh.Upper
  - L.Thigh.Front
  - L.Thigh.Rear
  - L.Shank.Upper
  - L.Shank.Front
  - L.Shank.Rear
  - L.Heel
  - L.Midfoot.Sup
  - L.Midfoot.Lat
  - L.Toe.Tip
  - L.Toe.Lat
  - L.Toe.Med
calibration_markers: [R.Knee.Lat, R.Knee.Med, L.Knee.Lat, L.Knee.Med, R.Ankle.Lat, R.Ankle.Med, L.Ankle.Lat, L.Ankle.Med]
points:
  # Bell et al. (1990) in the pelvis frame: 0.36 PW lateral, 0.19 PW posterior, 0.30 PW down
  # (PW = inter-ASIS distance); the frame: e1 mid-ASIS -> R.ASIS, e2 towards V.Sacral, e3 = e1 x e2.
  RHJC: {origin: [R.ASIS, L.ASIS], x: [R.ASIS], y: [V.Sacral], offset: [0.36, 0.19, 0.30], scale: [R.ASIS, L.ASIS]}
  LHJC: {origin: [R.ASIS, L.ASIS], x: [R.ASIS], y: [V.Sacral], offset: [-0.36, 0.19, 0.30], scale: [R.ASIS, L.ASIS]}
  RKJC: {between: [R.Knee.Lat, R.Knee.Med], at: 0.5}
  RKNL: {between: [R.Knee.Lat, R.Knee.Med], at: 0.0}    # lateral epicondyle, virtual
  RAJC: {between: [R.Ankle.Lat, R.Ankle.Med], at: 0.5}
  RANL: {between: [R.Ankle.Lat, R.Ankle.Med], at: 0.0}  # lateral malleolus, virtual
  LKJC: {between: [L.Knee.Lat, L.Knee.Med], at: 0.5}
  LKNL: {between: [L.Knee.Lat, L.Knee.Med], at: 0.0}    # lateral epicondyle, virtual
  LAJC: {between: [L.Ankle.Lat, L.Ankle.Med], at: 0.5}
  LANL: {between: [L.Ankle.Lat, L.Ankle.Med], at: 0.0}  # lateral malleolus, virtual
links: []
bodies:
  pelvis: [R.ASIS, L.ASIS, V.Sacral, RHJC, LHJC]
  r_thigh: [R.Thigh.Upper, R.Thigh.Front, R.Thigh.Rear, RHJC, RKJC, RKNL]
  r_shank: [R.Shank.Upper, R.Shank.Front, R.Shank.Rear, RKJC, RAJC, RANL]
  r_foot: [R.Heel, R.Midfoot.Sup, R.Midfoot.Lat, R.Toe.Tip, R.Toe.Lat, R.Toe.Med, RAJC]
  l_thigh: [L.Thigh.Upper, L.Thigh.Front, L.Thigh.Rear, LHJC, LKJC, LKNL]
  l_shank: [L.Shank.Upper, L.Shank.Front, L.Shank.Rear, LKJC, LAJC, LANL]
  l_foot: [L.Heel, L.Midfoot.Sup, L.Midfoot.Lat, L.Toe.Tip, L.Toe.Lat, L.Toe.Med, LAJC]
angles:
  r_hip_flexion: {vector: [RHJC, RKJC], reference: [V.Sacral, R.ASIS], axis: [LHJC, RHJC]}
  r_knee_flexion: {vector: [RKJC, RAJC], reference: [RHJC, RKJC], axis: [RKJC, RKNL]}
  r_ankle_flexion: {vector: [RAJC, R.Toe.Tip], reference: [RKJC, RAJC], axis: [RAJC, RANL]}
  l_hip_flexion: {vector: [LHJC, LKJC], reference: [V.Sacral, L.ASIS], axis: [LHJC, RHJC]}
  l_knee_flexion: {vector: [LKJC, LAJC], reference: [LHJC, LKJC], axis: [LKNL, LKJC]}
  l_ankle_flexion: {vector: [LAJC, L.Toe.Tip], reference: [LKJC, LAJC], axis: [LANL, LAJC]}
drivers: []
weights: {}
