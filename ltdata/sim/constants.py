"""Every number of the Language-Table simulator in one place.

Workspace and reset boxes live in `ltdata.workspace`; this module holds physics, blocks, camera
and task thresholds. Directions use the board convention: "up" is -x (towards the robot base),
"left" is -y. The values are the public environment's (google-research/language-table: chiefly
language_table/environments/constants.py, language_table.py, blocks.py and utils/xarm_sim_robot.py), read
from its source and checked side by side by `benchmarks/sim_parity.py`.
"""

from __future__ import annotations

import math

# --- physics -------------------------------------------------------------------------------
TIME_STEP = 1.0 / 240.0
GRAVITY = -9.8
# Control rate -> physics substeps per control step.
SUBSTEPS = {10.0: 24, 5.0: 48}
DEFAULT_CONTROL_RATE_HZ = 10.0


def lead_in_substeps(control_rate_hz: float) -> int:
    """Substeps between a reset and the first command: half a control period. Oracle collection records
    them (its ticks then sit on whole control periods of the host clock, after the first frames) and the
    evaluator waits as long, so a policy starts from the very state its demonstrations start from."""
    return SUBSTEPS[float(control_rate_hz)] // 2


ACTION_LIMIT = 0.1  # the action space: each component in [-0.1, 0.1] metres
ENV_MODES = ("parity", "ltdata")  # parity: as the public env (reward 100, actions not clipped)
GOAL_REWARD = {"parity": 100.0, "ltdata": 1.0}

# --- arm and end effector --------------------------------------------------------------------
ARM_URDF = "xarm/xarm6_robot_white.urdf"
PLANE_URDF = "plane.urdf"
PLANE_Z = -0.001
ARM_TIP_LINK = 6
ARM_JOINTS = 6
EFFECTOR_HEIGHT = 0.145  # IK target z of link 6
JOINT_FORCE = 1200.0
# The arm starts every world here (the public env's pose for target (0.3, -0.2, 0.145)).
INITIAL_JOINT_POSITIONS = (-0.5875016909413221, 0.15985553866983415, -0.4992862770497537,
                           0.0017427885915130214, 0.33927183830553914, -3.7249551487437524)
# IK as the public env: null-space IK with these limits, rest poses (0, 0, current joints 3-6).
IK_ITERATIONS = 100
IK_RESIDUAL = 1e-10
IK_JOINT_LIMIT = 17.0
# Link 6 points straight down: the rotation vector (0, pi, 0), as a quaternion (x, y, z, w).
EFFECTOR_DOWN_QUATERNION = (0.0, 1.0, 0.0, 0.0)
# The end effector: a head (a 10 mm x 30 mm cylinder) fixed at link 6 and, 0.029 m further along
# link 6's axis, the pushing cylinder; each 0.1 kg, inertia scaled x3, fixed by a 1000 N constraint.
EFFECTOR_RADIUS = 0.0127
EFFECTOR_LENGTH = 0.135
EFFECTOR_HEAD_RADIUS = 0.005
EFFECTOR_HEAD_LENGTH = 0.03
EFFECTOR_TIP_OFFSET = 0.029
EFFECTOR_LINK_MASS = 0.1
EFFECTOR_FRICTION = 1.0
ROLLING_FRICTION = 0.0001  # effector and blocks
EFFECTOR_INERTIA_SCALE = 3.0
EFFECTOR_CONSTRAINT_FORCE = 1000.0
EFFECTOR_HEAD_RGBA = (0.2, 0.2, 0.2, 1.0)
EFFECTOR_RGBA = (0.5, 0.5, 0.5, 1.0)
HEAD_SEGMENTS = 64  # the head's polygon
CYLINDER_HULL_SEGMENTS = 32  # PyBullet's URDF importer makes a cylinder collision a 32-gon hull

# --- board (visual only) ---------------------------------------------------------------------
BOARD_RGBA = (0.2, 0.2, 0.2, 1.0)

# --- blocks ----------------------------------------------------------------------------------
BLOCK_MASS = 0.01
BLOCK_FRICTION = 0.5
BLOCK_HEIGHT = 0.0381  # block origins (and centres of mass) sit at the middle of the bottom face
# Every block's top and bottom edges are rounded: (inset from the outline, height) of the rings.
BLOCK_BEVEL = ((0.0022, 0.0), (0.00066, 0.0006), (0.0, 0.00203))
COLOURS: dict[str, tuple[float, float, float, float]] = {
    "red": (1.0, 0.4, 0.4, 1.0),
    "blue": (0.4, 0.4, 1.0, 1.0),
    "green": (0.4, 1.0, 0.4, 1.0),
    "yellow": (1.0, 1.0, 0.4, 1.0),
}
SIM_SHAPES = ("moon", "cube", "star", "pentagon")
# All 16 simulator blocks: every colour with every sim shape.
BLOCKS_16 = tuple(f"{c}_{s}" for c in COLOURS for s in SIM_SHAPES)
BLOCK_SETS: dict[str, tuple[str, ...]] = {
    "BLOCK_4": ("red_moon", "blue_cube", "green_star", "yellow_pentagon"),
    "BLOCK_8": ("red_moon", "red_pentagon", "blue_moon", "blue_cube",
                "green_cube", "green_star", "yellow_star", "yellow_pentagon"),
    # The paper's real-world blocks.
    "REAL_8": ("red_star", "red_circle", "green_star", "green_circle",
               "blue_cube", "blue_triangle", "yellow_heart", "yellow_hexagon"),
}
# "RANDOM_<k>" block sets draw k of BLOCKS_16 at every reset.
RANDOM_SET_PREFIX = "RANDOM_"
PARK_XY = (5.0, 5.0)  # where blocks that are not in play wait (far off the board), 0.1 m apart

# --- reset (as the public env) ---------------------------------------------------------------
# Block centres are drawn > MIN_BLOCK_SEPARATION apart and > MIN_EFFECTOR_CLEARANCE from the
# effector target, then physics settles them: blocks touch, the closest pair sits ~4 cm apart.
MIN_BLOCK_SEPARATION = 0.0175
MIN_EFFECTOR_CLEARANCE = 0.06
PLACE_TRIES = 20  # candidate poses per block before the whole layout is drawn again
PARK_SUBSTEPS = 100  # blocks away, the world settles
ARM_SUBSTEPS = 100  # the arm drives to its start
SETTLE_SUBSTEPS = 200  # blocks placed, physics settles them
MAX_RESET_TRIES = 1000
# Relative and block-to-block-relative targets must lie strictly inside the reset box: a draw
# outside it is drawn again, TASK_TRIES times, before the layout is refused (separate: at once).
TASK_TRIES = 100
BLOCK2BLOCK_TRIES = 10  # draws for two blocks (block2block) / a block and the target (point2block) >= 0.06 apart

# --- camera ----------------------------------------------------------------------------------
CAMERA_POSITION = (0.75, 0.0, 0.5)
CAMERA_EULER = (math.pi / 5, math.pi, -math.pi / 2)
CAMERA_FOCAL_PX = 256.96
IMAGE_HEIGHT = 180
IMAGE_WIDTH = 320
CAMERA_NEAR = 0.01
CAMERA_FAR = 10.0
# The fast renderer draws the arm's visual meshes with vertices merged on a grid of this size
# (a 180x320 pixel spans ~2.5 mm on the board): ~35 % fewer triangles, ~50 dB against the full mesh.
ARM_RENDER_GRID_M = 0.002
VIDEO_SCALE = 2  # `render()` frames are this many times the observation size

# --- tasks (metres, xy distances between block centres) -------------------------------------
BLOCK2BLOCK_START_MIN = 0.06
BLOCK2BLOCK_SUCCESS = 0.05
ABSOLUTE_SUCCESS = 0.115
ABSOLUTE_CENTER_SUCCESS = 0.1
# block2relativelocation moves "near" or "far"; both are drawn with equal odds before the bounds
# test, which refuses far moves more often (about 29 % of the tasks posed are far).
RELATIVE_MAGNITUDES = {"near": 0.15, "far": 0.25}
RELATIVE_SUCCESS = 0.1
SIDE_CARDINAL_OFFSET = 0.08
SIDE_DIAGONAL_OFFSET = 0.04  # (+-0.04, +-0.04), not normalised
SIDE_SEGMENT = (0.5, 1.1)  # candidate points along this multiple of the offset
SIDE_POINTS = 10
SIDE_SUCCESS = 0.04
SIDE_MAX_DRAG = 0.05  # the anchor block may move at most this far from its reset position
SEPARATE_NEIGHBOUR = 0.08
SEPARATE_DISTANCE = 0.1
SEPARATE_SUCCESS = 0.025
POINT2BLOCK_SUCCESS = 0.05

ABSOLUTE_LOCATIONS: dict[str, tuple[float, float]] = {
    "top": (0.125, 0.0),
    "top_left": (0.125, -0.3048),
    "top_right": (0.125, 0.3048),
    "center": (0.35, 0.0),
    "center_left": (0.35, -0.3048),
    "center_right": (0.35, 0.3048),
    "bottom": (0.575, 0.0),
    "bottom_left": (0.575, -0.3048),
    "bottom_right": (0.575, 0.3048),
}
_D = 1.0 / math.sqrt(2.0)
DIRECTIONS: dict[str, tuple[float, float]] = {
    "up": (-1.0, 0.0),
    "down": (1.0, 0.0),
    "left": (0.0, -1.0),
    "right": (0.0, 1.0),
    "up_left": (-_D, -_D),
    "up_right": (-_D, _D),
    "down_left": (_D, -_D),
    "down_right": (_D, _D),
}
# Sides of an anchor block for block2blockrelativelocation: offset from the anchor.
SIDE_OFFSETS: dict[str, tuple[float, float]] = {
    "top": (-SIDE_CARDINAL_OFFSET, 0.0),
    "bottom": (SIDE_CARDINAL_OFFSET, 0.0),
    "left": (0.0, -SIDE_CARDINAL_OFFSET),
    "right": (0.0, SIDE_CARDINAL_OFFSET),
    "top_left": (-SIDE_DIAGONAL_OFFSET, -SIDE_DIAGONAL_OFFSET),
    "top_right": (-SIDE_DIAGONAL_OFFSET, SIDE_DIAGONAL_OFFSET),
    "bottom_left": (SIDE_DIAGONAL_OFFSET, -SIDE_DIAGONAL_OFFSET),
    "bottom_right": (SIDE_DIAGONAL_OFFSET, SIDE_DIAGONAL_OFFSET),
}

# --- evaluation protocol ---------------------------------------------------------------------
BENCHMARK_FAMILIES = ("block2block", "block2absolutelocation", "block2relativelocation",
                      "block2blockrelativelocation", "separate")
EXTRA_FAMILIES = ("point2block",)
DEFAULT_EPISODES = 50
# The public eval loop stops after `steps > 200`: an episode gets 201 steps.
DEFAULT_MAX_STEPS = 201
