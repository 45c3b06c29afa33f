# Cluster model for the marker set of opensim_walking5.c3d (../shared/data, 250 Hz): the
# lower limbs only. Pelvis (RASI LASI RPSI LPSI), thigh and shank triads (RTH1-3, RTB1-3,
# LTH1-3, LTB1-3) and feet (RCAL RMT1 RMT2, LCAL LMT1 LMT2) are rigid clusters; hips, knees
# and ankles are spherical joints whose centres are found functionally (SCoRE: the point
# fixed in both segments' frames) from the walk itself, since there is no static trial:
# kc_bag calibrate WALK.mcap --model walking5_clusters.yaml.
# Left out on purpose:
# * C7 T10 CLAV STRN: the trunk is not rigid with the pelvis and no joint of this model
#   connects it (T10-CLAV varies by 5 mm SD over the walk, the thorax is not one body).
# * the epicondyles and malleoli (RLFC RMFC RLMAL RMMAL ...) and the lab's RHJC RKJC RAJC
#   LHJC LKJC LAJC: they are not measured but computed by the lab's software from the
#   clusters (each is fixed to one segment to within 0.5 mm, exactly rigid with its
#   joint centre, and present only in the 450 frames that see every marker), so as
#   markers they would add no information; the lab's knee and ankle centres are fixed in
#   the proximal thigh or the shank only, not common points of two segments.
# Angles (radians): flexion-extension about the line joining the left and right joint
# centres of the same level (an approximation of each joint's axis). C3D files are Z up;
# lengths in metres.
name: walking5_clusters
dimension: 3
markers: [RASI, LASI, RPSI, LPSI,
          RTH1, RTH2, RTH3, RTB1, RTB2, RTB3, RCAL, RMT1, RMT2,
          LTH1, LTH2, LTH3, LTB1, LTB2, LTB3, LCAL, LMT1, LMT2]
points:
  RHJC: {joint: [pelvis, r_thigh]}
  LHJC: {joint: [pelvis, l_thigh]}
  RKJC: {joint: [r_thigh, r_shank]}
  LKJC: {joint: [l_thigh, l_shank]}
  RAJC: {joint: [r_shank, r_foot]}
  LAJC: {joint: [l_shank, l_foot]}
links: []
bodies:
  pelvis: [RASI, LASI, RPSI, LPSI, RHJC, LHJC]
  r_thigh: [RTH1, RTH2, RTH3, RHJC, RKJC]
  r_shank: [RTB1, RTB2, RTB3, RKJC, RAJC]
  r_foot: [RCAL, RMT1, RMT2, RAJC]
  l_thigh: [LTH1, LTH2, LTH3, LHJC, LKJC]
  l_shank: [LTB1, LTB2, LTB3, LKJC, LAJC]
  l_foot: [LCAL, LMT1, LMT2, LAJC]
angles:
  r_hip_flexion: {vector: [RHJC, RKJC], reference: [RPSI, RASI], axis: [LHJC, RHJC]}
  r_knee_flexion: {vector: [RKJC, RAJC], reference: [RHJC, RKJC], axis: [LKJC, RKJC]}
  r_ankle_flexion: {vector: [RCAL, RMT2], reference: [RKJC, RAJC], axis: [LAJC, RAJC]}
  l_hip_flexion: {vector: [LHJC, LKJC], reference: [LPSI, LASI], axis: [LHJC, RHJC]}
  l_knee_flexion: {vector: [LKJC, LAJC], reference: [LHJC, LKJC], axis: [LKJC, RKJC]}
  l_ankle_flexion: {vector: [LCAL, LMT2], reference: [LKJC, LAJC], axis: [LAJC, RAJC]}
drivers: []
weights: {}
