# Marker set cmu41: markers, the segment each rides on, segment frames, joints.
# Formula language: see schemas/markerset.py. Units: metres; offsets given with
# `scale` are ratios of the distance between the two named points.
name: cmu41
schema_version: 1
# Nominal joint-centre offsets from lateral markers do not fit a performer in motion
# (1-2 cm on the real captures); the thigh, shank, upper-arm and forearm markers let
# the trial's own motion refit the bones and marker coordinates (tasks.ik.calibrate_on_trial).
trial_calibration: true
description: 'The 41-marker set of the CMU Graphics Lab motion capture database (waist markers instead
  of iliac spines, a lateral shin marker, a fifth-metatarsal marker). Joint centres and frames are the
  project''s simplified geometric definitions. Frames: approximately x forward, y left, z up at rest.'
markers:
- label: LFWT
  segment: pelvis
  description: left front waist (anterior iliac spine)
- label: RFWT
  segment: pelvis
  description: right front waist (anterior iliac spine)
- label: LBWT
  segment: pelvis
  description: left back waist (posterior iliac spine)
- label: RBWT
  segment: pelvis
  description: right back waist (posterior iliac spine)
- label: LTHI
  segment: thigh_l
  description: left lateral thigh
- label: LKNE
  segment: thigh_l
  description: left lateral femoral epicondyle
- label: LSHN
  segment: shank_l
  description: left front of the shin
- label: LANK
  segment: shank_l
  description: left lateral malleolus
- label: LHEE
  segment: foot_l
  description: left heel (calcaneus)
- label: LMT5
  segment: foot_l
  description: left head of the fifth metatarsal
- label: LTOE
  segment: foot_l
  description: left head of the second metatarsal
- label: RTHI
  segment: thigh_r
  description: right lateral thigh
- label: RKNE
  segment: thigh_r
  description: right lateral femoral epicondyle
- label: RSHN
  segment: shank_r
  description: right front of the shin
- label: RANK
  segment: shank_r
  description: right lateral malleolus
- label: RHEE
  segment: foot_r
  description: right heel (calcaneus)
- label: RMT5
  segment: foot_r
  description: right head of the fifth metatarsal
- label: RTOE
  segment: foot_r
  description: right head of the second metatarsal
- label: CLAV
  segment: thorax_upper
  description: jugular notch of the sternum
- label: STRN
  segment: thorax_lower
  description: xiphoid process of the sternum
- label: C7
  segment: thorax_upper
  description: spinous process of C7
- label: T10
  segment: thorax_lower
  description: spinous process of T10
- label: RBAC
  segment: thorax_lower
  description: right scapula (asymmetry marker)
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
- label: LSHO
  segment: thorax_upper
  follows: shoulder_l
  description: left acromion
- label: LUPA
  segment: upperarm_l
  description: left lateral upper arm
- label: LELB
  segment: upperarm_l
  description: left lateral epicondyle of the humerus
- label: LFRM
  segment: forearm_l
  description: left lateral forearm
- label: LWRA
  segment: forearm_l
  description: left radial styloid (thumb side)
- label: LWRB
  segment: forearm_l
  description: left ulnar styloid (little-finger side)
- label: LFIN
  segment: hand_l
  description: left head of the third metacarpal
- label: RSHO
  segment: thorax_upper
  follows: shoulder_r
  description: right acromion
- label: RUPA
  segment: upperarm_r
  description: right lateral upper arm
- label: RELB
  segment: upperarm_r
  description: right lateral epicondyle of the humerus
- label: RFRM
  segment: forearm_r
  description: right lateral forearm
- label: RWRA
  segment: forearm_r
  description: right radial styloid (thumb side)
- label: RWRB
  segment: forearm_r
  description: right ulnar styloid (little-finger side)
- label: RFIN
  segment: hand_r
  description: right head of the third metacarpal
segments:
  pelvis:
    origin: root
    primary: {axis: y, from: RFWT, to: LFWT}
    secondary: {axis: x, from: {midpoint: [LBWT, RBWT]}, to: {midpoint: [LFWT, RFWT]}}
  # The trunk in two segments: in the acrobatic trials the spine bends between T10 and
  # C7 (their distance varies by 12 mm, standard deviation, in cmu_85_02), which one
  # rigid thorax cannot follow. The lower carries T10, STRN and RBAC (the three vary
  # against each other by 7-8 mm), the upper C7 and CLAV (5 mm) and the acromion markers.
  thorax_lower:
    origin: lumbosacral
    primary: {axis: x, from: T10, to: STRN}
    secondary: {axis: z, from: lumbosacral, to: {midpoint: [T10, STRN]}}
  thorax_upper:
    origin: upperthoracic
    primary: {axis: x, from: C7, to: CLAV}
    secondary: {axis: z, from: upperthoracic, to: {midpoint: [C7, CLAV]}}
  head:
    origin: cervicothoracic
    primary: {axis: x, from: {midpoint: [LBHD, RBHD]}, to: {midpoint: [LFHD, RFHD]}}
    secondary: {axis: y, from: {midpoint: [RFHD, RBHD]}, to: {midpoint: [LFHD, LBHD]}}
  upperarm_l:
    origin: shoulder_l
    primary: {axis: z, from: LELB, to: shoulder_l}
    secondary: {axis: y, from: shoulder_l, to: LUPA}
  forearm_l:
    origin: elbow_l
    primary: {axis: z, from: {midpoint: [LWRA, LWRB]}, to: elbow_l}
    secondary: {axis: x, from: LWRB, to: LWRA}
  hand_l:
    origin: wrist_l
    primary: {axis: z, from: LFIN, to: wrist_l}
    secondary: {axis: x, from: LWRB, to: LWRA}
  thigh_l:
    origin: hip_l
    primary: {axis: z, from: LKNE, to: hip_l}
    secondary: {axis: y, from: hip_l, to: LTHI}
  shank_l:
    origin: knee_l
    primary: {axis: z, from: LANK, to: knee_l}
    secondary: {axis: y, from: knee_l, to: LSHN}
  foot_l:
    origin: ankle_l
    primary: {axis: x, from: LHEE, to: LTOE}
    secondary: {axis: z, from: {midpoint: [LHEE, LTOE]}, to: ankle_l}
  upperarm_r:
    origin: shoulder_r
    primary: {axis: z, from: RELB, to: shoulder_r}
    secondary: {axis: y, from: RUPA, to: shoulder_r}
  forearm_r:
    origin: elbow_r
    primary: {axis: z, from: {midpoint: [RWRA, RWRB]}, to: elbow_r}
    secondary: {axis: x, from: RWRB, to: RWRA}
  hand_r:
    origin: wrist_r
    primary: {axis: z, from: RFIN, to: wrist_r}
    secondary: {axis: x, from: RWRB, to: RWRA}
  thigh_r:
    origin: hip_r
    primary: {axis: z, from: RKNE, to: hip_r}
    secondary: {axis: y, from: RTHI, to: hip_r}
  shank_r:
    origin: knee_r
    primary: {axis: z, from: RANK, to: knee_r}
    secondary: {axis: y, from: RSHN, to: knee_r}
  foot_r:
    origin: ankle_r
    primary: {axis: x, from: RHEE, to: RTOE}
    secondary: {axis: z, from: {midpoint: [RHEE, RTOE]}, to: ankle_r}
joints:
- name: root
  parent: null
  segment: pelvis
  rotation_order: ZXY
  centre: {mean: [LFWT, RFWT, LBWT, RBWT]}
- name: lumbosacral
  parent: root
  # The trunk bends along the whole spine, so the trial's motion places this joint
  # poorly: refitted, its median error on a generated session (seed 1) grew from 0.5 mm
  # to 2.0 mm with one thorax and to 5.2 mm with two; the nominal offset is kept.
  trial_refit: false
  segment: thorax_lower
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [-0.151, 0.0, 0.15639], scale: [LFWT, RFWT]}
# Between the two trunk segments, the generator's upper thoracic joint (about T7-T8).
- name: upperthoracic
  parent: lumbosacral
  segment: thorax_upper
  rotation_order: YXZ
  centre: {in_frame: thorax_lower, offset: [0.27582, 0.0, 1.16362], scale: [T10, STRN]}
- name: cervicothoracic
  parent: upperthoracic
  segment: head
  rotation_order: YXZ
  centre: {in_frame: thorax_upper, offset: [0.37358, 0.0, 0.00755], at: C7, scale: [C7, CLAV]}
- name: shoulder_l
  parent: upperthoracic
  segment: upperarm_l
  rotation_order: YXZ
  centre: {in_frame: thorax_upper, offset: [0.0566, -0.06143, -0.30189], at: LSHO, scale: [C7, CLAV]}
- name: elbow_l
  parent: shoulder_l
  segment: forearm_l
  rotation_order: YXZ
  centre:
    in_frame: upperarm_l
    offset: [0.04198, -0.24076, 0.03991]
    at: LELB
    scale: [C7, CLAV]
- name: wrist_l
  parent: elbow_l
  segment: hand_l
  rotation_order: YXZ
  centre:
    in_frame: forearm_l
    offset: [0.0, 0.12247, 0.0098]
    at: {midpoint: [LWRA, LWRB]}
    scale: [C7, CLAV]
- name: shoulder_r
  parent: upperthoracic
  segment: upperarm_r
  rotation_order: YXZ
  centre: {in_frame: thorax_upper, offset: [0.0566, 0.06143, -0.30189], at: RSHO, scale: [C7, CLAV]}
- name: elbow_r
  parent: shoulder_r
  segment: forearm_r
  rotation_order: YXZ
  centre: {in_frame: upperarm_r, offset: [0.04198, 0.24076, 0.03991], at: RELB, scale: [C7, CLAV]}
- name: wrist_r
  parent: elbow_r
  segment: hand_r
  rotation_order: YXZ
  centre:
    in_frame: forearm_r
    offset: [0.0, -0.12247, 0.0098]
    at: {midpoint: [RWRA, RWRB]}
    scale: [C7, CLAV]
- name: hip_l
  parent: root
  segment: thigh_l
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [0.08629, 0.36957, -0.33975], scale: [LFWT, RFWT]}
- name: knee_l
  parent: hip_l
  segment: shank_l
  rotation_order: YXZ
  centre: {in_frame: thigh_l, offset: [0.25617, -0.06934, 0.10643], at: LKNE, scale: [LFWT, RFWT]}
- name: ankle_l
  parent: knee_l
  segment: foot_l
  rotation_order: YXZ
  centre: {in_frame: shank_l, offset: [0.18222, -0.07401, 0.04427], at: LANK, scale: [LFWT, RFWT]}
- name: hip_r
  parent: root
  segment: thigh_r
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [0.08629, -0.36957, -0.33975], scale: [LFWT, RFWT]}
- name: knee_r
  parent: hip_r
  segment: shank_r
  rotation_order: YXZ
  centre: {in_frame: thigh_r, offset: [0.25617, 0.06934, 0.10643], at: RKNE, scale: [LFWT, RFWT]}
- name: ankle_r
  parent: knee_r
  segment: foot_r
  rotation_order: YXZ
  centre: {in_frame: shank_r, offset: [0.18222, 0.07401, 0.04427], at: RANK, scale: [LFWT, RFWT]}
