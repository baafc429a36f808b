name: bvh_common
description: >
  The common BVH biped skeleton (CMU / Mixamo / MotionBuilder naming): Hips root, LeftUpLeg,
  LeftLeg, LeftFoot, LeftToeBase and the Right* mirror. Joint positions are joint centres, so
  they map onto the model's segment origins. The rest pose (all angles zero) is taken as the
  model's upright reference posture, facing forward.
kind: skeleton
axes: {up: +y, forward: +z}
landmarks:
  Hips: [body:femur_l, body:femur_r]
  LeftUpLeg: body:femur_l
  RightUpLeg: body:femur_r
  LeftLeg: body:tibia_l
  RightLeg: body:tibia_r
  LeftFoot: body:talus_l
  RightFoot: body:talus_r
  LeftToeBase: body:toes_l
  RightToeBase: body:toes_r
pelvis: {origin: [Hips], rotation: Hips}
feet:
  l: {origin: [LeftToeBase], rotation: LeftToeBase, heel: LeftFoot, toe: LeftToeBase}
  r: {origin: [RightToeBase], rotation: RightToeBase, heel: RightFoot, toe: RightToeBase}
knees: {l: LeftLeg, r: RightLeg}
ankles: {l: LeftFoot, r: RightFoot}
segments:
  - [LeftUpLeg, RightUpLeg]
  - [LeftUpLeg, LeftLeg]
  - [RightUpLeg, RightLeg]
  - [LeftLeg, LeftFoot]
  - [RightLeg, RightFoot]
  - [LeftFoot, LeftToeBase]
  - [RightFoot, RightToeBase]
pairs:
  - [LeftUpLeg, RightUpLeg]
  - [LeftLeg, RightLeg]
  - [LeftFoot, RightFoot]
  - [LeftToeBase, RightToeBase]
soft:
  tibia_l: {point: LeftLeg, frame: world}
  tibia_r: {point: RightLeg, frame: world}
  talus_l: {point: LeftFoot, frame: world}
  talus_r: {point: RightFoot, frame: world}
