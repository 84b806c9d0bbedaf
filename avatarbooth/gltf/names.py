"""Names consumers look up (../shared/notes/avatar-formats.md) and the CMU → VRM bone map."""
from __future__ import annotations

from avatarbooth.rig.spec import ARKIT_NAMES, VISEME_NAMES

#: the rig's joint names (MakeHuman's cmu_mb rig) that differ from the CMU motion-capture
#: skeleton's: MakeHuman calls the index finger's first joint `*HandFinger1`, CMU's BVH files
#: (and retargeting tools reading them) call it `*HandIndex1`. The exporter writes CMU names.
RIG_TO_CMU = {"LeftHandFinger1": "LeftHandIndex1", "RightHandFinger1": "RightHandIndex1"}


def cmu_name(rig_joint: str) -> str:
    """The CMU skeleton's name of one of the rig's joints."""
    return RIG_TO_CMU.get(rig_joint, rig_joint)


#: CMU joint → VRM 1.0 humanoid bone (VRMC_vrm humanoid.md). `Neck1` is left unmapped: VRM
#: has one neck bone (parent upperChest) and a head (parent neck); non-humanoid nodes may sit
#: between humanoid bones, so Neck→neck, Neck1 (unmapped), Head→head. LHipJoint/RHipJoint are
#: likewise unmapped nodes between hips and upperLeg. Hands: CMU's FingerBase sits in the palm
#: (a metacarpal, ~4 cm from the wrist on the rig) and is left unmapped; HandIndex1 (the rig
#: calls it HandFinger1, see RIG_TO_CMU; at the knuckles) → *IndexProximal; the thumb → *ThumbMetacarpal (its
#: VRM parent is the hand, as in CMU).
CMU_TO_VRM = {
    "Hips": "hips", "LowerBack": "spine", "Spine": "chest", "Spine1": "upperChest",
    "Neck": "neck", "Head": "head",
    "LeftShoulder": "leftShoulder", "LeftArm": "leftUpperArm", "LeftForeArm": "leftLowerArm",
    "LeftHand": "leftHand", "RightShoulder": "rightShoulder", "RightArm": "rightUpperArm",
    "RightForeArm": "rightLowerArm", "RightHand": "rightHand",
    "LeftUpLeg": "leftUpperLeg", "LeftLeg": "leftLowerLeg", "LeftFoot": "leftFoot", "LeftToeBase": "leftToes",
    "RightUpLeg": "rightUpperLeg", "RightLeg": "rightLowerLeg", "RightFoot": "rightFoot",
    "RightToeBase": "rightToes",
    "LThumb": "leftThumbMetacarpal", "LeftHandIndex1": "leftIndexProximal",
    "RThumb": "rightThumbMetacarpal", "RightHandIndex1": "rightIndexProximal",
}
VRM_REQUIRED_BONES = [
    "hips", "spine", "head", "leftUpperLeg", "leftLowerLeg", "leftFoot", "rightUpperLeg",
    "rightLowerLeg", "rightFoot", "leftUpperArm", "leftLowerArm", "leftHand", "rightUpperArm",
    "rightLowerArm", "rightHand",
]

#: the 15 visemes and 52 ARKit face units, named and ordered as the rig builds them
#: (one list, in avatarbooth.rig.spec, so the exporter and the rig cannot drift apart)
VISEMES = [f"viseme_{v}" for v in VISEME_NAMES]
ARKIT = list(ARKIT_NAMES)
ANIM_NAMES = VISEMES + ARKIT
assert len(ANIM_NAMES) == 67 and len(set(ANIM_NAMES)) == 67


#: VRM expression presets → [(morph name, weight)] (VRMC_vrm expressions.md)
VRM_PRESETS = {
    "aa": [("viseme_aa", 1.0)], "ih": [("viseme_I", 1.0)], "ou": [("viseme_U", 1.0)],
    "ee": [("viseme_E", 1.0)], "oh": [("viseme_O", 1.0)],
    "blink": [("eyeBlinkLeft", 1.0), ("eyeBlinkRight", 1.0)],
    "blinkLeft": [("eyeBlinkLeft", 1.0)], "blinkRight": [("eyeBlinkRight", 1.0)],
    # gaze: the subject's left is +X (VRM yaw > 0 = lookLeft): the left eye turns out, the right in
    "lookUp": [("eyeLookUpLeft", 1.0), ("eyeLookUpRight", 1.0)],
    "lookDown": [("eyeLookDownLeft", 1.0), ("eyeLookDownRight", 1.0)],
    "lookLeft": [("eyeLookOutLeft", 1.0), ("eyeLookInRight", 1.0)],
    "lookRight": [("eyeLookInLeft", 1.0), ("eyeLookOutRight", 1.0)],
    "happy": [("mouthSmileLeft", 1.0), ("mouthSmileRight", 1.0), ("cheekSquintLeft", 0.5),
              ("cheekSquintRight", 0.5), ("eyeSquintLeft", 0.3), ("eyeSquintRight", 0.3)],
    "angry": [("browDownLeft", 1.0), ("browDownRight", 1.0), ("noseSneerLeft", 0.4),
              ("noseSneerRight", 0.4), ("mouthFrownLeft", 0.5), ("mouthFrownRight", 0.5),
              ("eyeSquintLeft", 0.4), ("eyeSquintRight", 0.4)],
    "sad": [("browInnerUp", 1.0), ("mouthFrownLeft", 0.8), ("mouthFrownRight", 0.8),
            ("mouthShrugLower", 0.3), ("eyeSquintLeft", 0.2), ("eyeSquintRight", 0.2)],
    "relaxed": [("mouthSmileLeft", 0.4), ("mouthSmileRight", 0.4), ("eyeBlinkLeft", 0.3),
                ("eyeBlinkRight", 0.3)],
    "surprised": [("eyeWideLeft", 1.0), ("eyeWideRight", 1.0), ("browInnerUp", 0.8),
                  ("browOuterUpLeft", 0.8), ("browOuterUpRight", 0.8), ("jawOpen", 0.4)],
    "neutral": [],
}
#: emotions damp the procedural blink (their binds move the eyelids themselves)
VRM_OVERRIDE_BLINK = {"happy": "blend", "angry": "blend", "sad": "blend", "relaxed": "blend",
                      "surprised": "block"}
VRM_OVERRIDE_MOUTH = {"surprised": "blend"}
