"""What the template rig is made of (paper §4): the MakeHuman data it reads (hm08 vertex ranges,
the B0 macro, the face identity target pairs, the body targets), the animation shapes it
builds (the visemes' ARKit recipes), the CMU joints, the 68 landmark vertices, texture sizes and
the rig version. Every module of the builder reads these; none of them computes anything.
"""
from __future__ import annotations


MPFB = "anny/data/mpfb2/"
FACEUNITS = "anny/data/faceunits01/targets/faceunits/"
DM = 0.1  # metres per MakeHuman unit (decimetre)

#: hm08 vertex ranges (inclusive), verified against mesh_metadata/basemesh_vertex_groups.json
BODY = (0, 13379)
TONGUE = (13380, 13605)
EYE_L_HELPER = (14598, 14669)
EYE_R_HELPER = (14670, 14741)
TEETH = (14992, 15127)

#: the B0 macro (paper §4.4: a slim male of 2.00 m)
B0_MACRO = dict(gender=1.0, age=0.5, muscle=0.5, weight=0.0, height=0.6864)

#: face identity shapes (paper §4.2): name -> (decr targets, incr targets); w=0 decr, w=1 incr
FACE_PAIRS: list[tuple[str, list[str], list[str]]] = [
    ("head_scale_horiz", ["head/head-scale-horiz-decr"], ["head/head-scale-horiz-incr"]),
    ("head_scale_vert", ["head/head-scale-vert-decr"], ["head/head-scale-vert-incr"]),
    ("head_fat", ["head/head-fat-decr"], ["head/head-fat-incr"]),
    ("chin_height", ["chin/chin-height-decr"], ["chin/chin-height-incr"]),
    ("chin_bones", ["chin/chin-bones-decr"], ["chin/chin-bones-incr"]),
    ("eyes_spacing", ["eyes/l-eye-trans-in", "eyes/r-eye-trans-in"],
     ["eyes/l-eye-trans-out", "eyes/r-eye-trans-out"]),
    ("eyes_height", ["eyes/l-eye-trans-down", "eyes/r-eye-trans-down"],
     ["eyes/l-eye-trans-up", "eyes/r-eye-trans-up"]),
    ("eyes_scale", ["eyes/l-eye-scale-decr", "eyes/r-eye-scale-decr"],
     ["eyes/l-eye-scale-incr", "eyes/r-eye-scale-incr"]),
    ("eyebrows_height", ["eyebrows/eyebrows-trans-down"], ["eyebrows/eyebrows-trans-up"]),
    ("nose_width", ["nose/nose-scale-horiz-decr"], ["nose/nose-scale-horiz-incr"]),
    ("nose_length", ["nose/nose-scale-vert-decr"], ["nose/nose-scale-vert-incr"]),
    ("nose_height", ["nose/nose-trans-down"], ["nose/nose-trans-up"]),
    ("mouth_width", ["mouth/mouth-scale-horiz-decr"], ["mouth/mouth-scale-horiz-incr"]),
    ("mouth_height", ["mouth/mouth-trans-down"], ["mouth/mouth-trans-up"]),
]
#: head_size: uniform head scale about the neck, s(w) = HEAD_SCALE_MID + HEAD_SCALE_SPAN (w - 0.5)
HEAD_SCALE_MID = 1.0
HEAD_SCALE_SPAN = 1.0

BODY_NAMES = ["torso_upper", "torso_middle", "torso_lower", "female"]
BODY_TARGETS = {
    "torso_upper": "torso/measure-bust-circ-incr",
    "torso_middle": "torso/measure-waist-circ-incr",
    "torso_lower": "torso/measure-hips-circ-incr",
}

VISEME_NAMES = ["sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "I", "O", "U"]
#: viseme recipes (notes/rig-data.md); "X*" = XLeft and XRight
VISEME_RECIPES: dict[str, dict[str, float]] = {
    "sil": {},
    "PP": {"jawOpen": .10, "mouthClose": .10, "mouthPress*": .5, "mouthRollUpper": .15, "mouthRollLower": .15},
    "FF": {"jawOpen": .12, "mouthRollLower": .55, "mouthUpperUp*": .25},
    # TH: the tongue tip between the teeth (tongueOut .35 left it behind the lower teeth, and TH
    # looked like DD; .8 lays it over the lower lip)
    "TH": {"jawOpen": .15, "tongueOut": .7, "mouthLowerDown*": .1},
    "DD": {"jawOpen": .22, "mouthStretch*": .15, "mouthUpperUp*": .1, "mouthLowerDown*": .1},
    "kk": {"jawOpen": .28, "mouthStretch*": .25, "mouthLowerDown*": .1},
    "CH": {"jawOpen": .15, "mouthFunnel": .45, "mouthPucker": .15, "mouthUpperUp*": .3, "mouthLowerDown*": .3},
    "SS": {"jawOpen": .06, "mouthStretch*": .35, "mouthSmile*": .15, "mouthUpperUp*": .2, "mouthLowerDown*": .2},
    "nn": {"jawOpen": .18, "mouthStretch*": .12, "mouthUpperUp*": .1},
    "RR": {"jawOpen": .15, "mouthFunnel": .35, "mouthPucker": .3, "mouthUpperUp*": .15},
    "aa": {"jawOpen": .60, "mouthLowerDown*": .25, "mouthStretch*": .1},
    "E": {"jawOpen": .35, "mouthStretch*": .35, "mouthSmile*": .2, "mouthUpperUp*": .15, "mouthLowerDown*": .2},
    "I": {"jawOpen": .22, "mouthStretch*": .45, "mouthSmile*": .35, "mouthUpperUp*": .1, "mouthLowerDown*": .1},
    "O": {"jawOpen": .40, "mouthFunnel": .65, "mouthPucker": .25},
    "U": {"jawOpen": .15, "mouthPucker": .85, "mouthFunnel": .35},
}
ARKIT_NAMES = [
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight",
    "tongueOut",
]

JOINT_NAMES = [
    "Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandFinger1", "LThumb",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightFingerBase", "RightHandFinger1", "RThumb",
    "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase",
    "RHipJoint", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase",
]

#: 68 iBUG landmarks -> hm08 vertices (0-based iBUG order); reviewed on the preview overlay
LANDMARKS_HM08 = [
    194, 5178, 5152, 736, 5240, 892, 743, 746, 780, 7466, 7463, 7594, 11849, 7456, 11766, 11790, 6970,
    5262, 232, 222, 205, 209, 6984, 6980, 6996, 7005, 11870,
    132, 131, 201, 5054, 325, 353, 343, 7114, 7087,
    24, 0, 1073, 1078, 47, 41,
    7770, 7765, 6784, 6808, 6825, 6831,
    425, 410, 409, 455, 7169, 7170, 7185, 7166, 7235, 492, 480, 406,
    430, 470, 474, 7226, 7190, 7265, 523, 518,
]

FACE_TEX = 1024
BODY_TEX = 2048
EYE_UV_SHRINK = 0.82  # eyeball UVs are the projection scaled toward the eye centre (§4.1)
EYE_LAT, EYE_LON = 16, 24
VERSION = "1.0.0"
