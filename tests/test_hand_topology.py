"""The OpenXR hand topology: indices agree with the joint-name table."""

from __future__ import annotations

from mirrorlimb.wire import hand_topology as ht


def test_indices_name_the_right_joints() -> None:
    names = ht.OPENXR_JOINT_NAMES
    assert ht.NUM_JOINTS == len(names) == 26
    assert (names[ht.PALM], names[ht.WRIST]) == ("Palm", "Wrist")
    tips = (ht.THUMB_TIP, ht.INDEX_TIP, ht.MIDDLE_TIP, ht.RING_TIP, ht.LITTLE_TIP)
    assert [names[i] for i in tips] == [f.capitalize() + "Tip" for f in ht.FINGERS]
    assert ht.FINGER_TIPS == tips == (5, 10, 15, 20, 25)


def test_chains_run_from_the_wrist_through_each_finger() -> None:
    assert ht.FINGER_CHAINS == (
        ht.THUMB_CHAIN,
        ht.INDEX_CHAIN,
        ht.MIDDLE_CHAIN,
        ht.RING_CHAIN,
        ht.LITTLE_CHAIN,
    )
    assert ht.THUMB_CHAIN == (1, 2, 3, 4, 5)
    assert ht.LITTLE_CHAIN == (1, 21, 22, 23, 24, 25)
    for finger, chain in zip(ht.FINGERS, ht.FINGER_CHAINS, strict=True):
        assert chain[0] == ht.WRIST
        inner = [ht.OPENXR_JOINT_NAMES[i] for i in chain[1:]]
        assert all(n.startswith(finger.capitalize()) for n in inner)
        assert list(chain[1:]) == list(range(chain[1], chain[-1] + 1))
    # every joint but the palm and the wrist is on exactly one chain
    on_chains = sorted(i for c in ht.FINGER_CHAINS for i in c[1:])
    assert on_chains == list(range(2, 26))
    assert ht.NUM_FLEXION_ANGLES == 19
    assert (ht.MIDDLE_METACARPAL, ht.MIDDLE_PROXIMAL) == (11, 12)
