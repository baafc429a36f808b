name: plug_in_gait
description: >
  Helen Hayes / Plug-in Gait lower body: pelvis from the ASIS and PSIS markers, foot from heel
  and toe markers (toe on the 2nd metatarsal head), lateral knee and ankle markers. Thigh and
  tibia wands (LTHI, LTIB, ...) are not needed. Model points are the MyoLeg's own sites.
kind: markers
axes: {up: +z, forward: +x}
landmarks:
  LASI: ASI_l
  RASI: ASI_r
  LPSI: PSI_l
  RPSI: PSI_r
  LKNE: LFC_l
  RKNE: LFC_r
  LANK: LMAL_l
  RANK: LMAL_r
  LHEE: CAL_l
  RHEE: CAL_r
  LTOE: TOE_l
  RTOE: TOE_r
pelvis:
  origin: [LASI, RASI, LPSI, RPSI]
  primary: [y, [LASI, LPSI], [RASI, RPSI]]
  secondary: [x, [LASI, RASI], [LPSI, RPSI]]
feet:
  l: {origin: [LHEE], primary: [x, [LTOE], [LHEE]], secondary: [z, world], heel: LHEE, toe: LTOE}
  r: {origin: [RHEE], primary: [x, [RTOE], [RHEE]], secondary: [z, world], heel: RHEE, toe: RTOE}
knees: {l: LKNE, r: RKNE}
ankles: {l: LANK, r: RANK}
segments:          # pairs on one rigid segment (or across the knee, nearly so)
  - [LASI, RASI]
  - [LPSI, RPSI]
  - [LASI, LPSI]
  - [RASI, RPSI]
  - [LKNE, LANK]
  - [RKNE, RANK]
  - [LHEE, LTOE]
  - [RHEE, RTOE]
pairs:
  - [LASI, RASI]
  - [LPSI, RPSI]
  - [LKNE, RKNE]
  - [LANK, RANK]
  - [LHEE, RHEE]
  - [LTOE, RTOE]
soft:
  calcn_l: {point: LHEE, frame: foot_l}
  calcn_r: {point: RHEE, frame: foot_r}
