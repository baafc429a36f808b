name: opensim_rajagopal
description: >
  The lower-body markers of OpenSim's Rajagopal full-body pipeline (its overground walk and run):
  R.ASIS, L.ASIS, R.PSIS, L.PSIS, S2, thigh and shank clusters (R.TH1.., R.SH1..), lateral knee
  and ankle markers (R.Knee, R.Ankle), R.Heel, R.MT5, R.Toe and the left ones. Lab axes as OpenSim
  writes them: y up, x the walking direction. MyoLeg's leg is the Rajagopal model's, so the model
  points are the marker places of that pipeline's generic (unscaled) marker set on the same bodies
  (body axes: x forward, y up, z right). The knee and ankle markers are not IK targets (the pelvis
  and foot poses fix the leg); they are tracked and give the knee angle the markers imply.
kind: markers
axes: {up: +y, forward: +x}
landmarks:
  R.ASIS: {body: pelvis, at: [0.013, 0.03, 0.128]}
  L.ASIS: {body: pelvis, at: [0.013, 0.03, -0.128]}
  R.PSIS: {body: pelvis, at: [-0.154, 0.038, 0.055]}
  L.PSIS: {body: pelvis, at: [-0.154, 0.038, -0.055]}
  R.Knee: {body: femur_r, at: [0.0, -0.404, 0.047]}
  L.Knee: {body: femur_l, at: [0.0, -0.404, -0.047]}
  R.Ankle: {body: tibia_r, at: [-0.005, -0.3788, 0.053]}
  L.Ankle: {body: tibia_l, at: [-0.005, -0.3788, -0.053]}
  R.Heel: {body: calcn_r, at: [-0.02, 0.02, -0.01]}
  R.MT5: {body: calcn_r, at: [0.16, 0.02, 0.05]}
  R.Toe: {body: calcn_r, at: [0.23, 0.037, -0.016]}
  L.Heel: {body: calcn_l, at: [-0.02, 0.02, 0.01]}
  L.MT5: {body: calcn_l, at: [0.16, 0.02, -0.05]}
  L.Toe: {body: calcn_l, at: [0.23, 0.037, 0.016]}
pelvis:
  origin: [R.ASIS, L.ASIS, R.PSIS, L.PSIS]
  primary: [y, [L.ASIS, L.PSIS], [R.ASIS, R.PSIS]]
  secondary: [x, [R.ASIS, L.ASIS], [R.PSIS, L.PSIS]]
# the heel bone's frame: heel to the forefoot markers, rolled as the medial toe / lateral fifth
# metatarsal pair says
feet:
  r: {origin: [R.Heel], primary: [x, [R.MT5, R.Toe], [R.Heel]],
      secondary: [y, [R.Toe], [R.MT5]], heel: R.Heel, toe: R.Toe}
  l: {origin: [L.Heel], primary: [x, [L.MT5, L.Toe], [L.Heel]],
      secondary: [y, [L.MT5], [L.Toe]], heel: L.Heel, toe: L.Toe}
knees: {r: R.Knee, l: L.Knee}
ankles: {r: R.Ankle, l: L.Ankle}
segments:          # pairs on one rigid segment
  - [R.ASIS, L.ASIS]
  - [R.ASIS, R.PSIS]
  - [L.ASIS, L.PSIS]
  - [R.Heel, R.MT5]
  - [L.Heel, L.MT5]
  - [R.Heel, R.Toe]
  - [L.Heel, L.Toe]
pairs:
  - [L.ASIS, R.ASIS]
  - [L.PSIS, R.PSIS]
  - [L.Knee, R.Knee]
  - [L.Ankle, R.Ankle]
  - [L.Heel, R.Heel]
  - [L.MT5, R.MT5]
soft:
  calcn_l: {point: L.Heel, frame: foot_l}
  calcn_r: {point: R.Heel, frame: foot_r}
legs: {r: R.Heel, l: L.Heel}   # scale by leg length (hip to ankle centre), not by pelvis or foot size
