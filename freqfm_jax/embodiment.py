"""The LIBERO-like embodiment: the shapes every layer agrees on (sim, data, configs).

Kept at the bottom of the package so that `sim` and `data` can share it without importing each
other's internals.
"""
import numpy as np

ACTION_DIM = 7  # [dx, dy, dz, drx, dry, drz, gripper]  (LIBERO's OSC_POSE semantics)
ACTION_LIMIT = 1.0  # actions are normalised to [-1, 1]^7; the controller clips to this box
STATE_DIM = 8  # eef position (3), eef axis-angle (3), two finger joint positions (2)
JOINT_DIM = 7  # arm joint positions

# The six delta-pose dims are smooth trajectories; the gripper is a switch (docs/design.md §2).
SMOOTH_DIMS = np.array([True] * 6 + [False])

# Cameras of pixel observations: LIBERO's agentview and wrist views (sim/render.py's
# DEFAULT_CAMERAS), in that order.
NUM_CAMERAS = 2
WRIST_CAMERA_INDEX = 1  # the wrist view: colour jitter only in training (train/augment.py)

# Object-state tokens: one row per object slot, padded to MAX_OBJECTS.
# Row layout: position (3), quaternion wxyz (4), joint position (1; drawer slide / knob angle,
# 0 for free objects), category one-hot (NUM_OBJECT_CATEGORIES), present flag (1).
MAX_OBJECTS = 12
NUM_OBJECT_CATEGORIES = 16
OBJECT_FEATURES = 3 + 4 + 1 + NUM_OBJECT_CATEGORIES + 1
OBJECT_PRESENT_COLUMN = OBJECT_FEATURES - 1


def object_mask(object_state):
    """[..., MAX_OBJECTS, OBJECT_FEATURES] -> bool [..., MAX_OBJECTS]: which slots hold an object."""
    return object_state[..., OBJECT_PRESENT_COLUMN] > 0.5
