"""The OpenXR hand: its 26 joints (XrHandJointEXT order), their indices and the finger chains.

Every index into a ``(26, ...)`` hand array in MirrorLimb is one of these names (the codecs
deliver OpenXR order; a WebXR hand of 25 joints is converted at the codec). The indices are
derived from :data:`OPENXR_JOINT_NAMES`, so the table is the single source.
"""

from __future__ import annotations

#: OpenXR XrHandJointEXT order (26 joints).
OPENXR_JOINT_NAMES: tuple[str, ...] = (
    "Palm", "Wrist",
    "ThumbMetacarpal", "ThumbProximal", "ThumbDistal", "ThumbTip",
    "IndexMetacarpal", "IndexProximal", "IndexIntermediate", "IndexDistal", "IndexTip",
    "MiddleMetacarpal", "MiddleProximal", "MiddleIntermediate", "MiddleDistal", "MiddleTip",
    "RingMetacarpal", "RingProximal", "RingIntermediate", "RingDistal", "RingTip",
    "LittleMetacarpal", "LittleProximal", "LittleIntermediate", "LittleDistal", "LittleTip",
)  # fmt: skip
NUM_JOINTS = len(OPENXR_JOINT_NAMES)

_INDEX = {name: i for i, name in enumerate(OPENXR_JOINT_NAMES)}

PALM = _INDEX["Palm"]
WRIST = _INDEX["Wrist"]
THUMB_TIP = _INDEX["ThumbTip"]
INDEX_TIP = _INDEX["IndexTip"]
MIDDLE_METACARPAL = _INDEX["MiddleMetacarpal"]
MIDDLE_PROXIMAL = _INDEX["MiddleProximal"]
MIDDLE_TIP = _INDEX["MiddleTip"]
RING_TIP = _INDEX["RingTip"]
LITTLE_TIP = _INDEX["LittleTip"]

#: Finger names, thumb first: the order of :data:`FINGER_CHAINS` and :data:`FINGER_TIPS`.
FINGERS: tuple[str, ...] = ("thumb", "index", "middle", "ring", "little")


def _chain(finger: str, bones: tuple[str, ...]) -> tuple[int, ...]:
    return (WRIST, *(_INDEX[finger.capitalize() + bone] for bone in bones))


_THUMB_BONES = ("Metacarpal", "Proximal", "Distal", "Tip")
_FINGER_BONES = ("Metacarpal", "Proximal", "Intermediate", "Distal", "Tip")

#: Joint indices of each finger from the wrist to the tip (thumb: wrist, metacarpal, proximal,
#: distal, tip; the others also have an intermediate joint).
THUMB_CHAIN = _chain("thumb", _THUMB_BONES)
INDEX_CHAIN = _chain("index", _FINGER_BONES)
MIDDLE_CHAIN = _chain("middle", _FINGER_BONES)
RING_CHAIN = _chain("ring", _FINGER_BONES)
LITTLE_CHAIN = _chain("little", _FINGER_BONES)
FINGER_CHAINS: tuple[tuple[int, ...], ...] = (
    THUMB_CHAIN,
    INDEX_CHAIN,
    MIDDLE_CHAIN,
    RING_CHAIN,
    LITTLE_CHAIN,
)
#: Tip joint of each finger, in :data:`FINGERS` order.
FINGER_TIPS: tuple[int, ...] = tuple(c[-1] for c in FINGER_CHAINS)
#: Flexion angles per hand (one per inner joint of a chain): 3 for the thumb, 4 per finger.
NUM_FLEXION_ANGLES = sum(len(c) - 2 for c in FINGER_CHAINS)
