# Pelvis forward (the paper's Section 5 experiment): 0.06 m forward with a slight dip and back.
name: pelvis_forward
interpolation: smooth
keyframes:
  - {t: 0.0, pelvis: [0.0, 0.0, 0.0]}
  - {t: 1.0, pelvis: [0.0, 0.0, 0.0]}
  - {t: 4.5, pelvis: [0.06, 0.0, -0.02]}
  - {t: 5.5, pelvis: [0.06, 0.0, -0.02]}
  - {t: 9.0, pelvis: [0.0, 0.0, 0.0]}
