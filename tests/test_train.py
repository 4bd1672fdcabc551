"""The training pipeline end to end on the CPU: train, checkpoint, resume, export, shard (a run
killed at random points and resumed: tests/test_faults.py)."""
import json
import os
import subprocess
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest
from flax import nnx

from configs import debug
from freqfm_jax import config as config_lib
from freqfm_jax import data as data_lib
from freqfm_jax import embodiment
from freqfm_jax import policy as policy_lib
from freqfm_jax import sampling
from freqfm_jax.model import ModelConfig, make_velocity_fn, openpi_import
from freqfm_jax.model import tokenizer as tokenizer_lib
from freqfm_jax.model.vision import VisionConfig
from freqfm_jax.observation import Observation
from freqfm_jax.train import logging as log_lib
from freqfm_jax.train import loop
from freqfm_jax.train import sharding as sharding_lib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
STEPS, LOG_EVERY, CKPT_EVERY = 60, 10, 20


def small_config(tmp, name="run", variant="freqfm"):
    cfg = debug.get_config(variant)
    cfg.data.dir = os.path.join(tmp, "data")
    cfg.train.workdir = os.path.join(tmp, name)
    cfg.train.steps = STEPS
    cfg.train.log_every = LOG_EVERY
    cfg.train.ckpt_every = CKPT_EVERY
    return cfg


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    tmp = str(tmp_path_factory.mktemp("train"))
    cfg = small_config(tmp)
    return cfg, loop.train(cfg)


def test_loss_falls_and_everything_is_written(trained):
    cfg, result = trained
    records = log_lib.read_metrics(cfg.train.workdir)
    assert [r["step"] for r in records] == list(range(LOG_EVERY, STEPS + 1, LOG_EVERY))
    losses = [r["loss"] for r in records]
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.8 * losses[0], losses
    assert len(records[-1]["per_freq_loss"]) == cfg.data.horizon
    assert np.asarray(records[-1]["log_scale"]).shape == (cfg.data.horizon, 7)
    # The adaptive objective moves s away from its zero initialisation.
    assert np.abs(np.asarray(records[-1]["log_scale"])[:, :6]).max() > 1e-3
    # ... towards its target log E[l_bar]: the batch mean of l_bar is logged beside it
    lbar = np.asarray(records[-1]["lbar"])
    assert lbar.shape == (cfg.data.horizon, 7) and np.all(lbar > 0)
    assets = os.path.join(cfg.train.workdir, "assets")
    for name in ("stats.json", "config.json", "spectrum.png"):
        assert os.path.getsize(os.path.join(assets, name)) > 0
    assert sorted(os.listdir(os.path.join(cfg.train.workdir, "checkpoints"))) == ["40", "60"]
    assert result["step"] == STEPS
    with open(os.path.join(cfg.train.workdir, "metrics.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_plot_metrics_needs_training_records(tmp_path):
    with pytest.raises(ValueError, match="no training records"):
        log_lib.plot_metrics([{"step": 5, "eval/success": 0.5}], tmp_path / "m.png")
    assert not (tmp_path / "m.png").exists()


def test_exported_policy_samples(trained):
    cfg, result = trained
    policy = policy_lib.load(result["export"])
    ep = data_lib.Episode.from_dict(data_lib.synthetic_episodes(1, seed=123)[0])
    obs = {"instruction": ep.instruction, "state": ep.state[:3],
           "object_state": ep.object_state[:3]}
    a1 = np.asarray(policy.sample(obs, jax.random.key(0)))
    a2 = np.asarray(policy.sample(obs, jax.random.key(0)))
    a3 = np.asarray(policy.sample(obs, jax.random.key(1)))
    assert a1.shape == (3, cfg.data.horizon, 7) and np.all(np.isfinite(a1))
    np.testing.assert_array_equal(a1, a2)
    assert not np.allclose(a1, a3)
    for guidance in ("none", "cfg"):
        a = np.asarray(policy.sample(obs, jax.random.key(0), guidance=guidance))
        assert a.shape == a1.shape and np.all(np.isfinite(a))
    with pytest.raises(ValueError, match="lambda0"):
        policy.sample(obs, jax.random.key(0), lambda0=-1.0)
    # The sampler returns normalised chunks; the policy un-normalises them with its statistics.
    prepared = policy.prepare(obs)
    assert isinstance(prepared, Observation) and prepared.tokens.shape == (3, cfg.data.max_tokens)
    stats, g = policy.stats, policy.guidance
    normalised = prepared._replace(state=stats.state.normalize(prepared.state, stats.normalization))
    model = nnx.merge(policy.graphdef, policy.model_state)
    power = stats.coordinate_power(policy.spec.coords)
    chunk = sampling.sample_chunk(
        make_velocity_fn(model, normalised, guided=True), jax.random.key(0), 3,
        horizon=cfg.data.horizon, action_dim=7, power=power, spec=policy.spec,
        smooth_mask=embodiment.SMOOTH_DIMS, guidance=g.kind, lambda0=g.lambda0, beta=g.beta,
        num_steps=g.num_steps)
    np.testing.assert_allclose(stats.action.unnormalize(np.asarray(chunk), stats.normalization),
                               a1, rtol=1e-4, atol=1e-5)


def test_resume_refuses_a_different_model(trained):
    cfg, _ = trained
    cfg = cfg.copy_and_resolve_references()
    cfg.resume = True
    cfg.model.width = 96
    with pytest.raises(ValueError, match=r"change the run: model.width: recorded 64 vs given 96"):
        loop.train(cfg)


def test_existing_workdir_needs_resume(trained):
    cfg, _ = trained
    with pytest.raises(ValueError, match="resume"):
        loop.train(cfg)


def test_training_calls_the_evaluator_it_is_handed(trained, tmp_path):
    """make_evaluator runs once, before the first step, with the run's model and statistics; its
    evaluate(ema_model_state) runs every eval.every steps and its metrics join the log."""
    reference_cfg, _ = trained
    cfg = small_config(str(tmp_path))
    cfg.data.dir = reference_cfg.data.dir
    cfg.eval.every = 2 * LOG_EVERY
    made, seen = [], []

    def make_evaluator(graphdef, stats, tokenizer):
        made.append((graphdef, stats, tokenizer.vocab_size))
        return lambda model_state: seen.append(model_state) or {"eval/calls": len(seen)}

    loop.train(cfg, make_evaluator)
    assert len(made) == 1 and made[0][1].horizon == cfg.data.horizon
    assert len(seen) == STEPS // cfg.eval.every
    records = log_lib.read_metrics(cfg.train.workdir)
    assert [(r["step"], r.get("eval/calls")) for r in records] == [
        (10, None), (20, 1), (30, None), (40, 2), (50, None), (60, 3)]
    unhanded = small_config(str(tmp_path), name="no_evaluator")
    unhanded.eval.every = LOG_EVERY
    with pytest.raises(ValueError, match="eval.every"):  # asked to evaluate, handed nothing
        loop.train(unhanded)
    assert not os.path.exists(unhanded.train.workdir)


def test_missing_dataset_fails_fast(tmp_path):
    cfg = small_config(str(tmp_path))
    cfg.data.generate_if_missing = False
    with pytest.raises(FileNotFoundError, match="data.dir"):
        loop.prepare_run(cfg)


SHARDED_SCRIPT = r"""
import os, sys, json
sys.path.insert(0, {root!r})
import jax, numpy as np
from configs import debug
from freqfm_jax.train import loop, sharding
assert len(jax.devices()) == 8, jax.devices()
losses, split = {{}}, {{}}
for name, devices, fsdp in (("1", 1, 1), ("8", 8, 1), ("4x2 fsdp", 8, 2)):
    cfg = debug.get_config("freqfm")
    cfg.data.dir = {data!r}
    cfg.train.devices, cfg.train.mesh_fsdp = devices, fsdp
    run = loop.prepare_run(cfg)
    state, out = run["state"], []
    # Parameter leaves whose sharding splits them over the fsdp axis.
    split[name] = sum("fsdp" in str(x.sharding.spec) for x in jax.tree.leaves(state.params))
    for _ in range(3):
        batch = jax.device_put(run["data"].sampler.next_batches(1),
                               sharding.batch_sharding(run["mesh"]))
        state, m = run["step_fn"](state, batch, run["power"])
        out.append(float(m["loss"]))
    losses[name] = out
print(json.dumps(dict(losses=losses, split=split)))
"""


@pytest.mark.slow
def test_sharded_step_matches_one_device(trained):
    cfg, _ = trained
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=8")
    script = SHARDED_SCRIPT.format(root=ROOT, data=cfg.data.dir)
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    losses = out["losses"]
    np.testing.assert_allclose(losses["8"], losses["1"], rtol=1e-5)
    np.testing.assert_allclose(losses["4x2 fsdp"], losses["1"], rtol=1e-5)
    assert losses["1"][0] != losses["1"][1]
    assert out["split"]["1"] == out["split"]["8"] == 0 < out["split"]["4x2 fsdp"]


def test_train_devices_picks_the_first_n_and_refuses_more_than_present():
    cfg = debug.get_config("freqfm")
    cfg.train.devices = 1
    assert sharding_lib.make_mesh(cfg.train).devices.tolist() == [[jax.devices()[0]]]
    cfg.train.devices = len(jax.devices()) + 1
    with pytest.raises(ValueError, match="train.devices"):
        sharding_lib.make_mesh(cfg.train)
    cfg.train.devices = -1
    with pytest.raises(ValueError, match="train.devices"):
        config_lib.validate(cfg)


def test_empty_dataset_fails_fast(tmp_path):
    episode = data_lib.synthetic_episodes(1, seed=0)[0]
    episode["episode_metadata"]["suite"] = "spatial"
    data_lib.write_dataset([episode], str(tmp_path / "data"), "libero_mjx")
    cfg = small_config(str(tmp_path))
    cfg.data.name, cfg.data.generator, cfg.data.suites = "libero_mjx", "mjx", ("goal",)
    cfg.data.generate_if_missing = False
    with pytest.raises(ValueError, match="no episodes of suites"):
        loop.prepare_run(cfg)


def test_steps_in_call_stops_at_log_checkpoint_and_eval_steps():
    cfg = debug.get_config("freqfm")
    cfg.train.steps, cfg.train.log_every, cfg.train.ckpt_every = 50, 10, 25
    cfg.train.steps_per_call = 7
    calls, step = [], 0
    while step < cfg.train.steps:
        calls.append(loop.steps_in_call(step, cfg))
        step += calls[-1]
    assert calls == [7, 3, 7, 3, 5, 5, 7, 3, 7, 3]  # 25: checkpoint, 30: log
    cfg.eval.every, cfg.train.steps_per_call = 4, 100
    assert loop.steps_in_call(0, cfg) == 4 and loop.steps_in_call(9, cfg) == 1


def test_several_updates_per_call_change_no_number(trained):
    """k updates in one jitted call (a lax.scan) = k calls of one update: same state, same loss."""
    cfg, _ = trained
    finals = {}
    for k in (1, 4):
        run = loop.prepare_run(cfg)
        state, sampler = run["state"], run["data"].sampler
        for _ in range(4 // k):
            state, metrics = run["step_fn"](state, sampler.next_batches(k), run["power"])
        finals[k] = (jax.device_get(state.params), float(metrics["loss"]), int(state.step))
    assert finals[1][2] == finals[4][2] == 4
    np.testing.assert_allclose(finals[4][1], finals[1][1], rtol=1e-5)
    for a, b in zip(jax.tree.leaves(finals[4][0]), jax.tree.leaves(finals[1][0])):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


def test_next_batches_stacks_the_next_batches_in_order(trained):
    cfg, _ = trained
    run = loop.prepare_run(cfg)
    sampler = run["data"].sampler
    stacked = sampler.next_batches(3)
    sampler.load_state_dict({"position": 0})
    for i in range(3):
        one = sampler.next_batch()
        for s, value in zip(jax.tree.leaves(stacked), jax.tree.leaves(one), strict=True):
            np.testing.assert_array_equal(s[i], value)
    with pytest.raises(ValueError, match="positive int"):
        sampler.next_batches(0)


def test_the_bundle_carries_the_subword_tokenizer(trained):
    # The run's default tokenizer travels in the bundle; the policy reads the bundle's copy and
    # spells a word no instruction has in pieces, not <unk>.
    cfg, result = trained
    assert cfg.data.tokenizer == "sentencepiece"
    policy = policy_lib.load(result["export"])
    assert policy.tokenizer.path == os.path.join(result["export"], "tokenizer", "tokenizer.model")
    text = "put the zebra in the refrigerator"
    ids, mask = policy.tokenizer.encode(text, cfg.data.max_tokens)
    assert mask.sum() > len(text.split()) and 1 not in ids[mask]  # 1: <unk>
    assert "<unk>" not in policy.tokenizer.pieces(text)
    ep = data_lib.Episode.from_dict(data_lib.synthetic_episodes(1, seed=123)[0])
    actions = np.asarray(policy.sample({"instruction": text, "state": ep.state[:2],
                                        "object_state": ep.object_state[:2]},
                                       jax.random.key(0)))
    assert actions.shape == (2, cfg.data.horizon, 7) and np.all(np.isfinite(actions))


def test_a_run_starts_from_imported_openpi_weights(trained, tmp_path):
    # A random tree of openpi's names and layout at the debug run's shapes (multi-head
    # attention: qkv_einsum), saved as openpi saves it, then model.init_from: the new run's
    # train state holds the imported weights and its first compiled call trains on them.
    cfg, _ = trained
    cfg = cfg.copy_and_resolve_references()
    model_cfg = ModelConfig.from_config(cfg, tokenizer_lib.from_config(cfg).vocab_size)
    tiny_tower = VisionConfig(image_size=16, patch=8, width=16, depth=1, mlp_dim=16,
                              num_heads=2)  # unused by a state policy; openpi's tree has one
    rng = np.random.default_rng(0)
    tree = jax.tree.map(lambda s: (0.2 * rng.normal(size=s.shape)).astype(np.float32),
                        openpi_import.tree_shapes(model_cfg, vision=tiny_tower))
    with ocp.PyTreeCheckpointer() as ckptr:
        ckptr.save(tmp_path / "pi0_debug" / "params", {"params": tree})
    cfg.model.init_from = str(tmp_path / "pi0_debug")
    cfg.train.workdir = str(tmp_path / "from_openpi")
    run = loop.prepare_run(cfg)
    assert run["import_report"].kept == ["null_prefix", "object_in_proj/bias",
                                         "object_in_proj/kernel", "object_slot_embed"]
    params = run["state"].params["model"]
    embedding = tree["PaliGemma"]["llm"]["embedder"]["input_embedding"]
    np.testing.assert_allclose(params["token_embed"]["embedding"][...],
                               embedding * np.sqrt(cfg.model.width), rtol=1e-6)
    qkv = tree["PaliGemma"]["llm"]["layers"]["attn"]["qkv_einsum_1"]["w"]  # [L, 3, N, D, H]
    np.testing.assert_array_equal(params["layers"][1]["expert"]["q_proj"]["kernel"][...],
                                  qkv[1, 0].transpose(1, 0, 2).reshape(cfg.model.expert_width, -1))
    np.testing.assert_array_equal(run["state"].ema["model"]["final_norm"]["scale"][...],
                                  tree["PaliGemma"]["llm"]["final_norm_1"]["scale"])
    batches = jax.device_put(run["data"].sampler.next_batches(loop.steps_in_call(0, cfg)),
                             sharding_lib.batch_sharding(run["mesh"]))
    _, metrics = run["step_fn"](run["state"], batches, run["power"])
    assert np.isfinite(float(metrics["loss"])) and np.isfinite(float(metrics["grad_norm"]))

