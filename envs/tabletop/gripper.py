"""A free-floating parallel gripper for tabletop scenes: MJCF fragments and geometry.

The gripper is one body on three slide joints (world ``x``, ``y``, ``z``), so ``qpos`` of those
joints *is* the gripper position. Its origin is the grasp point: the centre of a cube held
between the fingers. Two fingers hang from a palm on either side of the grasp point along ``x``;
they are rigid (no finger joints): "closing" is a command (``grip`` > 0.5) that the attachment
rule of :mod:`envs.tabletop.grasp` turns into an active weld when a cube sits between the
fingers. The fingers and palm are real collision geoms, so a gripper swept through a tower pushes
its cubes.

Control: one MuJoCo ``position`` actuator per slide joint (``kp`` and ``kv`` below) tracks the
xyz target of the action; ``gravcomp`` cancels the gripper's own weight, so only a held cube
(0.125 kg) sags it, by ``0.125 * 9.81 / KP`` ~ 0.6 mm.

Geometry in the gripper frame (metres), for cubes of half-size ``CUBE_HALF``:

* palm: box of half-size ``(0.05, 0.03, 0.01)`` whose underside is ``PALM_CLEARANCE`` above the
  top face of a centred cube;
* fingers: boxes of half-size ``(0.005, 0.02, .)`` whose inner faces are ``FINGER_CLEARANCE``
  from the faces of a centred cube, their tips ``TIP_CLEARANCE`` above its bottom face (so a
  cube can be taken off, or put onto, another cube without the fingers touching the lower one).

Example:
    >>> body = gripper_body_mjcf()
    >>> "gripper_x" in body and "finger_left" in body
    True
"""

from __future__ import annotations

__all__ = [
    "CUBE_HALF",
    "FINGER_CLEARANCE",
    "GRIPPER_BODY",
    "GRIPPER_GEOMS",
    "GRIPPER_JOINTS",
    "KP",
    "KV",
    "PALM_CLEARANCE",
    "TIP_CLEARANCE",
    "WORKSPACE_HALF",
    "Z_RANGE",
    "gripper_actuators_mjcf",
    "gripper_body_mjcf",
    "gripper_boxes",
    "weld_mjcf",
]

#: Half-size of the cubes the gripper is made for (5 cm cubes).
CUBE_HALF = 0.025
#: Gap between a finger's inner face and the face of a centred cube.
FINGER_CLEARANCE = 0.012
#: Gap between the palm's underside and the top of a centred cube.
PALM_CLEARANCE = 0.012
#: Height of the finger tips above the bottom face of a centred cube.
TIP_CLEARANCE = 0.013
#: Position-actuator stiffness (N/m) and damping (N s/m) of every slide joint.
KP = 2000.0
KV = 60.0
#: Slide-joint range of ``x`` and ``y`` is +-WORKSPACE_HALF; ``z`` is Z_RANGE.
WORKSPACE_HALF = 0.4
Z_RANGE = (CUBE_HALF - TIP_CLEARANCE + 0.002, 0.5)

GRIPPER_BODY = "gripper"
GRIPPER_JOINTS = ("gripper_x", "gripper_y", "gripper_z")
GRIPPER_GEOMS = ("palm", "finger_left", "finger_right")

_PALM_HALF = (0.05, 0.03, 0.01)
_FINGER_HALF_XY = (0.005, 0.02)


def _fmt(*v: float) -> str:
    return " ".join(f"{x:.6g}" for x in v)


def gripper_boxes() -> dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """The gripper's collision boxes in its frame: ``{geom name: (half-size xyz, centre xyz)}``
    (the palm and the two fingers of ``GRIPPER_GEOMS``), as the MJCF builds them.

    Example:
        >>> sorted(gripper_boxes()) == sorted(GRIPPER_GEOMS)
        True
    """
    palm_z = CUBE_HALF + PALM_CLEARANCE + _PALM_HALF[2]
    top = CUBE_HALF + PALM_CLEARANCE                  # finger root = palm underside
    tip = -CUBE_HALF + TIP_CLEARANCE
    finger_half = (*_FINGER_HALF_XY, (top - tip) / 2)
    finger_x = CUBE_HALF + FINGER_CLEARANCE + _FINGER_HALF_XY[0]
    finger_z = (top + tip) / 2
    return {"palm": (_PALM_HALF, (0.0, 0.0, palm_z)),
            "finger_left": (finger_half, (-finger_x, 0.0, finger_z)),
            "finger_right": (finger_half, (finger_x, 0.0, finger_z))}


def gripper_body_mjcf(*, contype: int = 4, conaffinity: int = 2) -> str:
    """The gripper's ``<body>`` (joints, palm, fingers) for a ``<worldbody>``.

    Args:
        contype, conaffinity: collision bits of the gripper geoms. The defaults touch geoms of
            ``contype`` 2 (the cubes of :mod:`envs.block_stacking`) and nothing else; in
            particular not the table, which the ``z`` joint range keeps the fingers above.

    Returns:
        An MJCF fragment.
    """
    boxes = gripper_boxes()
    (palm_half, (_, _, palm_z)), (finger_half, (finger_x, _, finger_z)) = boxes["palm"], boxes["finger_right"]
    finger_size = _fmt(*finger_half)
    geom = f'contype="{contype}" conaffinity="{conaffinity}" friction="1 0.005 0.0001"'
    lo, hi = Z_RANGE
    return f"""    <body name="{GRIPPER_BODY}" pos="0 0 0" gravcomp="1">
      <joint name="gripper_x" type="slide" axis="1 0 0" range="{-WORKSPACE_HALF} {WORKSPACE_HALF}"
             armature="0.01"/>
      <joint name="gripper_y" type="slide" axis="0 1 0" range="{-WORKSPACE_HALF} {WORKSPACE_HALF}"
             armature="0.01"/>
      <joint name="gripper_z" type="slide" axis="0 0 1" range="{lo:.6g} {hi:.6g}" armature="0.01"/>
      <geom name="palm" type="box" size="{_fmt(*palm_half)}" pos="0 0 {palm_z:.6g}" mass="0.3"
            rgba=".3 .3 .3 1" {geom}/>
      <geom name="finger_left" type="box" size="{finger_size}" pos="{-finger_x:.6g} 0 {finger_z:.6g}"
            mass="0.1" rgba=".4 .4 .4 1" {geom}/>
      <geom name="finger_right" type="box" size="{finger_size}" pos="{finger_x:.6g} 0 {finger_z:.6g}"
            mass="0.1" rgba=".4 .4 .4 1" {geom}/>
    </body>
"""


def gripper_actuators_mjcf() -> str:
    """Three ``position`` actuators (x, y, z targets, in metres) for an ``<actuator>``."""
    lo, hi = Z_RANGE
    ranges = ((-WORKSPACE_HALF, WORKSPACE_HALF),) * 2 + ((lo, hi),)
    return "".join(
        f'    <position name="{j}" joint="{j}" kp="{KP:g}" kv="{KV:g}" ctrlrange="{a:.6g} {b:.6g}"'
        f' ctrllimited="true"/>\n'
        for j, (a, b) in zip(GRIPPER_JOINTS, ranges))


def weld_mjcf(bodies: tuple[str, ...]) -> str:
    """One inactive weld per graspable body, for an ``<equality>``.

    Each weld holds its body at the grasp point with the gripper's orientation (``relpose`` is the
    identity), so activating it snaps a cube that is within the grasp tolerance onto the grasp
    point. Weld ``k`` belongs to ``bodies[k]``; :mod:`envs.tabletop.grasp` relies on that order.
    """
    return "".join(
        f'    <weld name="grasp_{b}" body1="{GRIPPER_BODY}" body2="{b}" relpose="0 0 0 1 0 0 0"'
        f' active="false" solref="0.02 1"/>\n'
        for b in bodies)
