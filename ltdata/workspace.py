"""The Language-Table board and workspace (metres, robot base frame). One place for these numbers:
the simulator, the synthetic data and the robot runner's safety clamp all read them here."""

# Commanded effector targets are clipped to this box (X_MIN..X_MAX, Y_MIN..Y_MAX in the public environment's
# language_table/environments/constants.py, google-research/language-table).
TARGET_X = (0.15, 0.6)
TARGET_Y = (-0.3048, 0.3048)
# The visual board: 0.4572 m (x) by 0.6096 m (y), centred at (0.35, 0).
BOARD_CENTER = (0.35, 0.0)
BOARD_SIZE = (0.4572, 0.6096)
# Where resets place the effector and the blocks (the board inset by 0.08 m); the simulator keeps its
# relative, block-to-block-relative and separate task targets strictly inside it, as the public env.
RESET_X = (0.23, 0.52)
RESET_Y = (-0.2248, 0.2248)
