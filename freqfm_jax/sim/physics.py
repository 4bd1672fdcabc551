"""Physics settings and the world-frame contract, in one place (DESIGN.md sections 5 and 9).

World frame: z up, the floor at z = 0, the table top surface at z = TABLE_HEIGHT, centred at
TABLE_CENTER (xy); +x points away from the robot (the robot base sits behind the table at
x = TABLE_CENTER[0] + ROBOT_BASE_X_OFFSET, like LIBERO's "main_table" layout), +y to the robot's left.
"""
# --- World contract (shared with scenes.py / tasks.py) ---------------------------------------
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
TIMESTEP = 0.01  # s, physics step (5 ms until 2026-12-13; see the Solver notes)
CONTROL_HZ = 20.0  # LIBERO's control frequency
SUBSTEPS = int(round(1.0 / (CONTROL_HZ * TIMESTEP)))  # physics steps per control step (5)
CONTROL_DT = SUBSTEPS * TIMESTEP  # s, 0.05

# --- Solver ------------------------------------------------------------------------------------
INTEGRATOR = "implicitfast"  # stable with stiff position actuators at 5 and 10 ms
SOLVER = "Newton"  # CG at these 5 iterations drops every grasp (bench/RESULTS.md, session 8)
# Few: Newton converges fast. Under a GPU vmap every env runs all line-search iterations, so
# 8 -> 4 trims the solver there (on the CPU the gain is within noise; experts unchanged). Fewer
# solver iterations hurt the bowl grasps (4 / 5: task 6 5 / 8; 3 / 4: tasks 7, 9 1 / 8).
# Longer steps break grasps (2026-12-13, 4 seeds per task on the CPU): at 10 ms every bowl task
# fails and 6.25 / 8.33 ms drop task 12 (bottle pinched by the neck) to 0 / 4. Cause found: the
# contact solver predicts with explicit damping while implicitfast integrates it implicitly, so on
# the light, damped fingers (0.01 s x 77 / 0.07 kg ~ 11x what one step carries) it predicts the
# pad stopping and applies ~0-1 N: the pads sink 5-6 mm into the wall and through; actuators at
# their force limit lose implicit damping and ring. Arm armature ~robosuite's ([1.5, 1, 1.5, 0.6,
# 0.2, 0.2, 0.2]) plus finger armature 0.3 / damping 50 / no kv reached 68 / 80 at 10 ms; task 12
# (the neck slides along the pads during the carry) and task 6 stayed unsolved. Then finger
# armature 1.0 / damping 100, pads 26 mm wide (PAD_HALF x 0.013: the 24 mm neck crept to the 18 mm
# pads' edge), the bottle lifted at 0.2 / carried at 0.15, the task-6 descent at 0.15 and the knob
# pushed 8 mm above its origin gave >= 3 / 4 on every task at 10 ms (76 / 80); a rate-limited
# finger target did not help. With that armature the arm tracked 17.9 of a 25 mm step per
# control step and the fingers closed slower (tests/test_robot.py, test_env.py). Adopted with the
# arm's force limits raised to 300 / 150 N m and its kv retuned, finger kp 3000 / 80 N / damping
# 90 (robot.py), and the wine-bottle experts lifting straight up first and aiming the grasp at the
# neck (experts.py): 10 ms, 8 demo seeds per task on the CPU (bench/experts.py): Spatial 71 / 80
# (task 6: 5 / 8, task 4: 6 / 8), Goal 78 / 80 (the 5 ms step: Spatial 80 / 80, Goal 79 / 80, as
# recorded with the ls_iterations change). Task 6's slow descent later gave way to a pitched
# grasp (experts.FAR_BOWL_PITCH) and the Spatial bowl grasp moved 9 mm lower: 154 / 160 and
# 152 / 160 with 16 seeds per task.
# Half the physics steps per control step: 2.0x env throughput (H100, kitchen_table at 4096 envs:
# 40.3k -> 80.5k control steps/s, bench/RESULTS.md). With today's experts a 12.5 ms step (4
# substeps) drops the Spatial grasps to 6 / 40, and 4 solver iterations to 23 / 40 (CPU, 4 seeds
# per task); 2 line-search iterations keep them: 154 / 160 and 152 / 160 with 16 seeds, as at 4
# (bench/RESULTS.md, session 9). On the H100 (session 10) 4 -> 2 gave 80.2k -> 84.3k control
# steps/s at 4096 envs, and with scenes.ROBOT_CONDIM 3 98.0k -> 103.2k (kitchen_table), but at 2
# random actions diverge envs and fling objects (tests/test_stability.py fails on both scenes; GPU
# 0.3% / 1.7% of envs in 30 steps). 3 keeps that test and the experts (CPU, 4 seeds: 38 / 40 and
# 38 / 40, the same as at 4) at 100,975 / 104,521 control steps/s (H100, 4096 envs, session 11).
SOLVER_ITERATIONS = 5
LS_ITERATIONS = 3  # line-search iterations (2 diverges under random actions, above)
CONE = "pyramidal"  # MJX supports pyramidal and elliptic; pyramidal is cheaper
GRAVITY = (0.0, 0.0, -9.81)


def option_xml() -> str:
    """The <option> element every composed world uses."""
    g = " ".join(f"{v:g}" for v in GRAVITY)
    return (f'<option timestep="{TIMESTEP:g}" integrator="{INTEGRATOR}" solver="{SOLVER}" '
            f'iterations="{SOLVER_ITERATIONS}" ls_iterations="{LS_ITERATIONS}" cone="{CONE}" '
            f'gravity="{g}"/>')


def table_top_z() -> float:
    return float(TABLE_HEIGHT)


__all__ = [n for n in dir() if n.isupper()] + ["option_xml", "table_top_z"]
