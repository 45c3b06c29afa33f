# Cluster model for the c3d.org sample 01 marker set (c3dorg_Sample01_Eb015pr.c3d in
# ../shared/data): 3-4 marker clusters on pelvis, thighs, shanks and feet, no anatomical
# markers. Hips and knees are spherical joints whose centres are found functionally (SCoRE:
# the point fixed in both segments' frames) from a trial with motion at the joint, e.g. the
# walking trial itself: kc_bag calibrate WALK.mcap --model c3d_sample01_clusters.yaml.
# The ankle centre is found the same way but belongs to the shank only: with three foot
# markers the functional ankle centre lies within 3-17 mm of their plane, a nearly flat
# four-point body whose distance constraints are close to singular, so the feet are free
# three-marker clusters (the ankle angle still uses the ankle centre).
# Angles (radians): flexion-extension about the line joining the left and right joint
# centres of the same level (an approximation of each joint's axis: the marker set has no
# epicondyle markers). C3D files are Z up; lengths in metres.
name: c3d_sample01_clusters
dimension: 3
markers: [PV1, PV2, PV3, pv4,
          RTH1, RTH2, RTH3, RTH4, RSK1, RSK2, RSK3, RSK4, RFT1, RFT2, RFT3,
          LTH1, LTH2, LTH3, LTH4, LSK1, LSK2, LSK3, LSK4, LFT1, LFT2, LFT3]
points:
  RHJC: {joint: [pelvis, r_thigh]}
  LHJC: {joint: [pelvis, l_thigh]}
  RKJC: {joint: [r_thigh, r_shank]}
  LKJC: {joint: [l_thigh, l_shank]}
  RAJC: {joint: [r_shank, r_foot]}
  LAJC: {joint: [l_shank, l_foot]}
links: []
bodies:
  pelvis: [PV1, PV2, PV3, pv4, RHJC, LHJC]
  r_thigh: [RTH1, RTH2, RTH3, RTH4, RHJC, RKJC]
  r_shank: [RSK1, RSK2, RSK3, RSK4, RKJC, RAJC]
  r_foot: [RFT1, RFT2, RFT3]
  l_thigh: [LTH1, LTH2, LTH3, LTH4, LHJC, LKJC]
  l_shank: [LSK1, LSK2, LSK3, LSK4, LKJC, LAJC]
  l_foot: [LFT1, LFT2, LFT3]
angles:
  r_hip_flexion: {vector: [RHJC, RKJC], reference: [PV1, PV2], axis: [LHJC, RHJC]}
  r_knee_flexion: {vector: [RKJC, RAJC], reference: [RHJC, RKJC], axis: [LKJC, RKJC]}
  r_ankle_flexion: {vector: [RAJC, RFT1], reference: [RKJC, RAJC], axis: [LAJC, RAJC]}
  l_hip_flexion: {vector: [LHJC, LKJC], reference: [PV1, PV2], axis: [LHJC, RHJC]}
  l_knee_flexion: {vector: [LKJC, LAJC], reference: [LHJC, LKJC], axis: [LKJC, RKJC]}
  l_ankle_flexion: {vector: [LAJC, LFT1], reference: [LKJC, LAJC], axis: [LAJC, RAJC]}
drivers: []
weights: {}
