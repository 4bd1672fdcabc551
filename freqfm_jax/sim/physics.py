"""Physics settings and the world-frame contract, in one place (docs/design.md §5, §9).

Why each setting has its value, with the figures: docs/decisions.md, Physics.

World frame: z up, the floor at z = 0, the table top surface at z = TABLE_HEIGHT, centred at
TABLE_CENTER (xy); +x points away from the robot (the robot base sits behind the table at
x = TABLE_CENTER[0] + ROBOT_BASE_X_OFFSET, like LIBERO's "main_table" layout), +y to the robot's left.
"""
# --- World contract (shared with scenes.py / layouts.py) ---------------------------------------
TABLE_HEIGHT = 0.9  # m, world z of the table top surface (LIBERO's main table offset)
TABLE_CENTER = (0.0, 0.0)  # m, world xy of the table-top centre
TABLE_HALF_SIZE = (0.5, 0.6, 0.025)  # m, half extents (x, y, thickness) of the default table top
ROBOT_BASE_X_OFFSET = -0.66  # m, robot base x relative to TABLE_CENTER (LIBERO's main_table)
# The base link origin sits this far above the table top (a visual pedestal under it reaches the
# floor); at LIBERO's home pose the TCP is then ~0.25 m above the table, 0.21 m behind its centre.
ROBOT_BASE_Z_OFFSET = 0.0
ROBOT_BASE_POS = (TABLE_CENTER[0] + ROBOT_BASE_X_OFFSET, TABLE_CENTER[1],
                  TABLE_HEIGHT + ROBOT_BASE_Z_OFFSET)

# --- Simulation rates --------------------------------------------------------------------------
# The longest step at which the scripted grasps hold: the env's cost is its substeps, and a
# longer step lets the pads sink through thin walls (docs/decisions.md, Physics).
TIMESTEP = 0.01  # s, physics step
CONTROL_HZ = 20.0  # LIBERO's control frequency
SUBSTEPS = int(round(1.0 / (CONTROL_HZ * TIMESTEP)))  # physics steps per control step (5)
CONTROL_DT = SUBSTEPS * TIMESTEP  # s, 0.05

# --- Solver ------------------------------------------------------------------------------------
INTEGRATOR = "implicitfast"  # implicit in the actuators' damping: stable with stiff servos
SOLVER = "Newton"  # CG at these few iterations does not hold a grasp
SOLVER_ITERATIONS = 5  # Newton converges fast; fewer iterations drop the bowl grasps
# Under a GPU vmap every env runs every line-search iteration, so few is fast; at 2 random actions
# diverge envs and fling objects (tests/test_stability.py), at 3 they do not.
LS_ITERATIONS = 3
CONE = "pyramidal"  # MJX supports pyramidal and elliptic; pyramidal is cheaper
GRAVITY = (0.0, 0.0, -9.81)


def option_xml() -> str:
    """The <option> element every composed world uses."""
    g = " ".join(f"{v:g}" for v in GRAVITY)
    return (f'<option timestep="{TIMESTEP:g}" integrator="{INTEGRATOR}" solver="{SOLVER}" '
            f'iterations="{SOLVER_ITERATIONS}" ls_iterations="{LS_ITERATIONS}" cone="{CONE}" '
            f'gravity="{g}"/>')


__all__ = [n for n in dir() if n.isupper()] + ["option_xml"]
