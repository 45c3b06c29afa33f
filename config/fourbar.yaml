# The four-bar crank-rocker of the paper's benchmark (METHOD.md section 6).
# Crank A->P1 (2 m), coupler P1->P2 (8 m), rocker B->P2 (5 m), ground A-B (10 m).
name: fourbar
dimension: 2
markers: [P1, P2]            # crank tip, coupler-rocker joint
fixed:
  A: [0.0, 0.0]              # crank pivot
  B: [10.0, 0.0]             # rocker pivot
points: {}
links:
  - [A, P1, 2.0]
  - [P1, P2, 8.0]
  - [B, P2, 5.0]
bodies: {}
angles:
  crank: {vector: [A, P1]}   # angle of A->P1 from the x axis, radians
  rocker: {vector: [B, P2]}  # angle of B->P2 from the x axis, radians
drivers: [crank]
weights: {}
