"""The training loop: data -> statistics -> model -> sharded, jitted steps -> checkpoints -> export.

Evaluation during training is handed in (`train(cfg, make_evaluator)`), so this package never
depends on the evaluation code; freqfm_jax.experiment wires the two together.
"""
import json
import os
import time

import jax
import jax.numpy as jnp
from flax import nnx
from tqdm import tqdm

from freqfm_jax import bundle
from freqfm_jax import config as config_lib
from freqfm_jax import embodiment
from freqfm_jax import flow
from freqfm_jax import spectrum
from freqfm_jax.train import data as data_lib
from freqfm_jax.model import ActionExpert, ModelConfig
from freqfm_jax.model.tokenizer import Tokenizer
from freqfm_jax.train import checkpoint as ckpt_lib
from freqfm_jax.train import logging as log_lib
from freqfm_jax.train import optimizer as optimizer_lib
from freqfm_jax.train import sharding as sharding_lib
from freqfm_jax.train import step as step_lib


def build_model(cfg, tokenizer: Tokenizer, seed: int) -> ActionExpert:
    return ActionExpert(ModelConfig.from_config(cfg, tokenizer.vocab_size),
                        rngs=nnx.Rngs(params=seed))


def prepare_run(cfg):
    """Everything a run needs before its first step; fails fast on bad config or data."""
    config_lib.validate(cfg)
    tokenizer = Tokenizer.load()
    train_data = data_lib.load_train_data(cfg, tokenizer)
    mesh = sharding_lib.make_mesh(cfg.train)
    sharding_lib.check_batch_size(cfg.data.batch_size, mesh)
    spec = flow.FlowSpec.from_config(cfg.flow)
    model = build_model(cfg, tokenizer, cfg.seed)
    graphdef, _ = nnx.split(model)
    optimizer = optimizer_lib.make_optimizer(cfg.optim, cfg.train.steps)
    state = step_lib.init_train_state(model, optimizer, cfg.data.horizon,
                                      embodiment.ACTION_DIM, cfg.seed)
    power = jnp.asarray(train_data.stats.coordinate_power(spec.coords), jnp.float32)
    step_fn = step_lib.jit_train_step(
        mesh, state, graphdef=graphdef, spec=spec, smooth_mask=embodiment.SMOOTH_DIMS,
        optimizer=optimizer, ema_decay=cfg.optim.ema_decay)
    state = jax.device_put(state, step_lib.state_shardings(mesh, state))
    return dict(tokenizer=tokenizer, data=train_data, mesh=mesh, spec=spec, graphdef=graphdef,
                state=state, power=power, step_fn=step_fn)


def steps_in_call(step: int, cfg) -> int:
    """Updates in the next jitted call from `step`: train.steps_per_call, cut short at the next
    step that logs, checkpoints, evaluates or ends the run (each distinct length compiles once)."""
    every = [cfg.train.log_every, cfg.train.ckpt_every] + ([cfg.eval.every] if cfg.eval.every
                                                           else [])
    boundary = min([cfg.train.steps] + [(step // n + 1) * n for n in every])
    return min(int(cfg.train.steps_per_call), boundary - step)


def progress_write(message: str) -> None:
    tqdm.write(message)


def train(cfg, make_evaluator=None) -> dict:
    """Runs (or resumes) cfg.train.steps updates and, if cfg.train.export, writes the inference
    bundle to workdir/export. -> {"workdir", "step", "metrics"(, "export")}.

    make_evaluator: required when cfg.eval.every > 0; called once before the first step as
    `make_evaluator(graphdef, stats, tokenizer)` (the run's model structure, dataset statistics
    and tokenizer exist only here) and returning `evaluate(ema_model_state) -> flat metrics`,
    which runs every cfg.eval.every steps and after the last one; its metrics are logged with
    the training metrics. freqfm_jax.experiment hands in the one built from cfg.eval.
    cfg.eval.final_episodes is not read here: the final test evaluation is
    freqfm_jax.experiment.run's."""
    if cfg.eval.every and make_evaluator is None:
        raise ValueError("config field 'eval.every': training evaluates through the evaluator "
                         "it is handed; run freqfm_jax.experiment.run (train.py), or set "
                         "eval.every=0")
    run = prepare_run(cfg)
    workdir = os.path.abspath(cfg.train.workdir)
    cfg_dict = ckpt_lib.config_to_json(cfg)
    checkpointer = ckpt_lib.Checkpointer(workdir, cfg.train.keep_checkpoints)
    state, sampler, stats = run["state"], run["data"].sampler, run["data"].stats
    latest = checkpointer.latest_step()
    if latest is not None and not cfg.resume:
        raise ValueError(
            f"config field 'resume': {workdir} already holds checkpoints (latest step "
            f"{latest}); pass --config.resume=True to continue, or choose another "
            "train.workdir")
    if cfg.resume and latest is not None:
        ckpt_lib.check_model_config(checkpointer.read_config(latest), cfg_dict,
                                    checkpointer.directory)
        restored, data_state = checkpointer.restore(latest, bundle.abstract_like(state))
        state = jax.device_put(restored, step_lib.state_shardings(run["mesh"], state))
        sampler.load_state_dict(data_state)
        print(f"resumed from step {latest} of {checkpointer.directory}")
    start = int(state.step)

    assets = os.path.join(workdir, "assets")
    os.makedirs(assets, exist_ok=True)
    stats.save(os.path.join(assets, "stats.json"))
    with open(os.path.join(assets, "config.json"), "w") as f:
        json.dump(cfg_dict, f, indent=2)
    spectrum.plot_spectrum(stats, os.path.join(assets, "spectrum.png"),
                           title=cfg.data.name)

    evaluator = None
    if cfg.eval.every:  # built before the first step
        evaluator = make_evaluator(run["graphdef"], stats, run["tokenizer"])
    logger = log_lib.MetricsLogger(workdir, resume_from=start if cfg.resume else None)
    batch_sharding = sharding_lib.batch_sharding(run["mesh"])
    last = {}
    progress = tqdm(initial=start, total=cfg.train.steps, desc=f"train {cfg.variant}",
                    dynamic_ncols=True)
    t0 = time.perf_counter()
    step = start
    while step < cfg.train.steps:
        k = steps_in_call(step, cfg)
        batches = jax.device_put(sampler.next_batches(k), batch_sharding)
        state, metrics = run["step_fn"](state, batches, run["power"])
        done = step = step + k
        progress.update(k)
        evaluated = {}
        if evaluator and (done % cfg.eval.every == 0 or done == cfg.train.steps):
            evaluated = evaluator(state.ema["model"])
        if done % cfg.train.log_every == 0 or done == cfg.train.steps:
            last = jax.device_get(metrics)
            last["steps_per_s"] = (done - start) / (time.perf_counter() - t0)
            logger.log(done, {**last, **evaluated}, progress)
        elif evaluated:
            logger.log(done, evaluated, progress)
        if done % cfg.train.ckpt_every == 0 or done == cfg.train.steps:
            checkpointer.save(done, state, sampler.state_dict(), cfg_dict, stats.to_json())
    progress.close()
    checkpointer.close()
    logger.close()
    log_lib.plot_metrics(log_lib.read_metrics(workdir), os.path.join(workdir, "metrics.png"),
                         title=f"{cfg.variant}, {cfg.model.backbone}")
    result = {"workdir": workdir, "step": int(state.step), "metrics": last}
    if cfg.train.export:
        result["export"] = bundle.write(os.path.join(workdir, bundle.WORKDIR_EXPORT),
                                        state.ema["model"], cfg_dict, stats)
    return result
