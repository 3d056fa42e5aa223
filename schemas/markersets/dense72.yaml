# Marker set dense72: markers, the segment each rides on, segment frames, joints.
# Formula language: see schemas/markerset.py. Units: metres; offsets given with
# `scale` are ratios of the distance between the two named points.
name: dense72
schema_version: 1
description: 'The dense 72-marker layout: the 30-marker core (core30) plus 42 markers around the joints
  (lateral, medial and front markers at knee, ankle, elbow and wrist; hip region; front and back of the
  shoulders) and along the spine, enough to give the spine four segments (lumbar, lower, middle and upper
  thorax) and the neck its own. Joint centres use the midpoint of the lateral/medial midpoint and the
  front marker where a joint has all three, and points fixed in the parent segment''s frame (offsets as
  ratios of a marker distance) for joints inside the body (hips, spine, neck, sternoclavicular). Offsets
  are the project''s nominal values for an adult dancer; a skeleton stage may calibrate them on the static
  trial. Frames: approximately x forward, y left, z up at rest.'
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
  segment: thorax_upper
  description: spinous process of C7
- label: T10
  segment: thorax_lower
  description: spinous process of T10
- label: CLAV
  segment: thorax_upper
  description: jugular notch of the sternum
- label: STRN
  segment: thorax_middle
  description: xiphoid process of the sternum
- label: LSHO
  segment: clavicle_l
  description: left acromion
- label: RSHO
  segment: clavicle_r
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
- label: LKNM
  segment: thigh_l
  description: left medial femoral epicondyle
- label: LKNF
  segment: thigh_l
  description: left front of the knee (patella)
- label: RKNM
  segment: thigh_r
  description: right medial femoral epicondyle
- label: RKNF
  segment: thigh_r
  description: right front of the knee (patella)
- label: LANM
  segment: shank_l
  description: left medial malleolus
- label: LANF
  segment: shank_l
  description: left front of the ankle
- label: RANM
  segment: shank_r
  description: right medial malleolus
- label: RANF
  segment: shank_r
  description: right front of the ankle
- label: LELM
  segment: upperarm_l
  description: left medial epicondyle of the humerus
- label: LELF
  segment: upperarm_l
  description: left front of the elbow
- label: RELM
  segment: upperarm_r
  description: right medial epicondyle of the humerus
- label: RELF
  segment: upperarm_r
  description: right front of the elbow
- label: LWRF
  segment: forearm_l
  description: left back of the wrist
- label: RWRF
  segment: forearm_r
  description: right back of the wrist
- label: LTRO
  segment: thigh_l
  description: left greater trochanter
- label: RTRO
  segment: thigh_r
  description: right greater trochanter
- label: LILC
  segment: pelvis
  description: left iliac crest
- label: RILC
  segment: pelvis
  description: right iliac crest
- label: LTHI
  segment: thigh_l
  description: left lateral thigh
- label: RTHI
  segment: thigh_r
  description: right lateral thigh
- label: LSHN
  segment: shank_l
  description: left front of the shin
- label: RSHN
  segment: shank_r
  description: right front of the shin
- label: LSHF
  segment: clavicle_l
  description: left front of the shoulder (anterior deltoid)
- label: LSHB
  segment: clavicle_l
  description: left back of the shoulder (posterior deltoid)
- label: RSHF
  segment: clavicle_r
  description: right front of the shoulder (anterior deltoid)
- label: RSHB
  segment: clavicle_r
  description: right back of the shoulder (posterior deltoid)
- label: LUPA
  segment: upperarm_l
  description: left lateral upper arm
- label: RUPA
  segment: upperarm_r
  description: right lateral upper arm
- label: LFRM
  segment: forearm_l
  description: left lateral forearm
- label: RFRM
  segment: forearm_r
  description: right lateral forearm
- label: L3
  segment: lumbar
  description: spinous process of L3
- label: LLMB
  segment: lumbar
  description: left lumbar, beside the spine at L1
- label: RLMB
  segment: lumbar
  description: right lumbar, beside the spine at L1
- label: LRIB
  segment: thorax_lower
  description: left lower ribs, back, at T12
- label: RRIB
  segment: thorax_lower
  description: right lower ribs, back, at T12
- label: T6
  segment: thorax_middle
  description: spinous process of T6
- label: LMBK
  segment: thorax_middle
  description: left mid-back, beside the spine at T6
- label: RMBK
  segment: thorax_middle
  description: right mid-back, beside the spine at T6
- label: T3
  segment: thorax_upper
  description: spinous process of T3
- label: C4
  segment: neck
  description: spinous process of C4, back of the neck
- label: LNEK
  segment: neck
  description: left side of the neck
- label: RNEK
  segment: neck
  description: right side of the neck
segments:
  pelvis:
    origin: root
    primary: {axis: y, from: RASI, to: LASI}
    secondary: {axis: x, from: {midpoint: [LPSI, RPSI]}, to: {midpoint: [LASI, RASI]}}
  lumbar:
    origin: lumbosacral
    primary: {axis: y, from: RLMB, to: LLMB}
    secondary: {axis: z, from: L3, to: {midpoint: [LLMB, RLMB]}}
  thorax_lower:
    origin: thoracolumbar
    primary: {axis: y, from: RRIB, to: LRIB}
    secondary: {axis: z, from: {midpoint: [LRIB, RRIB]}, to: T10}
  thorax_middle:
    origin: midthoracic
    primary: {axis: y, from: RMBK, to: LMBK}
    secondary: {axis: x, from: T6, to: STRN}
  thorax_upper:
    origin: upperthoracic
    primary: {axis: z, from: T3, to: C7}
    secondary: {axis: x, from: C7, to: CLAV}
  neck:
    origin: cervicothoracic
    primary: {axis: y, from: RNEK, to: LNEK}
    secondary: {axis: x, from: C4, to: {midpoint: [LNEK, RNEK]}}
  head:
    origin: craniovertebral
    primary: {axis: x, from: {midpoint: [LBHD, RBHD]}, to: {midpoint: [LFHD, RFHD]}}
    secondary: {axis: y, from: {midpoint: [RFHD, RBHD]}, to: {midpoint: [LFHD, LBHD]}}
  clavicle_l:
    origin: sternoclavicular_l
    primary: {axis: y, from: sternoclavicular_l, to: LSHO}
    secondary: {axis: x, from: LSHB, to: LSHF}
  upperarm_l:
    origin: shoulder_l
    primary: {axis: z, from: elbow_l, to: shoulder_l}
    secondary: {axis: y, from: LELM, to: LELB}
  forearm_l:
    origin: elbow_l
    primary: {axis: z, from: wrist_l, to: elbow_l}
    secondary: {axis: y, from: {midpoint: [LWRA, LWRB]}, to: LWRF}
  hand_l:
    origin: wrist_l
    primary: {axis: z, from: LFIN, to: wrist_l}
    secondary: {axis: x, from: LWRB, to: LWRA}
  thigh_l:
    origin: hip_l
    primary: {axis: z, from: knee_l, to: hip_l}
    secondary: {axis: y, from: LKNM, to: LKNE}
  shank_l:
    origin: knee_l
    primary: {axis: z, from: ankle_l, to: knee_l}
    secondary: {axis: y, from: LANM, to: LANK}
  foot_l:
    origin: ankle_l
    primary: {axis: x, from: LHEE, to: LTOE}
    secondary: {axis: z, from: {midpoint: [LHEE, LTOE]}, to: ankle_l}
  clavicle_r:
    origin: sternoclavicular_r
    primary: {axis: y, from: RSHO, to: sternoclavicular_r}
    secondary: {axis: x, from: RSHB, to: RSHF}
  upperarm_r:
    origin: shoulder_r
    primary: {axis: z, from: elbow_r, to: shoulder_r}
    secondary: {axis: y, from: RELB, to: RELM}
  forearm_r:
    origin: elbow_r
    primary: {axis: z, from: wrist_r, to: elbow_r}
    secondary: {axis: y, from: RWRF, to: {midpoint: [RWRA, RWRB]}}
  hand_r:
    origin: wrist_r
    primary: {axis: z, from: RFIN, to: wrist_r}
    secondary: {axis: x, from: RWRB, to: RWRA}
  thigh_r:
    origin: hip_r
    primary: {axis: z, from: knee_r, to: hip_r}
    secondary: {axis: y, from: RKNE, to: RKNM}
  shank_r:
    origin: knee_r
    primary: {axis: z, from: ankle_r, to: knee_r}
    secondary: {axis: y, from: RANK, to: RANM}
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
  segment: lumbar
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [-0.151, 0.0, 0.15639], scale: [LASI, RASI]}
- name: thoracolumbar
  parent: lumbosacral
  segment: thorax_lower
  rotation_order: YXZ
  centre: {in_frame: lumbar, offset: [-0.37728, 0.0, 1.05099], scale: [LLMB, RLMB]}
- name: midthoracic
  parent: thoracolumbar
  segment: thorax_middle
  rotation_order: YXZ
  centre: {in_frame: thorax_lower, offset: [0.0, 0.0, 0.55556], scale: [LRIB, RRIB]}
- name: upperthoracic
  parent: midthoracic
  segment: thorax_upper
  rotation_order: YXZ
  centre: {in_frame: thorax_middle, offset: [-0.06201, 0.0, 0.89925], scale: [LMBK, RMBK]}
- name: cervicothoracic
  parent: upperthoracic
  segment: neck
  rotation_order: YXZ
  centre: {in_frame: thorax_upper, offset: [-0.14569, 0.0, 0.5342], scale: [C7, CLAV]}
- name: craniovertebral
  parent: cervicothoracic
  segment: head
  rotation_order: YXZ
  centre: {in_frame: neck, offset: [0.12615, 0.0, 1.11739], scale: [LNEK, RNEK]}
- name: sternoclavicular_l
  parent: upperthoracic
  segment: clavicle_l
  rotation_order: YXZ
  centre: {in_frame: thorax_upper, offset: [0.3788, 0.12286, 0.51478], scale: [C7, CLAV]}
- name: shoulder_l
  parent: sternoclavicular_l
  segment: upperarm_l
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [LSHF, LSHB]}, LSHO]}
- name: elbow_l
  parent: shoulder_l
  segment: forearm_l
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [LELB, LELM]}, LELF]}
- name: wrist_l
  parent: elbow_l
  segment: hand_l
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [LWRA, LWRB]}, LWRF]}
- name: sternoclavicular_r
  parent: upperthoracic
  segment: clavicle_r
  rotation_order: YXZ
  centre: {in_frame: thorax_upper, offset: [0.3788, -0.12286, 0.51478], scale: [C7, CLAV]}
- name: shoulder_r
  parent: sternoclavicular_r
  segment: upperarm_r
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [RSHF, RSHB]}, RSHO]}
- name: elbow_r
  parent: shoulder_r
  segment: forearm_r
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [RELB, RELM]}, RELF]}
- name: wrist_r
  parent: elbow_r
  segment: hand_r
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [RWRA, RWRB]}, RWRF]}
- name: hip_l
  parent: root
  segment: thigh_l
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [0.08629, 0.36957, -0.33975], scale: [LASI, RASI]}
- name: knee_l
  parent: hip_l
  segment: shank_l
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [LKNE, LKNM]}, LKNF]}
- name: ankle_l
  parent: knee_l
  segment: foot_l
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [LANK, LANM]}, LANF]}
- name: hip_r
  parent: root
  segment: thigh_r
  rotation_order: YXZ
  centre: {in_frame: pelvis, offset: [0.08629, -0.36957, -0.33975], scale: [LASI, RASI]}
- name: knee_r
  parent: hip_r
  segment: shank_r
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [RKNE, RKNM]}, RKNF]}
- name: ankle_r
  parent: knee_r
  segment: foot_r
  rotation_order: YXZ
  centre: {midpoint: [{midpoint: [RANK, RANM]}, RANF]}
