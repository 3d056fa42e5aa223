# Marker set core30: markers, the segment each rides on, segment frames, joints.
# Formula language: see schemas/markerset.py. Units: metres; offsets given with
# `scale` are ratios of the distance between the two named points.
name: core30
schema_version: 1
description: 'The 30-marker core of the dense set: 4 head, C7, T10, clavicle, sternum, 2 shoulders, 2
  elbows, 2 per wrist, 2 fingers, 4 pelvis (ASIS and PSIS), 2 knees, 2 ankles, 2 heels, 2 toes. This core
  is the project''s own layout in the style of a vendor animation set (the vendor''s exact labels and
  placements are not public); it is not the vendor''s definition. With no medial or thigh/shank markers,
  knee, ankle, elbow and wrist centres are points fixed in a segment frame at nominal offsets from the
  lateral marker, thigh and shank axial rotation is borrowed from the parent frame, and the trunk is one
  segment. Frames: approximately x forward, y left, z up at rest.'
markers:
- label: LFHD
  segment: head
  description: left front head, above the temple
- label: RFHD
  segment: head
  description: right front head, above the temple
- label: LBHD
  segment: head
  description: left back head
- label: RBHD
  segment: head
  description: right back head
- label: C7
  segment: thorax
  description: spinous process of C7
- label: T10
  segment: thorax
  description: spinous process of T10
- label: CLAV
  segment: thorax
  description: jugular notch of the sternum
- label: STRN
  segment: thorax
  description: xiphoid process of the sternum
- label: LSHO
  segment: thorax
  follows: shoulder_l
  description: left acromion
- label: RSHO
  segment: thorax
  follows: shoulder_r
  description: right acromion
- label: LELB
  segment: upperarm_l
  description: left lateral epicondyle of the humerus
- label: RELB
  segment: upperarm_r
  description: right lateral epicondyle of the humerus
- label: LWRA
  segment: forearm_l
  description: left radial styloid (thumb side)
- label: LWRB
  segment: forearm_l
  description: left ulnar styloid (little-finger side)
- label: RWRA
  segment: forearm_r
  description: right radial styloid (thumb side)
- label: RWRB
  segment: forearm_r
  description: right ulnar styloid (little-finger side)
- label: LFIN
  segment: hand_l
  description: left head of the third metacarpal
- label: RFIN
  segment: hand_r
  description: right head of the third metacarpal
- label: LASI
  segment: pelvis
  description: left anterior superior iliac spine
- label: RASI
  segment: pelvis
  description: right anterior superior iliac spine
- label: LPSI
  segment: pelvis
  description: left posterior superior iliac spine
- label: RPSI
  segment: pelvis
  description: right posterior superior iliac spine
- label: LKNE
  segment: thigh_l
  description: left lateral femoral epicondyle
- label: RKNE
  segment: thigh_r
  description: right lateral femoral epicondyle
- label: LANK
  segment: shank_l
  description: left lateral malleolus
- label: RANK
  segment: shank_r
  description: right lateral malleolus
- label: LHEE
  segment: foot_l
  description: left heel (calcaneus)
- label: RHEE
  segment: foot_r
  description: right heel (calcaneus)
- label: LTOE
  segment: foot_l
  description: left head of the second metatarsal
- label: RTOE
  segment: foot_r
  description: right head of the second metatarsal
segments:
  pelvis:
    origin: root
    primary: {axis: y, from: RASI, to: LASI}
    secondary: {axis: x, from: {midpoint: [LPSI, RPSI]}, to: {midpoint: [LASI, RASI]}}
  thorax:
    origin: lumbosacral
    primary: {axis: z, from: T10, to: C7}
    secondary: {axis: x, from: {midpoint: [T10, C7]}, to: {midpoint: [CLAV, STRN]}}
  head:
    origin: cervicothoracic
    primary: {axis: x, from: {midpoint: [LBHD, RBHD]}, to: {midpoint: [LFHD, RFHD]}}
    secondary: {axis: y, from: {midpoint: [RFHD, RBHD]}, to: {midpoint: [LFHD, LBHD]}}
  forearm_l:
    origin: {midpoint: [LWRA, LWRB]}
    primary: {axis: z, from: {midpoint: [LWRA, LWRB]}, to: LELB}
    secondary: {axis: x, from: LWRB, to: LWRA}
  upperarm_l:
    origin: shoulder_l
    primary: {axis: z, from: elbow_l, to: shoulder_l}
    secondary: {axis: y, from: elbow_l, to: LELB}
  hand_l:
    origin: wrist_l
    primary: {axis: z, from: LFIN, to: wrist_l}
    secondary: {axis: x, from: LWRB, to: LWRA}
  # Without a thigh marker the thigh's turn about its long axis comes from the foot and
  # the pelvis: two thirds of the foot's direction and one third of the pelvis's forward
  # axis, as a dancer's hip gives about two thirds of a turnout (the rest below the knee).
  # Known limit: with the leg raised and the foot pointed along it (developpe), both
  # directions lie near the thigh's axis and the frame, so the knee, is poorly fixed.
  thigh_l:
    origin: hip_l
    primary: {axis: z, from: LKNE, to: hip_l}
    secondary:
      axis: x
      from: LHEE
      to: {weighted: [[LTOE, 0.6667], [{in_frame: pelvis, offset: [0.2, 0.0, 0.0], at: LHEE}, 0.3333]]}
  shank_l:
    origin: knee_l
    primary: {axis: z, from: LANK, to: knee_l}
    secondary: {axis: y, along: [thigh_l, y]}
  foot_l:
    origin: ankle_l
    primary: {axis: x, from: LHEE, to: LTOE}
    secondary: {axis: z, from: {midpoint: [LHEE, LTOE]}, to: ankle_l}
  forearm_r:
    origin: {midpoint: [RWRA, RWRB]}
    primary: {axis: z, from: {midpoint: [RWRA, RWRB]}, to: RELB}
    secondary: {axis: x, from: RWRB, to: RWRA}
  upperarm_r:
    origin: shoulder_r
    primary: {axis: z, from: elbow_r, to: shoulder_r}
    secondary: {axis: y, from: RELB, to: elbow_r}
  hand_r:
    origin: wrist_r
    primary: {axis: z, from: RFIN, to: wrist_r}
    secondary: {axis: x, from: RWRB, to: RWRA}
  thigh_r:
    origin: hip_r
    primary: {axis: z, from: RKNE, to: hip_r}
    secondary:
      axis: x
      from: RHEE
      to: {weighted: [[RTOE, 0.6667], [{in_frame: pelvis, offset: [0.2, 0.0, 0.0], at: RHEE}, 0.3333]]}
  shank_r:
    origin: knee_r
    primary: {axis: z, from: RANK, to: knee_r}
    secondary: {axis: y, along: [thigh_r, y]}
  foot_r:
    origin: ankle_r
    primary: {axis: x, from: RHEE, to: RTOE}
    secondary: {axis: z, from: {midpoint: [RHEE, RTOE]}, to: ankle_r}
joints:
- name: root
  parent: null
  segment: pelvis
  rotation_order: ZXY
  centre: {mean: [LASI, RASI, LPSI, RPSI]}
- name: lumbosacral
  parent: root
  segment: thorax
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [-0.151, 0.0, 0.15639], scale: [LASI, RASI]}
- name: cervicothoracic
  parent: lumbosacral
  segment: head
  rotation_order: YXZ
  centre: {in_frame: thorax, offset: [0.37306, 0.0, -0.02124], at: C7, scale: [C7, CLAV]}
- name: shoulder_l
  parent: lumbosacral
  segment: upperarm_l
  rotation_order: YXZ
  centre: {in_frame: thorax, offset: [0.03319, -0.06143, -0.30535], at: LSHO, scale: [C7, CLAV]}
- name: elbow_l
  parent: shoulder_l
  segment: forearm_l
  rotation_order: YXZ
  centre:
    in_frame: forearm_l
    offset: [0.11889, -0.20998, -0.05563]
    at: LELB
    scale: [C7, CLAV]
- name: wrist_l
  parent: elbow_l
  segment: hand_l
  rotation_order: YXZ
  centre:
    in_frame: forearm_l
    offset: [0.00206, 0.11999, 0.02632]
    at: {midpoint: [LWRA, LWRB]}
    scale: [C7, CLAV]
- name: shoulder_r
  parent: lumbosacral
  segment: upperarm_r
  rotation_order: YXZ
  centre: {in_frame: thorax, offset: [0.03319, 0.06143, -0.30535], at: RSHO, scale: [C7, CLAV]}
- name: elbow_r
  parent: shoulder_r
  segment: forearm_r
  rotation_order: YXZ
  centre: {in_frame: forearm_r, offset: [0.11889, 0.20998, -0.05563], at: RELB, scale: [C7, CLAV]}
- name: wrist_r
  parent: elbow_r
  segment: hand_r
  rotation_order: YXZ
  centre:
    in_frame: forearm_r
    offset: [0.00206, -0.11999, 0.02632]
    at: {midpoint: [RWRA, RWRB]}
    scale: [C7, CLAV]
- name: hip_l
  parent: root
  segment: thigh_l
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [0.08629, 0.36957, -0.33975], scale: [LASI, RASI]}
- name: knee_l
  parent: hip_l
  segment: shank_l
  rotation_order: YXZ
  centre: {in_frame: thigh_l, offset: [0.15953, -0.21209, 0.10643], at: LKNE, scale: [LASI, RASI]}
- name: ankle_l
  parent: knee_l
  segment: foot_l
  rotation_order: YXZ
  centre: {in_frame: shank_l, offset: [0.12349, -0.15308, 0.04427], at: LANK, scale: [LASI, RASI]}
- name: hip_r
  parent: root
  segment: thigh_r
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [0.08629, -0.36957, -0.33975], scale: [LASI, RASI]}
- name: knee_r
  parent: hip_r
  segment: shank_r
  rotation_order: YXZ
  centre: {in_frame: thigh_r, offset: [0.15953, 0.21209, 0.10643], at: RKNE, scale: [LASI, RASI]}
- name: ankle_r
  parent: knee_r
  segment: foot_r
  rotation_order: YXZ
  centre: {in_frame: shank_r, offset: [0.12349, 0.15308, 0.04427], at: RANK, scale: [LASI, RASI]}
