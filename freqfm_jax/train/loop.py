"""The training loop: data -> statistics -> model -> sharded, jitted steps -> checkpoints -> export.

Evaluation during training is handed in (`train(cfg, make_evaluator)`), so this package never
depends on the evaluation code; freqfm_jax.experiment wires the two together.

A run holds its workdir's lock (train/workdir.py) from start to export. The loss and gradient
norm are checked to be finite at every log step and before every checkpoint, and the whole train
state before every checkpoint (the export follows the last one): a non-finite value stops the run
with NonFiniteError naming the step, before anything of that step is saved, so the checkpoints on
disk stay those of the last good step.
"""
import contextlib
import dataclasses
import json
import math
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
from freqfm_jax.model import openpi_import
from freqfm_jax.model import tokenizer as tokenizer_lib
from freqfm_jax.model.tokenizer import Tokenizer
from freqfm_jax.train import checkpoint as ckpt_lib
from freqfm_jax.train import logging as log_lib
from freqfm_jax.train import optimizer as optimizer_lib
from freqfm_jax.train import sharding as sharding_lib
from freqfm_jax.train import step as step_lib
from freqfm_jax.train import workdir as workdir_lib

CHECKED_METRICS = ("loss", "grad_norm")  # scalars the run stops on when not finite
INIT_FROM_FILE = "init_from.json"  # under workdir/assets: what model.init_from imported


class NonFiniteError(workdir_lib.RunError, FloatingPointError):
    """The run produced a non-finite loss, gradient norm or train state."""


def build_model(cfg, tokenizer: Tokenizer, seed: int) -> ActionExpert:
    return ActionExpert(ModelConfig.from_config(cfg, tokenizer.vocab_size),
                        rngs=nnx.Rngs(params=seed))


def import_openpi(model: ActionExpert, path) -> openpi_import.ImportReport:
    """Replaces the model's parameters by the openpi checkpoint's at `path` (in place; the
    mapping and what it leaves: model/openpi_import.py) and prints what it did."""
    _, state = nnx.split(model)
    state, report = openpi_import.import_params(openpi_import.restore(path), state, model.config)
    nnx.update(model, state)
    print(f"model.init_from {os.path.abspath(path)}:\n{report.summary()}")
    return report


def prepare_run(cfg):
    """Everything a run needs before its first step; fails fast on bad config or data."""
    config_lib.validate(cfg)
    tokenizer = tokenizer_lib.from_config(cfg)
    init_from = "" if cfg.resume else cfg.model.get("init_from", "")  # a resume has its weights
    if init_from:  # the checkpoint's shapes, from its metadata, before any data is read
        openpi_import.check(openpi_import.restore_shapes(init_from),
                            ModelConfig.from_config(cfg, tokenizer.vocab_size))
    train_data = data_lib.load_train_data(cfg, tokenizer)
    mesh = sharding_lib.make_mesh(cfg.train)
    sharding_lib.check_batch_size(cfg.data.batch_size, mesh)
    spec = flow.FlowSpec.from_config(cfg.flow)
    model = build_model(cfg, tokenizer, cfg.seed)
    import_report = import_openpi(model, init_from) if init_from else None
    graphdef, _ = nnx.split(model)
    optimizer = optimizer_lib.make_optimizer(cfg.optim, cfg.train.steps)
    state = step_lib.init_train_state(model, optimizer, cfg.data.horizon,
                                      embodiment.ACTION_DIM, cfg.seed)
    power = jnp.asarray(train_data.stats.coordinate_power(spec.coords), jnp.float32)
    step_fn = step_lib.jit_train_step(
        mesh, state, graphdef=graphdef, spec=spec, smooth_mask=embodiment.SMOOTH_DIMS,
        optimizer=optimizer, ema_decay=cfg.optim.ema_decay,
        images_fn=data_lib.image_fn(cfg, train_data.scenes, train_data.sampler.scene_counts))
    state = jax.device_put(state, step_lib.state_shardings(mesh, state))
    return dict(tokenizer=tokenizer, data=train_data, mesh=mesh, spec=spec, graphdef=graphdef,
                state=state, power=power, step_fn=step_fn, import_report=import_report)


def steps_in_call(step: int, cfg) -> int:
    """Updates in the next jitted call from `step`: train.steps_per_call, cut short at the next
    step that logs, checkpoints, evaluates or ends the run (each distinct length compiles once)."""
    every = [cfg.train.log_every, cfg.train.ckpt_every] + ([cfg.eval.every] if cfg.eval.every
                                                           else [])
    boundary = min([cfg.train.steps] + [(step // n + 1) * n for n in every])
    return min(int(cfg.train.steps_per_call), boundary - step)


def progress_write(message: str) -> None:
    tqdm.write(message)


def claim_workdir(cfg):
    """The lock on cfg.train.workdir for the run's life (a context manager), after checking
    that resume=True has a run to resume: it fails rather than silently start afresh."""
    workdir = os.path.abspath(cfg.train.workdir)
    if cfg.resume and not ckpt_lib.has_checkpoint(workdir):
        why = ("does not exist" if not os.path.isdir(workdir) else
               "holds no checkpoint (empty, or killed before its first checkpoint)")
        raise workdir_lib.ResumeRefused(
            f"config field 'resume': train.workdir {workdir} {why}, so there is no run to "
            "resume; check train.workdir, or set resume=False to start a new run")
    return workdir_lib.WorkdirLock(workdir)


@jax.jit
def _finite_parts(state):
    """{part: all its floating-point leaves are finite} for the parts of the train state."""
    def finite(tree):
        leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
                  if jnp.issubdtype(x.dtype, jnp.inexact)]
        return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)
    return {part: finite(getattr(state, part)) for part in ("params", "opt_state", "ema")}


def _diverged(step, what, checkpointer):
    checkpointer.wait()  # the last good checkpoint may still be being written
    good = checkpointer.latest_step()
    kept = (f"the last good checkpoint is step {good} in {checkpointer.directory}" if good
            is not None else "no checkpoint was written")
    return NonFiniteError(
        f"training diverged at step {step}: {what}. Nothing of this step was saved; {kept}. "
        "Lower optim.lr, raise optim.warmup_steps or check the dataset, and train again in a "
        "new train.workdir (a resume would repeat the same steps)")


def check_finite_metrics(step, metrics, checkpointer) -> None:
    bad = [f"{k} is {float(metrics[k])}" for k in CHECKED_METRICS
           if not math.isfinite(float(metrics[k]))]
    if bad:
        raise _diverged(step, ", ".join(bad), checkpointer)


def check_finite_state(step, state, checkpointer) -> None:
    parts = jax.device_get(_finite_parts(state))
    bad = [part for part, ok in parts.items() if not ok]
    if bad:
        raise _diverged(step, f"the train state holds non-finite values (in {', '.join(bad)})",
                        checkpointer)


def _restore(cfg, run, checkpointer, cfg_dict, workdir):
    """Resumes from the newest intact checkpoint -> (state, allowed config changes)."""
    changes = {}

    def check(step, recorded):
        changes.update(workdir_lib.check_resume(recorded, cfg_dict, checkpointer.directory, step))

    abstract = bundle.abstract_like(run["state"])
    step, state, data_state, recorded, recorded_stats = checkpointer.restore_newest_intact(
        abstract, check)
    given_stats = json.loads(run["data"].stats.to_json())
    if recorded_stats != given_stats:
        fields = sorted(k for k in set(recorded_stats) | set(given_stats)
                        if recorded_stats.get(k) != given_stats.get(k))
        raise workdir_lib.ResumeRefused(
            f"cannot resume {checkpointer.directory}: the dataset {cfg.data.name!r} under "
            f"{os.path.abspath(cfg.data.dir)} is not the recorded run's (its statistics differ "
            f"in {', '.join(fields)}); point data.dir at the run's dataset, or start a new run "
            "in another train.workdir")
    workdir_lib.check_recorded_config(os.path.join(workdir, "assets", "config.json"), recorded)
    run["data"].sampler.load_state_dict(data_state)
    print(f"resumed from step {step} of {checkpointer.directory}")
    return jax.device_put(state, step_lib.state_shardings(run["mesh"], run["state"])), changes


def train(cfg, make_evaluator=None) -> dict:
    """Runs (or resumes) cfg.train.steps updates and, if cfg.train.export, writes the inference
    bundle to workdir/export. -> {"workdir", "step", "metrics"(, "export")}.

    make_evaluator: required when cfg.eval.every > 0; called once before the first step as
    `make_evaluator(graphdef, stats, tokenizer)` (the run's model structure, dataset statistics
    and tokenizer exist only here) and returning `evaluate(ema_model_state) -> flat metrics`,
    which runs every cfg.eval.every steps and after the last one; its metrics are logged with
    the training metrics. freqfm_jax.experiment hands in the one built from cfg.eval.
    cfg.eval.final_episodes is not read here: the final test evaluation is
    freqfm_jax.experiment.run's.

    resume=True continues the recorded run exactly (train/workdir.py lists the fields it may
    change); raises workdir.RunError subclasses for a busy workdir, a refused resume, no intact
    checkpoint or a diverged run."""
    if cfg.eval.every and make_evaluator is None:
        raise ValueError("config field 'eval.every': training evaluates through the evaluator "
                         "it is handed; run freqfm_jax.experiment.run (train.py), or set "
                         "eval.every=0")
    config_lib.validate(cfg)
    with claim_workdir(cfg):
        return _train(cfg, make_evaluator)


def _train(cfg, make_evaluator) -> dict:
    run = prepare_run(cfg)
    workdir = os.path.abspath(cfg.train.workdir)
    cfg_dict = ckpt_lib.config_to_json(cfg)
    bundle.remove_stale_temps(workdir)  # the export temp dirs of a killed run
    checkpointer = ckpt_lib.Checkpointer(workdir, cfg.train.keep_checkpoints)
    state, sampler, stats = run["state"], run["data"].sampler, run["data"].stats
    latest = checkpointer.latest_step()
    if latest is not None and not cfg.resume:
        raise workdir_lib.ResumeRefused(
            f"config field 'resume': {workdir} already holds checkpoints (latest step "
            f"{latest}); pass --config.resume=True to continue, or choose another "
            "train.workdir")
    assets = os.path.join(workdir, "assets")
    os.makedirs(assets, exist_ok=True)
    if cfg.resume:
        state, changes = _restore(cfg, run, checkpointer, cfg_dict, workdir)
        workdir_lib.record_resume(workdir, int(state.step), changes)
    else:  # a new run: its own record, none of an earlier one's
        workdir_lib.write_json(os.path.join(assets, "config.json"), cfg_dict)
        if run["import_report"] is not None:
            workdir_lib.write_json(os.path.join(assets, INIT_FROM_FILE),
                                   dataclasses.asdict(run["import_report"]))
        if os.path.exists(os.path.join(assets, workdir_lib.RESUMES_FILE)):
            os.remove(os.path.join(assets, workdir_lib.RESUMES_FILE))
    start = int(state.step)
    if not cfg.resume or not os.path.exists(os.path.join(assets, "stats.json")):
        stats.save(os.path.join(assets, "stats.json"))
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
    with contextlib.ExitStack() as cleanup:  # on any exit: finish the saves, close the files
        cleanup.callback(checkpointer.close)
        cleanup.callback(logger.close)
        cleanup.callback(progress.close)
        def call_batches(at):  # the batches of the jitted call that starts at step `at`
            if at >= cfg.train.steps:
                return None
            return jax.device_put(sampler.next_batches(steps_in_call(at, cfg)), batch_sharding)

        batches = call_batches(step)
        while step < cfg.train.steps:
            k = int(jax.tree.leaves(batches)[0].shape[0])
            state, metrics = run["step_fn"](state, batches, run["power"])
            done = step = step + k
            # The next call's batches are made while the device runs this one (a recorded
            # dataset's images decode on the host); checkpoints keep the sampler's position
            # before them, so a resume draws them again.
            sampler_state = sampler.state_dict()
            batches = call_batches(done)
            progress.update(k)
            evaluated = {}
            if evaluator and (done % cfg.eval.every == 0 or done == cfg.train.steps):
                evaluated = evaluator(state.ema["model"])
            logs = done % cfg.train.log_every == 0 or done == cfg.train.steps
            if logs:
                last = jax.device_get(metrics)
                last["steps_per_s"] = (done - start) / (time.perf_counter() - t0)
                logger.log(done, {**last, **evaluated}, progress)  # logged first: the record
                check_finite_metrics(done, last, checkpointer)  # shows what diverged
            elif evaluated:
                logger.log(done, evaluated, progress)
            if done % cfg.train.ckpt_every == 0 or done == cfg.train.steps:
                if not logs:
                    check_finite_metrics(done, jax.device_get(
                        {m: metrics[m] for m in CHECKED_METRICS}), checkpointer)
                check_finite_state(done, state, checkpointer)
                checkpointer.save(done, state, sampler_state, cfg_dict, stats.to_json())
    log_lib.plot_metrics(log_lib.read_metrics(workdir), os.path.join(workdir, "metrics.png"),
                         title=f"{cfg.variant}, {cfg.model.backbone}")
    result = {"workdir": workdir, "step": int(state.step), "metrics": last}
    if cfg.train.export:  # the state of the last checkpoint, checked before it was saved
        result["export"] = bundle.write(os.path.join(workdir, bundle.WORKDIR_EXPORT),
                                        state.ema["model"], cfg_dict, stats,
                                        run["tokenizer"].files)
    return result
