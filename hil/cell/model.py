"""MJCF for the insertion cell: a Panda-kinematics arm holding a square peg over a fixture.

The arm is built from the public Franka Panda modified (Craig) DH table, one body
per joint, with primitive geoms for looks and published link masses for dynamics.
Only the peg, the fixture and the table collide; the arm links are visual.

Frames and units: metres, radians, world z up, table top at z = 0, arm base at the
origin. The TCP site is the centre of the peg's bottom face with its z axis along
the peg, pointing down in the working pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "PANDA_DH",
    "PANDA_Q_MIN",
    "PANDA_Q_MAX",
    "PANDA_QD_MAX",
    "PANDA_TAU_MAX",
    "PANDA_Q_HOME",
    "CellGeometry",
    "build_mjcf",
    "fixture_wall_layout",
]

# (a_{i-1} [m], d_i [m], alpha_{i-1} [rad]) for joints 1..7 and the flange.
PANDA_DH: tuple[tuple[float, float, float], ...] = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
    (0.0, 0.107, 0.0),  # flange
)
PANDA_Q_MIN = np.array([-2.8973, -1.7628, -2.8973, -3.0718, -2.8973, -0.0175, -2.8973])
PANDA_Q_MAX = np.array([2.8973, 1.7628, 2.8973, -0.0698, 2.8973, 3.7525, 2.8973])
PANDA_QD_MAX = np.array([2.1750, 2.1750, 2.1750, 2.1750, 2.6100, 2.6100, 2.6100])  # rad/s
PANDA_TAU_MAX = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])  # N·m
PANDA_Q_HOME = np.array([0.0, 0.1, 0.0, -2.2, 0.0, 2.3, math.pi / 4])
# Published link masses (kg) of links 1..7; the peg's own mass is randomized.
_LINK_MASS = (4.97, 0.646, 3.23, 3.59, 1.23, 1.67, 0.735)
_ARMATURE = (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05)  # reflected rotor inertia, kg·m²


@dataclass(frozen=True)
class CellGeometry:
    """Nominal geometry of peg and fixture (m). Clearance is set per episode."""

    peg_side: float = 0.020
    peg_length: float = 0.060
    hole_depth: float = 0.025
    fixture_half_extent: float = 0.045
    chamfer: float = 0.0012
    fixture_xy: tuple[float, float] = (0.55, 0.0)


def _dh_frame(a: float, d: float, alpha: float) -> tuple[str, str]:
    """Fixed part RotX(alpha)·TransX(a)·TransZ(d) of one modified-DH link as MJCF pos/quat."""
    pos = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
    quat = (math.cos(alpha / 2), math.sin(alpha / 2), 0.0, 0.0)
    return " ".join(f"{v:.6g}" for v in pos), " ".join(f"{v:.6g}" for v in quat)


def fixture_wall_layout(geom: CellGeometry, clearance: float) -> list[tuple[str, tuple, tuple, tuple]]:
    """Boxes that make the fixture with a square hole of side peg_side + clearance.

    Returns (name, pos, half_size, euler_xyz) per box in the fixture frame, whose origin
    is the hole centre on the table and whose z axis is up. Each side has a wall
    (shortened by the chamfer), a top strip, and a 45° box whose upper face is the
    chamfer. The layout depends on clearance, so the env rewrites these each reset.
    """
    w = (geom.peg_side + clearance) / 2
    L = geom.fixture_half_extent
    D = geom.hole_depth
    c = geom.chamfer
    boxes = []
    for sign, axis in ((1, "x"), (-1, "x"), (1, "y"), (-1, "y")):
        span = L if axis == "x" else w  # y walls fill only between the x walls
        wall_half_w = (L - w) / 2
        centre = sign * (w + wall_half_w)
        wall_h = (D - c) / 2
        strip_half_w = (L - w - c) / 2
        strip_centre = sign * (w + c + strip_half_w)
        diamond = c / math.sqrt(2)
        if axis == "x":
            boxes.append((f"wall{axis}{sign:+d}", (centre, 0, wall_h), (wall_half_w, span, wall_h), (0, 0, 0)))
            boxes.append((f"strip{axis}{sign:+d}", (strip_centre, 0, D - c / 2), (strip_half_w, span, c / 2), (0, 0, 0)))
            boxes.append((f"chamf{axis}{sign:+d}", (sign * (w + c), 0, D - c), (diamond, span, diamond), (0, math.pi / 4, 0)))
        else:
            boxes.append((f"wall{axis}{sign:+d}", (0, centre, wall_h), (L, wall_half_w, wall_h), (0, 0, 0)))
            boxes.append((f"strip{axis}{sign:+d}", (0, strip_centre, D - c / 2), (L, strip_half_w, c / 2), (0, 0, 0)))
            boxes.append((f"chamf{axis}{sign:+d}", (0, sign * (w + c), D - c), (L, diamond, diamond), (math.pi / 4, 0, 0)))
    return boxes


def _arm_xml() -> str:
    """Nested bodies link1..link7, the flange, the peg and the TCP site."""
    parts: list[str] = []
    for i, (a, d, alpha) in enumerate(PANDA_DH[:7]):
        pos, quat = _dh_frame(a, d, alpha)
        nxt = PANDA_DH[i + 1]
        npos = _dh_frame(*nxt)[0].split()
        # Visual capsule from this joint towards the next joint origin.
        fromto = f"0 0 0 {npos[0]} {npos[1]} {npos[2]}"
        seg = float(np.linalg.norm([float(v) for v in npos]))
        link_geom = (
            f'<geom type="capsule" fromto="{fromto}" size="0.045" mass="{_LINK_MASS[i]}" class="visual"/>'
            if seg > 1e-6
            else f'<geom type="sphere" size="0.05" mass="{_LINK_MASS[i]}" class="visual"/>'
        )
        parts.append(
            f'<body name="link{i + 1}" pos="{pos}" quat="{quat}" gravcomp="1">'
            f'<joint name="j{i + 1}" range="{PANDA_Q_MIN[i]} {PANDA_Q_MAX[i]}" armature="{_ARMATURE[i]}" '
            f'actuatorfrcrange="{-PANDA_TAU_MAX[i]} {PANDA_TAU_MAX[i]}"/>'
            f"{link_geom}"
        )
    fpos, fquat = _dh_frame(*PANDA_DH[7])
    parts.append(
        f'<body name="peg" pos="{fpos}" quat="{fquat}" gravcomp="1">'
        '<site name="ft" pos="0 0 0" size="0.01" rgba="1 0 0 0"/>'
        '<geom name="flange" type="cylinder" size="0.035 0.008" pos="0 0 0.008" mass="0.2" class="visual"/>'
        '<geom name="peg" type="box" size="{h} {h} {hl}" pos="0 0 {zc}" mass="0.1" rgba="0.85 0.55 0.1 1" '
        'contype="1" conaffinity="1" condim="4" friction="0.5 0.005 0.0001" solmix="1"/>'
        '<site name="tcp" pos="0 0 {zt}" size="0.004" rgba="0 1 0 1"/>'
        '<camera name="wrist" pos="0.06 0 0.0" xyaxes="0 -1 0 -0.785 0 -0.62" fovy="70"/>'
        "</body>"
    )
    parts.append("</body>" * 7)
    return "".join(parts)


def build_mjcf(geom: CellGeometry, *, clearance: float = 0.001, timestep: float = 0.002, n_tasks: int = 6) -> str:
    """The cell's MJCF. The controller rewrites the tendons' coefficients and the actuators' gains."""
    peg_half = geom.peg_side / 2
    arm = _arm_xml().format(h=peg_half, hl=geom.peg_length / 2, zc=0.016 + geom.peg_length / 2,
                            zt=0.016 + geom.peg_length)
    walls = "".join(
        f'<geom name="{n}" type="box" pos="{p[0]:.6g} {p[1]:.6g} {p[2]:.6g}" size="{s[0]:.6g} {s[1]:.6g} {s[2]:.6g}" '
        f'euler="{e[0]:.6g} {e[1]:.6g} {e[2]:.6g}" class="fixture"/>'
        for n, p, s, e in fixture_wall_layout(geom, clearance)
    )
    joint_refs = "".join(f'<joint joint="j{j + 1}" coef="0"/>' for j in range(7))
    tendons = "".join(f'<fixed name="task{k}">{joint_refs}</fixed>' for k in range(n_tasks))
    acts = "".join(f'<position name="imp{k}" tendon="task{k}" kp="1" kv="1"/>' for k in range(n_tasks))
    fx, fy = geom.fixture_xy
    return f"""
<mujoco model="hil_insertion_cell">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" integrator="implicitfast" cone="elliptic" impratio="5"/>
  <visual><quality shadowsize="0"/><global offwidth="256" offheight="256"/></visual>
  <default>
    <joint type="hinge" axis="0 0 1" damping="1.0" actuatorgravcomp="true"/>
    <default class="visual"><geom contype="0" conaffinity="0" rgba="0.92 0.92 0.95 1"/></default>
    <default class="fixture"><geom contype="1" conaffinity="1" condim="4" rgba="0.3 0.35 0.45 1"
      friction="0.5 0.005 0.0001" solmix="1"/></default>
  </default>
  <worldbody>
    <light pos="0.5 -0.3 1.5" dir="0 0.2 -1" castshadow="false"/>
    <light pos="0.5 0.5 1.2" dir="0 -0.3 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="table" type="plane" size="1 1 0.05" rgba="0.55 0.5 0.45 1" contype="1" conaffinity="1"/>
    <camera name="front" pos="{fx + 0.32:.4g} {fy:.4g} 0.22" xyaxes="0 1 0 -0.53 0 0.848" fovy="45"/>
    <body name="base" pos="0 0 0">
      <geom type="cylinder" size="0.08 0.03" pos="0 0 0.03" class="visual"/>
      {arm}
    </body>
    <body name="fixture" pos="{fx} {fy} 0">{walls}</body>
  </worldbody>
  <tendon>{tendons}</tendon>
  <actuator>{acts}</actuator>
  <sensor>
    <force name="wrist_force" site="ft"/>
    <torque name="wrist_torque" site="ft"/>
  </sensor>
</mujoco>
"""
