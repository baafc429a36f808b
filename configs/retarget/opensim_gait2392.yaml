name: opensim_gait2392
description: >
  OpenSim's gait2392 / gait10dof tutorial marker set (R.ASIS, L.ASIS, V.Sacral, thigh and shank
  clusters, R.Heel, R.Midfoot.Sup, R.Midfoot.Lat, R.Toe.Tip, ...), as in the OpenSim example
  walks and Hamner's running trials. No knee or ankle markers: the knee follows from the pelvis
  and foot poses, and near extension from the thigh and shank clusters where the clip has them. Lab axes as OpenSim writes them: y up, x the walking direction. Model points are
  the marker places of OpenSim's gait2392 scale marker set, on MyoLeg's bodies (which keep
  OpenSim's body axes: x forward, y up, z right), so the heel marker sits above and behind the
  heel bone as on the subject.
kind: markers
axes: {up: +y, forward: +x}
landmarks:
  R.ASIS: {body: pelvis, at: [0.02, 0.03, 0.128]}
  L.ASIS: {body: pelvis, at: [0.02, 0.03, -0.128]}
  V.Sacral: {body: pelvis, at: [-0.16, 0.04, 0.0]}
  R.Heel: {body: calcn_r, at: [-0.02, 0.02, 0.0]}
  R.Midfoot.Sup: {body: calcn_r, at: [0.13, 0.03, -0.03]}
  R.Midfoot.Lat: {body: calcn_r, at: [0.10, 0.02, 0.04]}
  R.Toe.Tip: {body: calcn_r, at: [0.26, 0.005, 0.0]}
  L.Heel: {body: calcn_l, at: [-0.02, 0.02, 0.0]}
  L.Midfoot.Sup: {body: calcn_l, at: [0.13, 0.03, 0.03]}
  L.Midfoot.Lat: {body: calcn_l, at: [0.10, 0.02, -0.04]}
  L.Toe.Tip: {body: calcn_l, at: [0.26, 0.005, 0.0]}
pelvis:
  origin: [R.ASIS, L.ASIS, V.Sacral]
  primary: [y, [L.ASIS], [R.ASIS]]
  secondary: [x, [R.ASIS, L.ASIS], [V.Sacral]]
# the heel bone's frame: heel to midfoot (the toe tip is on the toes, which bend), rolled as the
# medial-lateral midfoot pair says (a foot kept level would ask the subtalar joint for more than
# its ±20° when a runner's shank leans)
feet:
  r: {origin: [R.Heel], primary: [x, [R.Midfoot.Sup, R.Midfoot.Lat], [R.Heel]],
      secondary: [y, [R.Midfoot.Sup], [R.Midfoot.Lat]], heel: R.Heel, toe: R.Toe.Tip}
  l: {origin: [L.Heel], primary: [x, [L.Midfoot.Sup, L.Midfoot.Lat], [L.Heel]],
      secondary: [y, [L.Midfoot.Lat], [L.Midfoot.Sup]], heel: L.Heel, toe: L.Toe.Tip}
segments:          # pairs on one rigid segment
  - [R.ASIS, L.ASIS]
  - [R.ASIS, V.Sacral]
  - [L.ASIS, V.Sacral]
  - [R.Heel, R.Toe.Tip]
  - [L.Heel, L.Toe.Tip]
  - [R.Heel, R.Midfoot.Lat]
  - [L.Heel, L.Midfoot.Lat]
pairs:
  - [L.ASIS, R.ASIS]
  - [L.Heel, R.Heel]
  - [L.Toe.Tip, R.Toe.Tip]
  - [L.Midfoot.Lat, R.Midfoot.Lat]
soft:
  calcn_l: {point: L.Heel, frame: foot_l}
  calcn_r: {point: R.Heel, frame: foot_r}
# thigh and shank clusters (used when the clip has them): they see the knee's rotation, which the
# hip-to-ankle distance cannot near extension
clusters:
  r: {thigh: [R.Thigh.Upper, R.Thigh.Front, R.Thigh.Rear], shank: [R.Shank.Upper, R.Shank.Front, R.Shank.Rear]}
  l: {thigh: [L.Thigh.Upper, L.Thigh.Front, L.Thigh.Rear], shank: [L.Shank.Upper, L.Shank.Front, L.Shank.Rear]}
legs: {r: R.Heel, l: L.Heel}   # scale by leg length (hip to ankle centre), not by pelvis or foot size
