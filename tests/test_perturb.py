"""Robustness perturbations (sim/perturb.py, evaluation/robustness.py): each family changes what
it should and nothing else, levels grow, level 0 is the plain evaluation, levels share programs."""
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from freqfm_jax import embodiment
from freqfm_jax.evaluation import agents, pipeline, robustness
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.sim import experts, perturb, tasks
from freqfm_jax.sim.agent import Agent

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SHORT = 30  # agent steps: the programs, not the tasks, are under test
SEEDS = 8  # test seeds per task of the host-side instance checks
LEVELS = range(1, perturb.LEVELS + 1)


def _episodes(task_id, n=SEEDS):
    scene = tasks.get(task_id).scene
    tids = np.full(n, task_id, np.int32)
    seeds = tasks.seeds(task_id, "test", n)
    return scene, tids, seeds, perturb.registry_qpos(scene, tids, seeds)


# --- specs and magnitudes (no JAX) -----------------------------------------------------------
def test_specs_name_families_and_levels():
    assert perturb.check_spec("layout:3") == [("layout", 3)]
    assert perturb.check_spec("state_noise") == [("state_noise", lv) for lv in LEVELS]
    assert len(perturb.check_spec("all")) == len(perturb.FAMILIES) * perturb.LEVELS
    assert perturb.check_spec("all:2") == [(f, 2) for f in perturb.FAMILIES]
    for bad, needle in (("lighting", "unknown perturbation family 'lighting'"),
                        ("layout:0", "level must be an integer in [1, 5], got '0'"),
                        ("layout:6", "got '6'"), ("robot_init:x", "got 'x'"),
                        ("", "FAMILY[:LEVEL]")):
        with pytest.raises(ValueError) as e:
            perturb.check_spec(bad)
        assert needle in str(e.value) and "\n" not in str(e.value)


def test_levels_grow_and_level_zero_is_none():
    for family in perturb.FAMILIES:
        rows = [perturb.magnitude(family, lv) for lv in range(perturb.LEVELS + 1)]
        assert all(v == 0.0 for v in rows[0].values())
        for key in rows[0]:
            values = [r[key] for r in rows]
            assert all(a < b for a, b in zip(values, values[1:])), (family, key, values)
    assert perturb.magnitude("robot_init", 5) == {"joint_l2_rad": 0.5}  # LIBERO-Plus's scheme
    # beyond the training placement noise (+-NOISE in x and y: at most sqrt(2) NOISE)
    assert perturb.LAYOUT_SHIFT[0] > np.hypot(tasks.NOISE, tasks.NOISE)


def test_layout_targets():
    # The goal's first object where it starts on the table; stacked, fixture-held and
    # fixture-only goals are left out.
    assert perturb.layout_target(0) == "akita_black_bowl_1"
    assert perturb.layout_target(12) == "wine_bottle_1"
    assert perturb.layout_target(20) == "alphabet_soup_1"
    left_out = [t.id for t in tasks.TASKS if not perturb.applies("layout", t.id)]
    assert left_out == [3, 4, 5, 7, 9, 10, 17]
    assert all(perturb.applies(f, t.id) for f in ("robot_init", "state_noise")
               for t in tasks.TASKS)


# --- robot_init ----------------------------------------------------------------------------
@pytest.mark.parametrize("task_id", [0, 12, 20])  # one task of each scene
def test_robot_init_moves_the_arm_by_the_level_norm_and_stays_valid(task_id):
    scene, tids, seeds, base = _episodes(task_id)
    s = perturb.scene_checks(scene)
    arm = s.indices.arm_qpos
    rest = np.setdiff1d(np.arange(base.shape[1]), arm)
    m = s.model
    d = mujoco.MjData(m)
    robot_geoms = set(s.robot_moving.tolist())

    def robot_depth(qpos):  # the deepest contact of a moving robot geom (0: none)
        d.qpos[:] = qpos
        mujoco.mj_forward(m, d)
        return min([c.dist for c in d.contact[:d.ncon]
                    if {int(c.geom1), int(c.geom2)} & robot_geoms] + [0.0])
    previous = None
    for level in LEVELS:
        q = perturb.perturbed_qpos(scene, "robot_init", level, tids, seeds, base)
        np.testing.assert_array_equal(q, perturb.perturbed_qpos(scene, "robot_init", level,
                                                                tids, seeds, base))
        np.testing.assert_array_equal(q[:, rest], base[:, rest])  # objects, fingers unchanged
        norm = np.linalg.norm(q[:, arm].astype(np.float64) - base[:, arm], axis=1)
        np.testing.assert_allclose(norm, perturb.ROBOT_INIT_NORM[level - 1], atol=1e-5)
        lo, hi = s.arm_range.T
        assert np.all(q[:, arm] >= lo) and np.all(q[:, arm] <= hi)
        for row, b in zip(q, base):
            assert perturb.robot_init_problem(scene, row, b) is None
            # The scene's own contacts: the moved arm penetrates nothing deeper than the
            # unperturbed arm (LIBERO-Goal's open gripper starts at the wine bottle's neck).
            assert robot_depth(row) >= min(0.0, robot_depth(b))
        if previous is not None:  # a level draws its own directions
            assert not np.allclose(q[:, arm] - base[:, arm], previous)
        previous = q[:, arm] - base[:, arm]
    np.testing.assert_array_equal(
        perturb.perturbed_qpos(scene, "robot_init", 0, tids, seeds, base), base)


# --- layout --------------------------------------------------------------------------------
@pytest.mark.parametrize("task_id", [0, 14, 20])  # 14: the crowded LIBERO-Goal table
def test_layout_moves_only_the_target_by_the_level_shift(task_id):
    scene, tids, seeds, base = _episodes(task_id)
    s = perturb.scene_checks(scene)
    target = perturb.layout_target(task_id)
    adr = s.free_qpos[target]
    rest = np.setdiff1d(np.arange(base.shape[1]), [adr, adr + 1])
    for level in LEVELS:
        q = perturb.perturbed_qpos(scene, "layout", level, tids, seeds, base)
        np.testing.assert_array_equal(q[:, rest], base[:, rest])  # z, yaw, others unchanged
        shift = np.linalg.norm(q[:, adr:adr + 2].astype(np.float64) - base[:, adr:adr + 2],
                               axis=1)
        np.testing.assert_allclose(shift, perturb.LAYOUT_SHIFT[level - 1], atol=1e-6)
        xy = q[:, adr:adr + 2]
        assert np.all(np.abs(xy - s.table_xy) <= s.table_half - perturb.TABLE_MARGIN)
        for row, b in zip(q, base):
            assert perturb.layout_problem(scene, row, target, b) is None
            geoms = perturb._target_geoms(s, target)
            assert s.min_distance(row, *geoms) >= min(perturb.CLEARANCE,
                                                      s.min_distance(b, *geoms))
            assert s.min_distance(row, *geoms) > 0  # no overlap with any other object
    with pytest.raises(ValueError, match="does not apply to task 3"):
        perturb.perturbed_qpos("kitchen_table", "layout", 1, [3], [1], base[:1])


# --- state_noise ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reset_state():
    """Task 0's reset State, batched [1], from its first test seed."""
    from freqfm_jax.sim import env as env_lib
    scene, tids, _, base = _episodes(0, 1)
    env = env_lib.Env(scene)
    return jax.jit(jax.vmap(env.reset_to))(jnp.asarray(base), jnp.asarray(tids))


@pytest.fixture(scope="module")
def object_state(reset_state):
    return np.asarray(reset_state.obs["object_state"][0])


def test_state_noise_has_the_level_std_on_pose_rows_only(object_state):
    obs = jnp.asarray(object_state)
    present = object_state[:, embodiment.OBJECT_PRESENT_COLUMN] > 0
    assert 0 < present.sum() < embodiment.MAX_OBJECTS
    keys = jax.random.split(jax.random.key(0), 4000)
    fn = jax.jit(jax.vmap(perturb.noisy_object_state, in_axes=(None, 0, None, None)))
    zero = np.asarray(fn(obs, keys[:4], 0.0, 0.0))
    assert all(np.array_equal(z, object_state) for z in zero)  # level 0: bitwise
    for level in LEVELS:
        pos_std, rot_std = perturb.noise_stds(level)
        noisy = np.asarray(fn(obs, keys, pos_std, rot_std))
        assert np.array_equal(noisy[:, ~present], np.broadcast_to(
            object_state[~present], noisy[:, ~present].shape))  # padding rows
        assert np.array_equal(noisy[:, :, 7:], np.broadcast_to(
            object_state[:, 7:], noisy[:, :, 7:].shape))  # joint, category, presence
        dpos = noisy[:, present, :3] - object_state[present, :3]
        np.testing.assert_allclose(dpos.std(), pos_std, rtol=0.05)
        quat = noisy[:, present, 3:7]
        np.testing.assert_allclose(np.linalg.norm(quat, axis=-1), 1.0, atol=1e-5)
        # The turn's angle between noisy and true orientation: |rotvec|, chi with 3 dof.
        dot = np.abs(np.sum(quat * object_state[present, 3:7], axis=-1)).clip(max=1.0)
        angle = 2 * np.arccos(dot)
        np.testing.assert_allclose(np.sqrt(np.mean(angle ** 2) / 3), rot_std, rtol=0.05)


def test_state_noise_agent_sees_noise_the_env_keeps_its_state(reset_state, object_state):
    def act(params, carry, env_state, task_id, rng):  # keeps what it saw
        return jnp.zeros(embodiment.ACTION_DIM), env_state.obs["object_state"]
    probe = Agent(lambda *a: (), act, (), None, ("probe",))
    rng = jax.random.split(jax.random.key(1), 1)
    seen = {}
    for level in (0, 1, 5):
        agent = agents.state_noise_agent(probe, level)
        _, carry = agent.batched_act()(agent.params, (), reset_state, jnp.zeros(1, jnp.int32),
                                       rng)
        seen[level] = np.asarray(carry)[0]
    np.testing.assert_array_equal(seen[0], object_state)
    assert not np.array_equal(seen[1], object_state)
    np.testing.assert_array_equal(np.asarray(reset_state.obs["object_state"][0]), object_state)
    d1, d5 = seen[1] - object_state, seen[5] - object_state  # each level draws its own noise
    assert np.abs(d5[:, :3]).mean() > 4 * np.abs(d1[:, :3]).mean()  # 16x the std


# --- evaluations: level 0, programs, results -------------------------------------------------
@pytest.fixture(scope="module")
def envs():
    return rollout_lib.EnvCache()


@pytest.fixture(scope="module")
def plain(envs):
    return rollout_lib.evaluate(experts.expert_agent, [0], 2, max_steps=SHORT, envs=envs)


def _same_episodes(a, b):
    return (np.array_equal(a.joint_target, b.joint_target, equal_nan=True)
            and np.array_equal(a.action, b.action, equal_nan=True)
            and np.array_equal(a.success, b.success) and np.array_equal(a.length, b.length))


@pytest.mark.slow
def test_level_zero_is_the_plain_evaluation_and_levels_share_programs(envs, plain):
    runner = envs.runner("kitchen_table")
    # the image families: tests/test_image_perturb.py; distractors (task 0 parks nothing):
    # tests/test_perturb.py's distractor tests
    for family in [f for f in perturb.STATE_FAMILIES if perturb.applies(f, 0)]:
        zero = rollout_lib.evaluate(experts.expert_agent, [0], 2, max_steps=SHORT, envs=envs,
                                    perturbation=(family, 0))
        assert _same_episodes(zero, plain), family
        programs = (len(runner.executables), len(runner._programs),
                    perturb._initial_qpos_fn("kitchen_table")._cache_size())
        for level in LEVELS:
            r = rollout_lib.evaluate(experts.expert_agent, [0], 2, max_steps=SHORT, envs=envs,
                                     perturbation=(family, level))
            assert (len(runner.executables), len(runner._programs), perturb._initial_qpos_fn(
                "kitchen_table")._cache_size()) == programs, (family, level)
            if family == "robot_init":
                assert not np.array_equal(r.joint_target[:, 0], plain.joint_target[:, 0])
            if family == "state_noise":  # the expert reads the simulator: physics untouched
                assert _same_episodes(r, plain)
    with pytest.raises(ValueError, match="does not apply to tasks \\[3\\]"):
        rollout_lib.evaluate(experts.expert_agent, [3], 2, envs=envs, perturbation=("layout", 1))


@pytest.mark.slow
def test_robustness_results_and_figure(envs, plain, tmp_path):
    res = pipeline.run_expert(["0"], episodes=2, max_steps=SHORT, out=str(tmp_path), envs=envs,
                              log=lambda m: None, perturb="robot_init:2")
    with open(tmp_path / "results.json") as f:
        saved = json.load(f)
    levels = saved["robustness"]["robot_init"]["levels"]
    assert sorted(levels) == ["0", "2"]
    assert levels["0"]["episodes"]["success"] == saved["episodes"]["success"] == [
        int(x) for x in plain.success]
    assert levels["2"]["magnitude"] == {"joint_l2_rad": 0.2}
    assert levels["2"]["episodes"]["seed"] == tasks.seeds(0, "test", 2).tolist()
    assert saved["settings"]["perturb"] == "robot_init:2"
    with open(tmp_path / "robustness.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with open(tmp_path / "results.md") as f:
        assert "### Robustness" in f.read()
    assert res["paths"]["figure"] == str(tmp_path / "robustness.png")


def _one_line_fatal(args, needle):
    proc = subprocess.run([sys.executable, "eval.py", *args], capture_output=True, text=True,
                          timeout=300, cwd=ROOT)
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "compiling" not in proc.stdout, proc.stderr
    fatal = [line for line in proc.stderr.splitlines() if line.startswith("FATAL")]
    assert len(fatal) == 1 and needle in fatal[0], proc.stderr


def test_eval_py_bad_perturbations_are_one_line(tmp_path):
    for flags, needle in ((["--perturb=lighting"], "unknown perturbation family 'lighting'"),
                          (["--perturb=layout:7"], "level must be an integer in [1, 5]"),
                          (["--perturb=layout", "--tasks=10"],
                           "the layout perturbation applies to none of tasks [10]"),
                          (["--perturb=distractors:2", "--tasks=0"],
                           "the distractors perturbation applies to none of tasks [0]"),
                          (["--perturb=state_noise", "--sweep"], "--perturb")):
        _one_line_fatal(["--checkpoint", str(tmp_path), *flags], needle)


@pytest.mark.slow
def test_eval_py_perturb_end_to_end(tmp_path):
    # An untrained debug bundle (tests/test_bundle.py's) on task 0: level 0 and robot_init 1.
    from freqfm_jax import bundle
    from tests.test_bundle import debug_parts

    config, state, stats = debug_parts()
    written = bundle.write(tmp_path / "export", state, config, stats)
    out = tmp_path / "eval"
    proc = subprocess.run([sys.executable, "eval.py", "--checkpoint", written, "--tasks", "0",
                           "--episodes", "1", "--max_steps", "5", "--perturb", "robot_init:1",
                           "--out", str(out)], capture_output=True, text=True, timeout=900,
                          cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "### Robustness" in proc.stdout
    with open(out / "results.json") as f:
        saved = json.load(f)
    assert sorted(saved["robustness"]["robot_init"]["levels"]) == ["0", "1"]
    assert saved["robustness"]["robot_init"]["levels"]["1"]["episodes"]["task_id"] == [0]
    assert os.path.getsize(out / "robustness.png") > 0


def test_figure_draws_rates_at_the_bounds(tmp_path):
    # 10/10: Wilson's upper bound rounds below the rate; the bar must not go negative.
    from freqfm_jax.evaluation import metrics

    def level(k, n):
        return {"summary": {"overall": {"success_rate": k / n,
                                        "ci95": list(metrics.wilson_interval(k, n))}}}
    rob = {"layout": {"levels": {"0": level(10, 10), "1": level(4, 10), "5": level(0, 10)}}}
    path = robustness.figure(rob, str(tmp_path / "f.png"))
    assert os.path.getsize(path) > 0


@pytest.mark.slow
def test_perturbations_apply_to_liberos_initial_states_too(envs):
    from freqfm_jax.sim import libero_states
    kw = dict(max_steps=SHORT, envs=envs, init_states="libero")
    zero = rollout_lib.evaluate(experts.expert_agent, [0], 2, **kw)
    moved = rollout_lib.evaluate(experts.expert_agent, [0], 2, perturbation=("robot_init", 3),
                                 **kw)
    assert not np.allclose(moved.joint_target[:, 0], zero.joint_target[:, 0])
    base = libero_states.episode_qpos([0], 2)  # what evaluate perturbs: LIBERO's states
    q = perturb.perturbed_qpos("kitchen_table", "robot_init", 3, [0, 0],
                               tasks.seeds(0, "test", 2), base)
    arm = perturb.scene_checks("kitchen_table").indices.arm_qpos
    np.testing.assert_allclose(np.linalg.norm(q[:, arm] - base[:, arm], axis=1), 0.3, atol=1e-5)


# --- distractors ---------------------------------------------------------------------------
DISTRACTOR_TASKS = (20, 32, 36)  # LIBERO-Object (4 parked), LIBERO-10 basket (6), mugs (2)


def _moved_objects(scene, q, base):
    """[B] the names of the free objects whose qpos differs from base's, in scene order."""
    s = perturb.scene_checks(scene)
    return [tuple(n for n, a in s.free_qpos.items() if not np.array_equal(row[a:a + 7], b[a:a + 7]))
            for row, b in zip(q, base)]


def test_distractors_apply_to_the_tasks_that_park_objects():
    applied = [t.id for t in tasks.TASKS if perturb.applies("distractors", t.id)]
    assert applied == [t.id for t in tasks.TASKS if any(p == ("park",) for _, p in t.layout)]
    assert applied == list(range(20, 33)) + [35, 36]
    assert [len(perturb.parked_objects(t)) for t in (20, 30, 32, 35, 36)] == [4, 3, 6, 1, 2]
    scene, tids, seeds, base = _episodes(0, 1)
    with pytest.raises(ValueError, match="does not apply to task 0"):
        perturb.perturbed_qpos(scene, "distractors", 1, tids, seeds, base)
    with pytest.raises(ValueError, match="parks no objects"):
        from freqfm_jax.sim import env as env_lib
        env_lib.Env(scene).reset_to(base[0], 0, np.ones(embodiment.MAX_OBJECTS, np.float32))
    with pytest.raises(ValueError, match="the distractors perturbation applies to none of"):
        robustness.check("distractors:2", [0, 12])
    with pytest.raises(ValueError, match="does not apply to tasks \\[0\\]"):
        rollout_lib.check_perturbation(("distractors", 1), [0, 20])
    with pytest.raises(ValueError, match="level must be an integer in \\[1, 5\\], got '6'"):
        perturb.check_spec("distractors:6")
    assert ("distractors", 1) in robustness.check("all", [0])  # "all": evaluate leaves it out
    assert robustness.inapplicable_families(robustness.check("all", [0]), [0]) == ["distractors"]
    # a family added later keeps the other families' generators (instance_rng)
    assert perturb.RNG_ORDER[:len(perturb.FAMILIES) - 1] == tuple(
        f for f in perturb.FAMILIES if f != "distractors")


@pytest.mark.parametrize("task_id", DISTRACTOR_TASKS)
def test_distractors_put_parked_objects_on_free_spots_of_the_table(task_id):
    scene, tids, seeds, base = _episodes(task_id)
    s = perturb.scene_checks(scene)
    m, d = s.model, mujoco.MjData(s.model)
    parked = perturb.parked_objects(task_id)
    names = [n for _, n in perturb.scenes.FREE_OBJECTS[scene]]
    sites = perturb.goal_sites(task_id)
    assert sites  # the basket's contain region, the plate's right region
    task_present = perturb.episode_presence(scene, tids, base)
    previous, instances = [()] * len(base), {}
    for level in range(perturb.LEVELS + 1):
        q = instances[level] = perturb.perturbed_qpos(scene, "distractors", level, tids, seeds,
                                                      base)
        moved = _moved_objects(scene, q, base)
        for b, row in enumerate(q):
            # exactly min(level, parked) of the parked objects, the lower level's among them
            assert len(moved[b]) == min(level, len(parked)) and set(moved[b]) <= set(parked)
            assert set(previous[b]) <= set(moved[b])
            for name in moved[b]:
                adr = s.free_qpos[name]
                assert row[adr + 2] == base[b, adr + 2]  # at its parked height: on the table
                np.testing.assert_allclose(row[adr + 4:adr + 6], 0.0)  # upright, turned in yaw
                assert not perturb._spot_problem(s, row[adr:adr + 2].astype(np.float64))
                mine, others = perturb._target_geoms(s, name)
                assert s.min_distance(row, mine, others) >= perturb.CLEARANCE  # nothing overlaps
                d.qpos[:] = row
                mujoco.mj_forward(m, d)
                body = s.object_body[name]
                for site in sites:  # its centre outside every goal region's box
                    local = (d.xpos[body] - d.site_xpos[site]) @ d.site_xmat[site].reshape(3, 3)
                    assert np.any(np.abs(local[:2]) > m.site_size[site][:2])
            # the scene's own contacts: a distractor touches only the table, 1 mm deep at most
            d.qpos[:] = row
            mujoco.mj_forward(m, d)
            bodies = [s.object_body[n] for n in moved[b]]
            for c in d.contact[:d.ncon] if d.ncon else ():
                if set(m.geom_bodyid[c.geom].tolist()) & set(bodies):
                    assert c.dist >= -1e-3 and s.table_body in m.geom_bodyid[c.geom]
            assert not moved[b] or perturb.settle_problem(scene, row, moved[b]) is None
        # their rows become present: the task's presence and the moved objects
        want = task_present.copy()
        for b, row_names in enumerate(moved):
            want[b, [names.index(n) for n in row_names]] = 1.0
        np.testing.assert_array_equal(perturb.episode_presence(scene, tids, q), want)
        previous = moved
    # the same seed gives the same instance, from scratch; another seed another one
    perturb._DISTRACTORS.clear()
    again = perturb.perturbed_qpos(scene, "distractors", 3, tids, seeds, base)
    np.testing.assert_array_equal(again, instances[3])
    np.testing.assert_array_equal(instances[0], base)
    spots = [row[[perturb.scene_checks(scene).free_qpos[n] for n in parked]] for row in again]
    assert len({tuple(x) for x in spots}) == len(spots)  # each seed its own spots


@pytest.fixture(scope="module")
def distractor_env():
    from freqfm_jax.sim import env as env_lib
    return env_lib.Env(tasks.get(20).scene)


def test_distractors_are_present_in_the_observation_and_the_images(distractor_env):
    from freqfm_jax.sim import cameras as cameras_lib
    env = distractor_env
    scene, tids, seeds, base = _episodes(20, 1)
    q = perturb.perturbed_qpos(scene, "distractors", 2, tids, seeds, base)
    present = perturb.episode_presence(scene, tids, q)
    (moved,) = _moved_objects(scene, q, base)
    names = [n for _, n in perturb.scenes.FREE_OBJECTS[scene]]
    rows = [names.index(n) for n in moved]
    reset_to, step = jax.jit(env.reset_to), jax.jit(env.step)
    plain = reset_to(base[0], 20)
    # the task's presence, given, is the default bitwise (level 0 is the plain evaluation)
    given = reset_to(base[0], 20, perturb.episode_presence(scene, tids, base)[0])
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(given)):
        np.testing.assert_array_equal(a, b)
    state = reset_to(q[0], 20, present[0])
    np.testing.assert_array_equal(state.info["present"], present[0])
    for _ in range(2):  # at reset and after steps: the distractors' rows carry their poses
        obs = np.asarray(state.obs["object_state"])
        assert np.all(obs[rows, embodiment.OBJECT_PRESENT_COLUMN] == 1.0)
        np.testing.assert_array_equal(obs[rows, :3], np.asarray(state.data.xpos)[
            [perturb.scene_checks(scene).object_body[n] for n in moved]])
        hidden = present[0] == 0
        assert not obs[hidden].any()  # the still-parked objects (and padding) read as padding
        np.testing.assert_array_equal(obs[present[0] > 0][:, -1], 1.0)
        state = step(state, jnp.zeros(embodiment.ACTION_DIM).at[-1].set(-1.0))
    # the cameras' absent-slot handling keeps them in view and hides the parked ones
    cams = cameras_lib.Cameras.of_scene(scene, 32)  # tests/test_pixels.py's: one compile
    shown = np.asarray(cams._hide_absent(jnp.asarray(q[0]), state.obs["object_state"]))
    s = perturb.scene_checks(scene)
    for n in names:
        z, kept = shown[s.free_qpos[n] + 2], n in moved or n not in perturb.parked_objects(20)
        assert z == q[0, s.free_qpos[n] + 2] if kept else z == cameras_lib._PARKED_Z
    # the same state with the task's presence: only the distractors' pixels differ
    of_data = jax.jit(cams.of_data)
    start, hidden = reset_to(q[0], 20, present[0]), reset_to(q[0], 20)
    seen = np.asarray(of_data(start.data, start.obs["object_state"]))
    without = np.asarray(of_data(hidden.data, hidden.obs["object_state"]))
    assert (seen[cameras_lib.AGENTVIEW] != without[cameras_lib.AGENTVIEW]).any(axis=-1).sum() > 4
