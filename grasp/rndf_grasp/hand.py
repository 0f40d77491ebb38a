"""The iiwa + Allegro robot as the planner sees it: link groups by grasp type, hand
pre-shapes, and where the palm holds an object.

Palm frame (``palm_link``): the fingers extend along +z and close towards +x, so +x is the
palm's grasping side; the thumb sits at -z and opposes the fingers from the +y side.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "ARM_JOINTS",
    "FINGER_FIRST_JOINT",
    "FINGER_LINKS",
    "HAND_LINKS",
    "PALM",
    "contact_links",
    "object_offset",
    "preshape",
]

ARM_JOINTS = 7
PALM = "palm_link"
FINGER_LINKS = {
    "index": ("link_0.0", "link_1.0", "link_2.0", "link_3.0", "link_3.0_tip"),
    "middle": ("link_4.0", "link_5.0", "link_6.0", "link_7.0", "link_7.0_tip"),
    "ring": ("link_8.0", "link_9.0", "link_10.0", "link_11.0", "link_11.0_tip"),
    "thumb": ("link_12.0", "link_13.0", "link_14.0", "link_15.0", "link_15.0_tip"),
}
HAND_LINKS = (PALM, *(link for links in FINGER_LINKS.values() for link in links))
FINGER_FIRST_JOINT = {"index": 0, "middle": 4, "ring": 8, "thumb": 12}  # hand joint of each digit's base
# the arm's part of a wrap: the forearm and the flange the hand sits on (a hug of a 20 cm
# object presses the flange, right behind the palm, against it too: as a free link it kept
# out of the object and its wraps held less, or sank 0.4-0.7 mm in where it did not)
FOREARM_LINKS = ("lbr_iiwa_link_5", "lbr_iiwa_link_6", "lbr_iiwa_link_7")


def contact_links(grasp_type: str) -> tuple[str, ...]:
    """L_c: pinch the thumb and index fingertips; power every hand link; wrap the hand, the
    forearm and the flange."""
    if grasp_type == "pinch":
        return ("link_3.0_tip", "link_15.0_tip")
    if grasp_type == "power":
        return HAND_LINKS
    if grasp_type == "wrap":
        return (*FOREARM_LINKS, *HAND_LINKS)
    raise ValueError(f"grasp type {grasp_type!r}: expected pinch, power or wrap")


def preshape(grasp_type: str) -> np.ndarray:
    """(16,) hand joints of the initial pose (joint_0.0 .. joint_15.0), radians: fingers
    half open; for a pinch the index and thumb ready, the middle and ring fingers curled away."""
    finger = np.array([0.0, 0.3, 0.3, 0.3])
    thumb = np.array([1.2, 0.3, 0.3, 0.3])
    if grasp_type == "pinch":
        index, curled = np.array([0.0, 0.5, 0.4, 0.3]), np.array([0.0, 1.5, 1.5, 1.5])
        return np.concatenate([index, curled, curled, np.array([1.3, 0.4, 0.3, 0.4])])
    if grasp_type == "wrap":
        finger = np.array([0.0, 0.15, 0.15, 0.15])
    return np.concatenate([finger, finger, finger, thumb])


def object_offset(grasp_type: str, radius: float) -> np.ndarray:
    """(3,) where the object's centre goes in the palm frame at the initial pose, metres."""
    if grasp_type == "pinch":
        return np.array([0.075, 0.03, 0.05])
    if grasp_type == "wrap":
        return np.array([radius + 0.02, 0.0, 0.02])
    return np.array([radius + 0.015, 0.0, 0.0])
