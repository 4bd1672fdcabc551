"""Evaluation: metric identities, the LIBERO protocol on fake envs / samplers, and (slow) real MJX
rollouts of a random agent, the scripted expert and a trained debug policy through one code path."""
import concurrent.futures
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from configs import debug
from freqfm_jax import experiment, jerk
from freqfm_jax import policy as policy_lib
from freqfm_jax import provenance
from freqfm_jax import sampling
from freqfm_jax.evaluation import agents, metrics, pipeline, report
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.evaluation import sweep as sweep_lib
from freqfm_jax.observation import Observation
from freqfm_jax.sim import env as env_lib
from freqfm_jax.sim import experts
from freqfm_jax.sim import libero_states
from freqfm_jax.sim import rollout as sim_rollout
from freqfm_jax.sim import tasks
from freqfm_jax.sim.agent import Agent
from freqfm_jax.train import logging as log_lib

SHORT = 100  # agent steps per episode on the CPU (the spatial experts finish within it)


# --- metrics ----------------------------------------------------------------------------------
def test_wilson_interval_known_counts():
    np.testing.assert_allclose(metrics.wilson_interval(5, 10), (0.2366, 0.7634), atol=1e-4)
    np.testing.assert_allclose(metrics.wilson_interval(0, 10), (0.0, 0.2775), atol=1e-4)
    np.testing.assert_allclose(metrics.wilson_interval(10, 10), (0.7225, 1.0), atol=1e-4)
    assert metrics.wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match="successes"):
        metrics.wilson_interval(3, 2)


def test_jerk_identities():
    t = np.arange(20.0)[:, None]
    direction = np.array([[1.0, -2.0, 0.5, 0, 0, 0, 3.0]])
    for poly in (np.ones_like(t), t, t ** 2 - 3 * t):
        assert jerk.trajectory_jerk(poly * direction, dt=0.05) == pytest.approx(0, abs=1e-6)
    # q = c t^3 (t in steps): third difference 6 c, in rad/s^3 divided by dt^3.
    cubic = 0.01 * t ** 3 * direction
    expected = 6 * 0.01 * np.linalg.norm(direction) / 0.05 ** 3
    assert jerk.trajectory_jerk(cubic, dt=0.05) == pytest.approx(expected, rel=1e-9)
    assert np.isnan(jerk.trajectory_jerk(cubic[:3], dt=0.05))


def test_action_jerk_of_a_cubic_in_normalised_action_space():
    # 10 wait steps (no-ops, left out), then a_t = c t³ d over the 20 agent steps; the
    # gripper's large entry is left out of the arm's norm; per step, no dt.
    wait, steps, c = 10, 20, 1e-4
    direction = np.array([1.0, -2.0, 0.5, 0.0, 0.3, 0.0, 50.0])
    t = np.arange(steps, dtype=np.float64)[:, None]
    action = np.concatenate([np.zeros((wait, 7)), c * t ** 3 * direction])[None]
    joint = np.concatenate([np.zeros((wait, 7)), 0.01 * t ** 3 * np.ones(7)])[None]
    r = rollout_lib.Rollouts(np.array([0]), np.array([1]), np.array([True]), np.array([False]),
                             np.array([wait + steps]), joint, np.ones((1, wait + steps), bool),
                             wait, action=action)
    jerks = metrics.episode_jerks(r, dt=0.05)
    assert jerks["action"][0] == pytest.approx(6 * c * np.linalg.norm(direction[:6]), rel=1e-9)
    assert jerks["joint"][0] == pytest.approx(6 * 0.01 * np.sqrt(7) / 0.05 ** 3, rel=1e-9)
    row = metrics.summarize(r, dt=0.05)["overall"]
    assert row["mean_jerk_action"] == pytest.approx(jerks["action"][0], rel=1e-12)
    assert row["mean_jerk_joint"] == pytest.approx(jerks["joint"][0], rel=1e-12)
    assert np.isnan(metrics.episode_jerks(r._replace(action=None))["action"][0])


# --- protocol on a fake env (no physics) -----------------------------------------------------
@struct.dataclass
class CounterData:
    qpos: jax.Array


class CounterEnv:
    """x += action[0] each step; success when x >= 5 (task 0) or never (task 1)."""
    scene = "counter"
    task_ids = (0, 1)

    def reset(self, rng, task_id):
        z = jnp.zeros((), jnp.float32)
        return env_lib.State(
            data=CounterData(jnp.zeros((1,))),
            obs={"state": jnp.zeros(8), "object_state": jnp.zeros((1, 1))}, reward=z,
            done=jnp.zeros((), bool), success=jnp.zeros((), bool), metrics={},
            info={"task_id": jnp.asarray(task_id, jnp.int32), "joint_target": jnp.zeros(7),
                  "diverged": jnp.zeros((), bool), "step": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        x = state.data.qpos + action[0]
        success = state.success | ((x[0] >= 5) & (state.info["task_id"] == 0))
        return state.replace(data=CounterData(x), success=success,
                             info={**state.info, "joint_target": jnp.broadcast_to(x, (7,)),
                                   "step": state.info["step"] + 1})


def constant_agent():
    def act(params, carry, env_state, task_id, rng):
        return jnp.ones(7), carry
    return Agent(lambda *a: (), act, (), None, ("constant",))


@pytest.fixture(scope="module")
def counter_rollouts():
    return rollout_lib.rollout_scene(sim_rollout.Runner(CounterEnv()), constant_agent(), [0, 1],
                                     [1, 2], max_steps=20, video=(0,))


def test_wait_steps_then_stop_at_first_success(counter_rollouts):
    r = counter_rollouts
    # 10 no-op wait steps (x stays 0), then +1 a step: x = 5 after env step 15 -> stop there.
    assert r.success.tolist() == [True, False]
    assert r.length.tolist() == [15, 20 + rollout_lib.NUM_WAIT_STEPS]
    x = r.joint_target[:, :, 0]
    np.testing.assert_array_equal(x[0, :10], 0)
    np.testing.assert_array_equal(x[0, 10:15], np.arange(1, 6))
    np.testing.assert_array_equal(x[0, 15:], 5)  # frozen after the first success
    assert r.executed[0].sum() == 15 and r.executed[1].sum() == 30
    assert r.videos[0][3].shape == (31, 1)  # qpos of the initial state + 30 steps
    np.testing.assert_array_equal(r.videos[0][3][-1], [5])


def test_rollout_programs_compile_with_the_backends_options(monkeypatch):
    # The CPU compiles with none (no gain measured there); options set for the backend reach the
    # rollout program's XLA compile: an unknown one fails there, naming itself.
    backend = jax.default_backend()
    if backend == "cpu":
        assert rollout_lib.compiler_options() == {}
    monkeypatch.setitem(rollout_lib.COMPILER_OPTIONS, backend, {"xla_no_such_option": True})
    with pytest.raises(Exception, match="xla_no_such_option"):
        rollout_lib.rollout_scene(sim_rollout.Runner(CounterEnv()), constant_agent(), [0], [1],
                                  max_steps=2)
    monkeypatch.setitem(rollout_lib.COMPILER_OPTIONS, backend,
                        {"xla_llvm_disable_expensive_passes": True})
    r = rollout_lib.rollout_scene(sim_rollout.Runner(CounterEnv()), constant_agent(), [0], [1],
                                  max_steps=2)
    assert r.length.tolist() == [2 + rollout_lib.NUM_WAIT_STEPS]


def test_deterministic_option_reaches_the_compile(monkeypatch):
    # eval.deterministic adds rollout.DETERMINISTIC_OPTIONS to both of a scene's programs (none
    # on the CPU: XLA:CPU neither autotunes nor sums with atomics). Set for this backend, an
    # unknown option fails the compile naming itself, so the setting reaches XLA; the GPU's set
    # compiles here too, so its names are real DebugOptions fields of this jaxlib.
    backend = jax.default_backend()
    if backend == "cpu":
        assert rollout_lib.compiler_options(True) == rollout_lib.compiler_options(False) == {}
    gpu = rollout_lib.DETERMINISTIC_OPTIONS["gpu"]
    assert gpu == {"xla_gpu_deterministic_ops": True,
                   "xla_gpu_exclude_nondeterministic_ops": True}
    monkeypatch.setitem(rollout_lib.DETERMINISTIC_OPTIONS, backend, {"xla_no_such_option": True})
    runner = sim_rollout.Runner(CounterEnv())
    with pytest.raises(Exception, match="xla_no_such_option"):
        rollout_lib.rollout_scene(runner, constant_agent(), [0], [1], max_steps=2)
    off = rollout_lib.rollout_scene(runner, constant_agent(), [0], [1], max_steps=2,
                                    deterministic=False)
    monkeypatch.setitem(rollout_lib.DETERMINISTIC_OPTIONS, backend, gpu)
    on = rollout_lib.rollout_scene(runner, constant_agent(), [0], [1], max_steps=2)
    base = tuple(sorted(rollout_lib.COMPILER_OPTIONS.get(backend, {}).items()))
    both = {base, tuple(sorted({**dict(base), **gpu}.items()))}
    # One reset and one rollout executable per compile options, kept apart by the runner.
    assert sorted(key[2] for key in runner.executables) == sorted(list(both) * 2)
    assert {key[0] is runner.reset for key in runner.executables} == {True, False}
    np.testing.assert_array_equal(on.joint_target, off.joint_target)
    assert on.length.tolist() == off.length.tolist() == [2 + rollout_lib.NUM_WAIT_STEPS]


def test_deterministic_must_be_a_bool(tmp_path):
    # (eval.deterministic: tests/test_config.py)
    with pytest.raises(ValueError, match="deterministic must be True or False, got 'yes'"):
        rollout_lib.evaluate(lambda env: constant_agent(), [0], 1, deterministic="yes")
    with pytest.raises(ValueError, match="deterministic must be True or False, got 1"):
        pipeline.run(str(tmp_path / "nothing"), tasks=["0"], episodes=1, deterministic=1)


def uniform_agent():
    """Actions uniform in [0, 1) from the step's key: what a program records shows its keys."""
    def act(params, carry, env_state, task_id, rng):
        return jax.random.uniform(rng, (7,)), carry
    return Agent(lambda *a: (), act, (), None, ("uniform",))


def action_record(step):
    return {"action": step.action, "executed": step.executed, "success": step.after.success}


@pytest.mark.parametrize("loop", sim_rollout.LOOPS)
@pytest.mark.parametrize("scheme", sim_rollout.STEP_KEYS)
def test_episode_program_keys_and_no_stop(loop, scheme):
    # Without a stop every step runs (after the first success too), and step t's key comes from
    # the episode key by the protocol's scheme, in either loop.
    runner, horizon, seeds = sim_rollout.Runner(CounterEnv()), 12, [3, 7]
    protocol = sim_rollout.Protocol(loop=loop, step_keys=scheme)
    agent = uniform_agent()
    fn = runner.program(agent, horizon, protocol, action_record)
    assert runner.program(agent, horizon, protocol, action_record) is fn  # kept by the runner
    keys, ids = sim_rollout.episode_keys(seeds), jnp.array([0, 0])
    final, rec = fn((), runner.reset(keys, ids), ids, keys)
    assert rec["action"].shape == (2, horizon, 7)
    assert np.all(rec["executed"]) and np.all(final["length"] == horizon)
    assert np.all(final["success"]) and not np.all(rec["success"])  # ran on after the success
    for b, seed in enumerate(seeds):
        k_steps = jax.random.split(jax.random.fold_in(jax.random.key(seed), 1))[1]
        step_keys = (jax.random.split(k_steps, horizon) if scheme == "split" else
                     [jax.random.fold_in(k_steps, t) for t in range(horizon)])
        expected = np.stack([jax.random.uniform(k, (7,)) for k in step_keys])
        np.testing.assert_array_equal(rec["action"][b], expected)
    with pytest.raises(ValueError, match="limits"):
        fn((), runner.reset(keys, ids), ids, keys, jnp.array([horizon, horizon]))


def test_episode_program_checks_its_protocol():
    agent, env = uniform_agent(), CounterEnv()
    for protocol, match in ((sim_rollout.Protocol(step_keys="x"), "step_keys"),
                            (sim_rollout.Protocol(loop="x"), "loop"),
                            (sim_rollout.Protocol(loop="steps", num_wait=2), "wait_action"),
                            (sim_rollout.Protocol(stop=True), "'episodes' loop")):
        with pytest.raises(ValueError, match=match):
            sim_rollout.make_program(env, agent, 5, protocol, action_record)
    runner = sim_rollout.Runner(env)
    with pytest.raises(ValueError, match=r"tasks \[2\] are not tasks of env scene 'counter'"):
        rollout_lib.rollout_scene(runner, agent, [0, 2], [1, 2], max_steps=2)
    unkeyed = agent._replace(key=None)
    assert (runner.program(unkeyed, 5, sim_rollout.Protocol(), action_record)
            is not runner.program(unkeyed, 5, sim_rollout.Protocol(), action_record))


def test_summary_rows(counter_rollouts):
    s = metrics.summarize(counter_rollouts)
    assert [row["task_id"] for row in s["tasks"]] == [0, 1]
    assert s["tasks"][0]["success_rate"] == 1.0 and s["tasks"][1]["success_rate"] == 0.0
    assert s["overall"]["successes"] == 1 and s["overall"]["episodes"] == 2
    assert s["overall"]["mean_jerk_joint"] == pytest.approx(0.0)  # linear ramps, then holds
    assert s["overall"]["mean_jerk_action"] == pytest.approx(0.0)  # constant actions
    text = report.markdown(s)
    assert tasks.instruction(0) in text and "**overall**" in text


def test_report_writes_per_episode_outcomes(counter_rollouts, tmp_path):
    eps = metrics.episode_outcomes(counter_rollouts)
    assert eps == {"init_states": "registry", "task_id": [0, 1], "seed": [1, 2], "success": [1, 0],
                   "length": [15, 20 + rollout_lib.NUM_WAIT_STEPS], "jerk_joint": [0.0, 0.0],
                   "jerk_action": [0.0, 0.0]}
    np.testing.assert_array_equal(counter_rollouts.action[0, :10], [rollout_lib.NOOP_ACTION] * 10)
    np.testing.assert_array_equal(counter_rollouts.action[0, 10:15], 1.0)
    paths = report.write(str(tmp_path), {"summary": metrics.summarize(counter_rollouts),
                                         "settings": {}, "episodes": eps})
    with open(paths["json"]) as f:
        text = f.read()
    assert json.loads(text)["episodes"] == eps
    assert '"success": [1, 0]' in text  # a column stays on one line


def test_replan_every_5_executes_the_first_5_actions():
    horizon = 8

    def fake_sampler(params, obs, rngs):
        # chunk[h] = 100 * (the step it was sampled at, read from obs state[0]) + h
        h = jnp.arange(horizon, dtype=jnp.float32)[None, :, None]
        assert isinstance(obs, Observation)
        return jnp.broadcast_to(100 * obs.state[:, :1, None] + h, (obs.state.shape[0], horizon, 7))

    tokens, mask = np.zeros((len(tasks.TASKS), 4), np.int32), np.ones((len(tasks.TASKS), 4), bool)
    agent = agents.chunk_agent(fake_sampler, (), tokens, mask, horizon, replan_every=5)
    batch = 2
    carry = jax.vmap(lambda t: agent.init(agent.params, t, None, None))(
        jnp.zeros(batch, jnp.int32))
    actions = []
    for t in range(12):
        state = env_lib.State(data=None, obs={"state": jnp.full((batch, 8), float(t)),
                                              "object_state": jnp.zeros((batch, 1, 1))},
                              reward=None, done=None, success=None, metrics=None, info=None)
        a, carry = agent.act_batch(agent.params, carry, state, jnp.zeros(batch, jnp.int32),
                                   jax.random.split(jax.random.key(0), batch))
        actions.append(np.asarray(a[:, 0]))
    actions = np.stack(actions, 1)
    expected = [100 * (5 * (t // 5)) + t % 5 for t in range(12)]
    np.testing.assert_array_equal(actions, [expected] * batch)
    with pytest.raises(ValueError, match="replan_every"):
        agents.chunk_agent(fake_sampler, (), tokens, mask, horizon, replan_every=9)


def test_chunk_agent_sums_its_sampler_diagnostics_over_the_chunks_it_executes():
    # Task 0 stops after 5 agent steps (1 chunk), task 1 runs 20 (chunks at t = 0, 5, 10, 15);
    # each chunk's diagnostics: clip rate 0.5 at every k, w0 norm = its task id + 1 (read from
    # the instruction tokens), l2 norm = k.
    horizon = 8
    tokens = np.arange(1, len(tasks.TASKS) + 1, dtype=np.int32)[:, None]

    def sampler(params, obs, rngs):
        n = obs.state.shape[0]
        chunk = jnp.ones((n, horizon, 7))
        k = jnp.broadcast_to(jnp.arange(horizon, dtype=jnp.float32), (n, horizon))
        norm = jnp.broadcast_to(obs.tokens[:, :1].astype(jnp.float32), (n, horizon))
        return chunk, sampling.SamplerDiagnostics(jnp.full((n, horizon), 0.5), norm, k)

    agent = agents.chunk_agent(sampler, (), tokens, np.ones_like(tokens, bool), horizon,
                               replan_every=5, key=("diagnostics test",), diagnostics=True)
    r = rollout_lib.rollout_scene(sim_rollout.Runner(CounterEnv()), agent, [0, 1], [1, 2],
                                  max_steps=20)
    assert r.success.tolist() == [True, False]
    assert r.sampler["chunks"].tolist() == [1, 4]
    np.testing.assert_allclose(r.sampler["clip_rate"], [[0.5] * horizon, [2.0] * horizon])
    np.testing.assert_allclose(r.sampler["w0_norm_minv"], [[1.0] * horizon, [8.0] * horizon])
    d = metrics.sampler_diagnostics(r, radius_sq=np.full(horizon, 4.0))
    assert d["chunks"] == 5
    np.testing.assert_allclose(d["clip_rate"], 0.5)
    np.testing.assert_allclose(d["w0_norm_minv"], (1 * 1 + 2 * 4) / 5)  # pooled over chunks
    np.testing.assert_allclose(d["w0_norm_l2"], np.arange(horizon))
    np.testing.assert_allclose(d["reference_radius"], 2.0)
    assert metrics.sampler_diagnostics(r._replace(sampler=None)) is None


def test_bad_selections_fail_before_compiling(tmp_path):
    missing = str(tmp_path / "nothing")
    with pytest.raises(ValueError, match="unknown suite"):
        pipeline.run(missing, suites=["libero_10"])
    with pytest.raises(ValueError, match="unknown task"):
        pipeline.run(missing, tasks=["pick_up_the_moon"])
    with pytest.raises(ValueError, match="task_id"):
        pipeline.run(missing, tasks=["99"])
    with pytest.raises(ValueError, match="beta"):
        pipeline.run(missing, beta=-1.0)
    with pytest.raises(ValueError, match="lambda0"):
        pipeline.run(missing, lambda0=-0.5)
    with pytest.raises(ValueError, match="guidance"):
        pipeline.run(missing, guidance="pid")
    with pytest.raises(ValueError, match="num_steps"):
        pipeline.run(missing, num_steps=0)
    with pytest.raises(ValueError, match="episodes"):
        pipeline.run(missing, episodes=0)
    with pytest.raises(ValueError, match="split"):
        pipeline.run(missing, split="demo")
    with pytest.raises(ValueError, match="export bundle"):
        pipeline.run(missing, tasks=["0"], episodes=1)
    cfg = debug.get_config()
    cfg.eval.suites = ("libero_10",)
    from freqfm_jax import config as config_lib
    with pytest.raises(ValueError, match="eval.suites"):
        config_lib.validate(cfg)


def test_an_experiment_checks_its_selections_before_training(tmp_path):
    cfg = debug.get_config()
    cfg.data.dir = str(tmp_path / "data")
    cfg.train.workdir = str(tmp_path / "run")
    cfg.eval.tasks = (99,)  # past the registry: only the registry knows
    for every, final in ((0, 2), (5, 0)):  # the final test evaluation's, the evaluator's
        cfg.eval.every, cfg.eval.final_episodes = every, final
        with pytest.raises(ValueError, match="task_id must be in"):
            experiment.run(cfg)
    assert not os.listdir(tmp_path)  # no dataset built, no workdir


# --- real MJX rollouts (one env per scene, shared) -------------------------------------------
@pytest.fixture(scope="module")
def envs():
    return rollout_lib.EnvCache()


@pytest.mark.slow
def test_random_agent_scores_zero(envs):
    # Both scenes, compiled and rolled out in two threads (the accelerator default), in order.
    r = rollout_lib.evaluate(lambda env: agents.random_agent(), [0, 4, 10], episodes=2,
                             split="test", max_steps=SHORT, envs=envs, scene_workers=2)
    np.testing.assert_array_equal(r.task_id, [0, 0, 4, 4, 10, 10])
    assert r.success.sum() == 0
    assert np.all(r.length == SHORT + rollout_lib.NUM_WAIT_STEPS)
    s = metrics.summarize(r)
    assert s["overall"]["success_rate"] == 0.0 and s["overall"]["mean_jerk_joint"] > 0
    assert s["overall"]["mean_jerk_action"] > 0
    # One scene at a time reuses the compiled programs and gives the same episodes.
    again = rollout_lib.evaluate(lambda env: agents.random_agent(), [0, 4, 10], episodes=2,
                                 split="test", max_steps=SHORT, envs=envs, scene_workers=1)
    np.testing.assert_array_equal(again.joint_target, r.joint_target)
    with pytest.raises(ValueError, match="scene_workers"):
        rollout_lib.evaluate(lambda env: agents.random_agent(), [0], episodes=1, envs=envs,
                             scene_workers=0)


@pytest.mark.slow
def test_expert_succeeds_through_the_same_path(envs, tmp_path):
    # The spatial experts solve tasks 0 and 4 within 100 steps (tests/test_experts.py); the
    # jerk floor of the paper tables is this evaluation, written as a policy's is.
    res = pipeline.run_expert(["0", "4"], episodes=2, max_steps=SHORT, out=str(tmp_path),
                              envs=envs, log=lambda m: None)
    eps, s = res["episodes"], res["summary"]
    assert eps["task_id"] == [0, 0, 4, 4] and eps["seed"] == (
        tasks.seeds(0, "test", 2).tolist() + tasks.seeds(4, "test", 2).tolist())
    assert np.mean(eps["success"]) >= 0.5, eps["success"]
    assert all(n < SHORT + rollout_lib.NUM_WAIT_STEPS
               for n, ok in zip(eps["length"], eps["success"]) if ok)
    assert np.isfinite(s["overall"]["mean_jerk_joint"])
    assert 0 < s["overall"]["mean_jerk_action"] < 8 * np.sqrt(6)  # |Δ³a| <= 8 per dim
    assert "sampler" not in res and res["settings"]["agent"] == "expert"
    with open(tmp_path / "results.json") as f:
        assert json.load(f)["episodes"] == eps


@pytest.mark.slow
def test_expert_on_libero_initial_states(envs, tmp_path):
    # The program of the test above (same agent, batch and horizon: only the reset to the
    # precomputed qpos compiles), started from LIBERO's states 0 and 1 of tasks 0 and 4.
    res = pipeline.run_expert(["0", "4"], episodes=2, max_steps=SHORT, out=str(tmp_path),
                              envs=envs, log=lambda m: None, init_states="libero")
    eps = res["episodes"]
    assert res["settings"]["init_states"] == eps["init_states"] == "libero"
    assert "LIBERO's initial states" in res["title"]
    assert eps["task_id"] == [0, 0, 4, 4]
    assert np.mean(eps["success"]) >= 0.5, eps["success"]
    runner = envs.runner("kitchen_table")
    qpos = libero_states.episode_qpos([0, 4], 2)
    reset = [v for k, v in runner.executables.items() if k[0] is runner.reset_to]
    assert len(reset) == 1  # the traced qpos table: one reset program, whatever the rows
    states = reset[0](jnp.asarray(qpos), jnp.asarray([0, 0, 4, 4], jnp.int32))
    np.testing.assert_array_equal(np.asarray(states.data.qpos), qpos)
    with open(tmp_path / "results.json") as f:
        assert json.load(f)["settings"]["init_states"] == "libero"


@pytest.fixture(scope="module")
def trained_with_eval(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("eval_train"))
    cfg = debug.get_config()
    cfg.data.dir = os.path.join(tmp, "data")
    cfg.train.workdir = os.path.join(tmp, "run")
    cfg.train.steps, cfg.train.log_every, cfg.train.ckpt_every = 30, 10, 30
    cfg.eval.every = 30
    cfg.eval.tasks = (0,)
    cfg.eval.episodes_per_task = 2
    cfg.eval.max_steps = 10
    cfg.eval.final_episodes = 2
    return cfg, experiment.run(cfg)


@pytest.mark.slow
def test_training_logs_evaluation(trained_with_eval):
    cfg, _ = trained_with_eval
    records = log_lib.read_metrics(cfg.train.workdir)
    assert [r["step"] for r in records] == [10, 20, 30]
    assert "eval/success" not in records[0]
    assert 0.0 <= records[-1]["eval/success"] <= 1.0
    assert "eval/success/spatial" in records[-1] and "loss" in records[-1]


@pytest.mark.slow
def test_training_ends_with_the_test_evaluation_of_its_bundle(trained_with_eval):
    cfg, result = trained_with_eval
    with open(os.path.join(cfg.train.workdir, "eval", "results.json")) as f:
        saved = json.load(f)
    assert saved["settings"]["split"] == "test" and saved["settings"]["task_ids"] == [0]
    assert saved["settings"]["checkpoint"] == result["export"]
    assert saved["summary"]["overall"]["episodes"] == 2
    assert result["eval"]["success_rate"] == saved["summary"]["overall"]["success_rate"]
    assert saved["provenance"]["versions"]["mujoco-mjx"] == provenance.versions()["mujoco-mjx"]


@pytest.mark.slow
def test_trained_policy_end_to_end_and_reruns_bit_for_bit(trained_with_eval, tmp_path):
    cfg, result = trained_with_eval
    out = str(tmp_path / "eval")
    res = pipeline.run(cfg.train.workdir, tasks=["0"], episodes=2, split="validation",
                       max_steps=10, out=out, log=lambda m: None)
    assert res["summary"]["overall"]["episodes"] == 2
    with open(os.path.join(out, "results.json")) as f:
        saved = json.load(f)
    assert saved["settings"]["task_ids"] == [0] and saved["settings"]["deterministic"] is True
    assert saved["summary"]["tasks"][0]["instruction"] == tasks.instruction(0)
    assert saved["episodes"]["task_id"] == [0, 0] and len(saved["episodes"]["success"]) == 2
    # The bundle's guidance is STB-CFG: its sampler diagnostics, per frequency k, pooled over
    # the 2 chunks of each episode's 10 agent steps.
    sampler = saved["sampler"]
    assert sampler["chunks"] == 4 and len(sampler["clip_rate"]) == len(
        sampler["reference_radius"]) == cfg.data.horizon
    assert all(0 <= c <= 1 for c in sampler["clip_rate"])
    with open(os.path.join(out, "results.md")) as f:
        text = f.read()
    assert "**overall**" in text and "### sampler diagnostics (4 chunks)" in text
    # The same bundle, seeds and settings give the same episodes bit for bit: in a fresh EnvCache
    # (traced anew; compiled anew or served by the persistent cache), then again in its programs.
    policy = policy_lib.load(result["export"])
    envs = rollout_lib.EnvCache()
    runs = [pipeline.evaluate_policy(policy, [0], 2, "validation", max_steps=10, envs=envs)[1]
            for _ in range(2)]
    columns = ("task_id", "seed", "success", "length", "jerk_joint", "jerk_action")
    assert all(np.isfinite(saved["episodes"][c]).all() for c in columns[-2:])
    for r in runs:
        outcomes = metrics.episode_outcomes(r)
        for column in columns:
            np.testing.assert_array_equal(outcomes[column], saved["episodes"][column],
                                          err_msg=column)
    np.testing.assert_array_equal(runs[1].joint_target, runs[0].joint_target)


@pytest.mark.slow
def test_bundles_of_one_architecture_share_an_env_caches_programs(trained_with_eval, tmp_path):
    """The paper tables' runs of one architecture evaluate in one EnvCache: another bundle
    (here a copy) compiles nothing, and two evaluations at once in threads compile once."""
    _, result = trained_with_eval
    copy = str(shutil.copytree(result["export"], tmp_path / "copy"))
    envs, lines = rollout_lib.EnvCache(), {}
    runs = {}
    for name, bundle in (("first", result["export"]), ("copy", copy)):
        lines[name] = []
        runs[name] = pipeline.run(bundle, tasks=["0"], episodes=2, split="validation",
                                  max_steps=10, log=lines[name].append, envs=envs)
    compiled = {k: [m for m in v if "compiling rollout" in m] for k, v in lines.items()}
    assert len(compiled["first"]) == 1 and compiled["copy"] == []
    assert runs["copy"]["episodes"] == runs["first"]["episodes"]
    # Two policies of that architecture at once in a fresh cache: one compile, the same episodes
    fresh, log = rollout_lib.EnvCache(), []
    policies = [policy_lib.load(b) for b in (result["export"], copy)]
    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        both = list(pool.map(lambda p: pipeline.evaluate_policy(
            p, [0], 2, "validation", max_steps=10, envs=fresh, log=log.append)[1], policies))
    assert sum("compiling rollout" in m for m in log) == 1
    np.testing.assert_array_equal(both[0].joint_target, both[1].joint_target)
    np.testing.assert_array_equal(
        metrics.episode_outcomes(both[0])["success"], runs["first"]["episodes"]["success"])


def test_sweep_ties_go_to_the_smaller_value_in_any_grid_order():
    rows = [{"lambda0": 2.0, "success_rate": 0.5}, {"lambda0": 0.5, "success_rate": 0.5},
            {"lambda0": 1.0, "success_rate": 0.4}]
    assert sweep_lib._best(rows, "lambda0") == 0.5
    rows[2]["success_rate"] = 0.6
    assert sweep_lib._best(rows, "lambda0") == 1.0


def test_side_by_side_settings_are_checked_before_anything_compiles():
    agent = Agent(None, None, {"sampler": {"lambda0": 1.0, "beta": 1.0}})
    scaled = agents.with_scales(agent, np.ones(4), np.full(4, np.inf))
    assert scaled.params["sampler"]["beta"].shape == (4,)
    with pytest.raises(ValueError, match="one shape"):
        agents.with_scales(agent, np.ones(4), np.ones(3))
    with pytest.raises(ValueError, match="replicas must be a positive integer"):
        rollout_lib.evaluate(lambda env: agent, [0], 1, replicas=0)
    with pytest.raises(ValueError, match="without videos or perturbations"):
        rollout_lib.evaluate(lambda env: agent, [0], 1, videos=1, replicas=2)
    with pytest.raises(ValueError, match="1 to width=2 settings, got 3"):
        rollout_lib.evaluate_scales(lambda env: agent, [(1, 1)] * 3, [0], 1, width=2)
    # the episodes of a scene's batch (one replica): the tasks of that scene only
    spatial = [t for t in range(3) if tasks.get(t).scene == tasks.get(0).scene]
    assert rollout_lib.scene_episodes(range(3), 5, tasks.get(0).scene) == 5 * len(spatial)


@pytest.mark.slow
def test_sweep_selects_on_validation_then_tests(trained_with_eval, tmp_path):
    cfg, _ = trained_with_eval
    out = str(tmp_path / "sweep")
    envs = rollout_lib.EnvCache()  # every evaluation here: programs traced once
    res = pipeline.run(cfg.train.workdir, tasks=["0"], episodes=2, split="validation",
                       max_steps=10, do_sweep=True, lambda0s=(0.0, 1.0), betas=(0.5, 2.0),
                       out=out, log=lambda m: None, envs=envs)
    sw = res["sweep"]
    assert [r["lambda0"] for r in sw["lambda0"]] == [0.0, 1.0]
    assert all(r["beta"] == float("inf") for r in sw["lambda0"])  # stage 1: plain CFG
    assert {r["lambda0"] for r in sw["beta"]} == {sw["selected"]["lambda0"]}
    assert sw["selected"]["beta"] in (0.5, 2.0)
    assert res["settings"]["lambda0"] == sw["selected"]["lambda0"]
    with open(os.path.join(out, "results.md")) as f:
        assert "validation sweep" in f.read()
    # A stage's points run side by side in one batch (per-episode scales), each as an
    # evaluation of its own up to float rounding (a batch of another size): the test run here
    # is the selected point's, on the same states.
    def same_episodes(a, b):
        a, b = a["overall"], b["overall"]
        assert (a["successes"], a["mean_length"]) == (b["successes"], b["mean_length"])
        for jerk_key in ("mean_jerk_joint", "mean_jerk_action"):
            np.testing.assert_allclose(a[jerk_key], b[jerk_key], rtol=1e-4)
    chosen = [r for r in sw["beta"] if r["beta"] == sw["selected"]["beta"]][0]
    same_episodes(chosen["summary"], res["summary"])
    # Each point keeps its sampler diagnostics: whether beta clipped at all (stage 1's beta =
    # inf never does), as the test evaluation of the chosen point measures them.
    horizon = len(res["sampler"]["clip_rate"])
    for row in sw["lambda0"] + sw["beta"]:
        assert len(row["sampler"]["clip_rate"]) == horizon and row["sampler"]["chunks"] > 0
    assert all(c == 0 for r in sw["lambda0"] for c in r["sampler"]["clip_rate"])
    np.testing.assert_allclose(chosen["sampler"]["clip_rate"], res["sampler"]["clip_rate"],
                               atol=0.02)
    policy = policy_lib.load(res["settings"]["checkpoint"])
    jerks = set()
    for row in sw["lambda0"]:
        alone, _ = pipeline.evaluate_policy(policy, [0], 2, "validation", "stb", row["lambda0"],
                                            row["beta"], max_steps=10, envs=envs)
        same_episodes(alone, row["summary"])
        jerks.add(round(row["summary"]["overall"]["mean_jerk_joint"], 3))
    assert len(jerks) == 2  # the points' scales reached their own episodes
    # Each finished stage is kept: a killed sweep resumes at the stage it had not finished.
    progress = os.path.join(out, pipeline.SWEEP_PROGRESS)
    with open(progress) as f:
        saved = json.load(f)
    assert [r["lambda0"] for r in saved["lambda0"]] == [0.0, 1.0]
    del saved["beta"]
    with open(progress, "w") as f:
        json.dump(saved, f)
    log = []
    again = pipeline.run(cfg.train.workdir, tasks=["0"], episodes=2, split="validation",
                         max_steps=10, do_sweep=True, lambda0s=(0.0, 1.0), betas=(0.5, 2.0),
                         out=out, log=log.append, envs=envs)
    assert any("lambda0 stage: kept" in m for m in log)
    assert not any("beta stage: kept" in m for m in log)
    assert again["sweep"]["selected"] == sw["selected"]
    assert [r["summary"]["overall"]["mean_jerk_joint"] for r in again["sweep"]["beta"]] == \
        [r["summary"]["overall"]["mean_jerk_joint"] for r in sw["beta"]]
    assert sweep_lib._read_progress(progress, {**saved["settings"], "episodes_per_task": 3}) == {}
    with pytest.raises(ValueError, match="sweep"):
        pipeline.run(cfg.train.workdir, tasks=["0"], episodes=2, guidance="cfg", do_sweep=True)
    # The sweep at its own episodes per task (fewer than the test's), recorded with its grids
    # (4 points x 1 episode: the shapes of the first sweep's program)
    fewer = pipeline.run(cfg.train.workdir, tasks=["0"], episodes=2, split="validation",
                         max_steps=10, do_sweep=True, lambda0s=(0.0, 0.5, 1.0, 2.0),
                         betas=(2.0,), sweep_episodes=1, log=lambda m: None, envs=envs)
    rows = fewer["sweep"]["lambda0"] + fewer["sweep"]["beta"]
    assert [r["summary"]["overall"]["episodes"] for r in rows] == [1] * 5
    assert fewer["summary"]["overall"]["episodes"] == 2
    assert fewer["settings"]["sweep"] == {"lambda0s": [0.0, 0.5, 1.0, 2.0], "betas": [2.0],
                                          "episodes_per_task": 1}
    with pytest.raises(ValueError, match="add --sweep"):
        pipeline.check_request(cfg.train.workdir, tasks=["0"], sweep_episodes=1)
    with pytest.raises(ValueError, match="episodes per task must be an integer in"):
        pipeline.check_request(cfg.train.workdir, tasks=["0"], do_sweep=True, sweep_episodes=0)


def test_eval_py_bad_flags_are_one_line(tmp_path):
    """Bad settings, selections and paths are one FATAL line before JAX starts, not a
    traceback."""
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for flags, needle in ((["--num_steps=0"], "num_steps must be a positive integer, got 0"),
                          (["--lambda0=nan"], "lambda0 must be a finite number >= 0, got nan"),
                          (["--beta=-1"], "beta must be >= 0"),
                          (["--tasks=999"], "999"),
                          (["--init_states=libero", "--episodes=51"],
                           "episodes per task must be in [1, 50], got 51"),
                          ([], "neither an export bundle nor a train workdir")):
        proc = subprocess.run([sys.executable, "eval.py", "--checkpoint", str(tmp_path), *flags],
                              capture_output=True, text=True, timeout=300, cwd=root)
        assert proc.returncode == 1, proc.stderr
        assert "Traceback" not in proc.stderr, proc.stderr
        fatal = [line for line in proc.stderr.splitlines() if line.startswith("FATAL")]
        assert len(fatal) == 1 and needle in fatal[0], proc.stderr
