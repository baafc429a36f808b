# Squat: the pelvis goes down 0.25 m and back up in 10 s (offsets from the start posture, m).
name: squat
interpolation: smooth   # smooth: zero velocity at every keyframe; linear: straight segments
keyframes:
  - {t: 0.0, pelvis: [0.0, 0.0, 0.0]}
  - {t: 1.0, pelvis: [0.0, 0.0, 0.0]}
  - {t: 5.0, pelvis: [0.0, 0.0, -0.25]}
  - {t: 6.0, pelvis: [0.0, 0.0, -0.25]}
  - {t: 10.0, pelvis: [0.0, 0.0, 0.0]}
