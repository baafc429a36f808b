# Side-to-side sway: the pelvis shifts 0.05 m over each foot in turn, twice, in 10 s.
name: sway
interpolation: smooth
keyframes:
  - {t: 0.0, pelvis: [0.0, 0.0, 0.0]}
  - {t: 1.5, pelvis: [0.0, 0.05, -0.02]}
  - {t: 3.5, pelvis: [0.0, -0.05, -0.02]}
  - {t: 5.5, pelvis: [0.0, 0.05, -0.02]}
  - {t: 7.5, pelvis: [0.0, -0.05, -0.02]}
  - {t: 10.0, pelvis: [0.0, 0.0, 0.0]}
