"""The bimanual coffee scene: a table, two Pandas, a spoon on a rest shelf and a cup on a box shelf.

World frame: z up, origin on the table top between the two arm bases, both arms facing +x. The
spoon arm stands at +y (the left hand, as in the paper), the cup arm at -y. One MjModel holds one
workspace; the backends step many copies of it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import mujoco

from mixline.sim import franka

ARMS = ("spoon_arm/", "cup_arm/")
SPOON_BASE = (0.0, 0.3, 0.0)
CUP_BASE = (0.0, -0.3, 0.0)

# Spoon: 15 cm long, 41 g; handle (10 cm) and a flat bowl, long axis = local x, tip at +x.
SPOON_HANDLE_HALF = (0.05, 0.006, 0.003)
SPOON_BOWL_HALF = (0.025, 0.014, 0.003)
SPOON_HANDLE_MASS, SPOON_BOWL_MASS = 0.025, 0.016
SPOON_GRASP_X = -0.02  # grasp point on the handle, spoon frame
SPOON_TIP_X = 0.10
# Spoon rest: a block under the spoon's centre of mass; the handle overhangs its edge so the
# fingers can close around it from above.
SPOON_REST_HALF = (0.03, 0.04, 0.05)
SPOON_POS = (0.45, 0.3, 2 * SPOON_REST_HALF[2] + SPOON_HANDLE_HALF[2])
SPOON_REST_POS = (SPOON_POS[0] + SPOON_REST_HALF[0], SPOON_POS[1], SPOON_REST_HALF[2])

# Cup: open vessel, 9.5 cm tall, 6.4 cm outer / 5.4 cm inner diameter, 0.3 kg (a real mug; the
# reference used 0.98 kg). Walls are 12 boxes around the axis; the origin is the centre of the base.
CUP_OUTER_R, CUP_INNER_R, CUP_HEIGHT = 0.032, 0.027, 0.095
CUP_BOTTOM_HALF = 0.003
CUP_WALLS = 12
CUP_MASS = 0.3
CUP_GRASP_Z = 0.075  # grasp point on the axis, cup frame (high enough that the pitched hand clears the rim)
CUP_SHELF_HALF = (0.06, 0.06, 0.05)
CUP_SHELF_POS = (0.55, -0.3, CUP_SHELF_HALF[2])
CUP_POS = (0.55, -0.3, 2 * CUP_SHELF_HALF[2])

TABLE_HALF = (0.75, 0.8, 0.02)
TABLE_POS = (0.35, 0.0, -TABLE_HALF[2])
TABLE_HEIGHT = 0.75  # floor below the table top

# Default arm poses (7 joints + 2 fingers, fingers open). Spoon arm: gripper pointing straight
# down 15 cm above the handle's grasp point. Cup arm: gripper pitched 60 degrees down, 12 cm back
# along its approach to the cup's side grasp point (a horizontal side grasp at shelf height is
# outside the Panda's workspace; a top grasp would cover the cup's opening).
SPOON_ARM_HOME = (0.0, -0.245, 0.0, -2.559, 0.0, 2.314, 0.785, 0.04, 0.04)
CUP_ARM_HOME = (0.0, -0.232, 0.0, -2.712, 0.0, 3.004, 0.785, 0.04, 0.04)


@dataclass(frozen=True)
class PhysicsOptions:
    """Solver settings. 240 Hz physics with 4 substeps per 60 Hz control step: the finger servos
    and the thin spoon handle need a small step. Newton with pyramidal friction cones: measured in
    tests/test_grasp_physics.py, elliptic cones (impratio 10) let the squeezed 41 g spoon squirt out
    of the pads, while pyramidal cones hold both objects through a 15 cm lift (and are cheaper)."""

    timestep: float = 1.0 / 240.0
    iterations: int = 20
    ls_iterations: int = 10
    cone: str = "pyramidal"
    impratio: float = 10.0
    noslip_iterations: int = 0


def _cup_geoms() -> str:
    wall_t = (CUP_OUTER_R - CUP_INNER_R) / 2
    r_mid = (CUP_OUTER_R + CUP_INNER_R) / 2
    half_w = CUP_OUTER_R * math.tan(math.pi / CUP_WALLS) * 1.05
    half_h = (CUP_HEIGHT - 2 * CUP_BOTTOM_HALF) / 2
    zc = 2 * CUP_BOTTOM_HALF + half_h
    m_bottom = CUP_MASS * 0.2
    m_wall = CUP_MASS * 0.8 / CUP_WALLS
    g = [f'<geom name="cup_bottom" type="cylinder" size="{CUP_OUTER_R} {CUP_BOTTOM_HALF}" '
         f'pos="0 0 {CUP_BOTTOM_HALF}" mass="{m_bottom}" material="cup"/>']
    for k in range(CUP_WALLS):
        a = 2 * math.pi * k / CUP_WALLS
        q = (math.cos(a / 2), 0, 0, math.sin(a / 2))
        g.append(f'<geom name="cup_wall{k}" type="box" size="{wall_t:.5f} {half_w:.5f} {half_h:.5f}" '
                 f'pos="{r_mid * math.cos(a):.5f} {r_mid * math.sin(a):.5f} {zc:.5f}" '
                 f'quat="{franka._fmt(q)}" mass="{m_wall:.5f}" material="cup"/>')
    return "\n".join(g)


def _contact_sensors() -> str:
    """Net contact force between the pairs the tasks reason about (data: found, force xyz)."""
    pairs = []
    for arm, obj in zip(ARMS, ("spoon", "cup")):
        for side in ("left", "right"):
            pairs.append((f"{arm}{side}_{obj}", f'body1="{arm}finger_{side}" body2="{obj}"'))
        pairs.append((f"{arm}table", f'subtree1="{arm}link1" body2="world"'))
        pairs.append((f"{arm}{'cup' if obj == 'spoon' else 'spoon'}",
                      f'subtree1="{arm}link1" body2="{"cup" if obj == "spoon" else "spoon"}"'))
    pairs.append(("arm_arm", f'subtree1="{ARMS[0]}link1" subtree2="{ARMS[1]}link1"'))
    pairs.append(("spoon_cup", 'body1="spoon" body2="cup"'))
    pairs.append(("spoon_world", 'body1="spoon" body2="world"'))
    pairs.append(("cup_world", 'body1="cup" body2="world"'))
    return "\n".join(f'<contact name="contact/{n}" {sel} data="found force" reduce="netforce"/>'
                     for n, sel in pairs)


def contact_sensor_names() -> list[str]:
    return [n for n in (line.split('"')[1] for line in _contact_sensors().splitlines())]


def coffee_scene_xml(physics: PhysicsOptions = PhysicsOptions()) -> str:
    sx, sy, sz = SPOON_POS
    bowl_x = SPOON_HANDLE_HALF[0] + SPOON_BOWL_HALF[0]
    arms = []
    for prefix, base in zip(ARMS, (SPOON_BASE, CUP_BASE)):
        arms.append(franka.panda_body_xml(prefix, base, (1, 0, 0, 0), timestep=physics.timestep))
    actuators = "\n".join(franka.panda_actuator_xml(p) for p in ARMS)
    excludes = "\n".join(franka.panda_exclude_xml(p) for p in ARMS)
    return f"""
<mujoco model="mixline_coffee">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{physics.timestep}" iterations="{physics.iterations}"
          ls_iterations="{physics.ls_iterations}" cone="{physics.cone}" impratio="{physics.impratio}"
          noslip_iterations="{physics.noslip_iterations}" integrator="implicitfast">
    <flag multiccd="enable"/>
  </option>
  <size memory="4M"/>
  <visual><global offwidth="1280" offheight="960"/><quality shadowsize="2048"/>
    <headlight ambient="0.2 0.2 0.2" diffuse="0.25 0.25 0.25" specular="0.1 0.1 0.1"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.32 0.34 0.36" rgb2="0.26 0.28 0.30" \
width="256" height="256"/>
    <texture name="wood" type="2d" builtin="flat" rgb1="0.55 0.40 0.26" width="8" height="8"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <material name="table" texture="wood" rgba="0.62 0.47 0.32 1"/>
    <material name="shelf" rgba="0.35 0.45 0.55 1"/>
    <material name="panda_white" rgba="0.93 0.93 0.93 1" specular="0.3"/>
    <material name="panda_dark" rgba="0.2 0.2 0.2 1"/>
    <material name="panda_pad" rgba="0.1 0.1 0.1 1"/>
    <material name="cup" rgba="0.85 0.2 0.15 1" specular="0.4"/>
    <material name="spoon" rgba="0.75 0.77 0.8 1" specular="0.8" shininess="0.8"/>
  </asset>
  <default><geom contype="1" conaffinity="1" friction="1 0.005 0.0001" solref="0.005 1"/></default>
  <worldbody>
    <light pos="0.4 0 2.0" dir="0 0 -1" directional="true" diffuse="0.7 0.7 0.7" castshadow="true"/>
    <light pos="-1 -1 1.5" dir="1 1 -1" diffuse="0.3 0.3 0.3" castshadow="false"/>
    <camera name="front" pos="1.45 -0.25 0.98" xyaxes="0.212 0.977 0 -0.489 0.106 0.866" fovy="43"/>
    <camera name="top" pos="0.3 0 2.1" xyaxes="0 1 0 -1 0 0" fovy="40"/>
    <camera name="closeup" pos="0.66 -0.05 0.66" xyaxes="0.000 1.000 -0.000 -0.864 0.000 0.504" fovy="30"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 {-TABLE_HEIGHT}" material="floor"/>
    <geom name="table" type="box" size="{franka._fmt(TABLE_HALF)}" pos="{franka._fmt(TABLE_POS)}" material="table"/>
    <geom name="spoon_rest" type="box" size="{franka._fmt(SPOON_REST_HALF)}" pos="{franka._fmt(SPOON_REST_POS)}" \
material="shelf"/>
    <geom name="cup_shelf" type="box" size="{franka._fmt(CUP_SHELF_HALF)}" pos="{franka._fmt(CUP_SHELF_POS)}" \
material="shelf"/>
    {arms[0]}
    {arms[1]}
    <body name="spoon" pos="{sx} {sy} {sz}">
      <freejoint name="spoon"/>
      <geom name="spoon_handle" type="box" size="{franka._fmt(SPOON_HANDLE_HALF)}" mass="{SPOON_HANDLE_MASS}" \
material="spoon" friction="1.2 0.01 0.0001"/>
      <geom name="spoon_bowl" type="box" size="{franka._fmt(SPOON_BOWL_HALF)}" pos="{bowl_x} 0 0" \
mass="{SPOON_BOWL_MASS}" material="spoon"/>
      <site name="spoon_grasp" pos="{SPOON_GRASP_X} 0 0" size="0.005" rgba="0 1 0 1" group="4"/>
      <site name="spoon_tip" pos="{SPOON_TIP_X} 0 0" size="0.005" rgba="0 0 1 1" group="4"/>
    </body>
    <body name="cup" pos="{franka._fmt(CUP_POS)}">
      <freejoint name="cup"/>
      {_cup_geoms()}
      <site name="cup_grasp" pos="0 0 {CUP_GRASP_Z}" size="0.005" rgba="0 1 0 1" group="4"/>
      <site name="cup_rim" pos="0 0 {CUP_HEIGHT}" size="0.005" rgba="0 0 1 1" group="4"/>
    </body>
  </worldbody>
  <contact>
    {excludes}
  </contact>
  <actuator>
    {actuators}
  </actuator>
  <sensor>
    {_contact_sensors()}
  </sensor>
</mujoco>
"""


def build_coffee_model(physics: PhysicsOptions = PhysicsOptions()) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(coffee_scene_xml(physics))
