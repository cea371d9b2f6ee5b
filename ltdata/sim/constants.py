"""Every number of the Language-Table simulator in one place (FACTS.md section 3).

Workspace and reset boxes live in `ltdata.workspace`; this module holds physics, blocks, camera
and task thresholds. Directions use the board convention: "up" is -x (towards the robot base),
"left" is -y.
"""

from __future__ import annotations

import math

# --- physics -------------------------------------------------------------------------------
TIME_STEP = 1.0 / 240.0
GRAVITY = -9.8
# Control rate -> physics substeps per control step.
SUBSTEPS = {10.0: 24, 5.0: 48}
DEFAULT_CONTROL_RATE_HZ = 10.0
ACTION_LIMIT = 0.1  # each action component lies in [-0.1, 0.1] metres

# --- arm and end effector --------------------------------------------------------------------
ARM_URDF = "xarm/xarm6_robot_white.urdf"
PLANE_URDF = "plane.urdf"
PLANE_Z = -0.001
ARM_TIP_LINK = 6
ARM_JOINTS = 6
EFFECTOR_HEIGHT = 0.145  # IK target z of link 6
JOINT_FORCE = 1200.0
EFFECTOR_RADIUS = 0.0127
EFFECTOR_LENGTH = 0.135
EFFECTOR_FRICTION = 1.0
EFFECTOR_RGBA = (0.85, 0.85, 0.85, 1.0)
# The tip points straight down: Euler (pi, 0, 0).
EFFECTOR_DOWN_EULER = (math.pi, 0.0, 0.0)

# --- board (visual only) ---------------------------------------------------------------------
BOARD_THICKNESS = 0.002
BOARD_RGBA = (0.62, 0.55, 0.45, 1.0)

# --- blocks ----------------------------------------------------------------------------------
BLOCK_MASS = 0.01
BLOCK_FRICTION = 0.5
BLOCK_HEIGHT = 0.0381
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
PARK_XY = (5.0, 5.0)  # where blocks that are not in play wait (far off the board)

# --- reset -----------------------------------------------------------------------------------
# Reset keeps block centres > 0.0175 m + one nominal 4 cm footprint apart; every footprint fits in
# a circle of BLOCK_MAX_RADIUS (checked in blocks.py), so blocks never start interpenetrating.
MIN_BLOCK_SEPARATION = 0.0175
BLOCK_NOMINAL_SIZE = 0.04
MIN_BLOCK_CENTRE_DISTANCE = MIN_BLOCK_SEPARATION + BLOCK_NOMINAL_SIZE
BLOCK_MAX_RADIUS = MIN_BLOCK_CENTRE_DISTANCE / 2
MIN_EFFECTOR_CLEARANCE = 0.06
SETTLE_SUBSTEPS = 24
MAX_RESET_TRIES = 1000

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
RELATIVE_MAGNITUDE = 0.15
RELATIVE_FAR_MAGNITUDE = 0.25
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
DEFAULT_MAX_STEPS = 200
