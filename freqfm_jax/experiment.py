"""One experiment from its config: train (evaluating as it goes) -> export -> final test evaluation.

    result = experiment.run(cfg)   # what train.py runs

The composition lives here, above both training and evaluation, so that neither imports the
other: training is handed the evaluator built from cfg.eval, and the exported bundle is then
evaluated on the test split exactly as eval.py evaluates it.
"""
import os

from freqfm_jax import config as config_lib
from freqfm_jax.evaluation import pipeline
from freqfm_jax.sim import tasks as tasks_lib
from freqfm_jax.train import loop


def run(cfg, log=loop.progress_write) -> dict:
    """-> loop.train's result, plus "eval" (the test summary's overall row) and "eval_report"
    (its files) when cfg.eval.final_episodes. Every selection is checked before training starts,
    so a bad one fails before anything compiles. log: message sink (default: above the progress
    bar)."""
    config_lib.validate(cfg)
    final_episodes = int(cfg.eval.final_episodes)
    if final_episodes:
        final_tasks = tasks_lib.select_tasks(tuple(cfg.eval.suites), tuple(cfg.eval.tasks))
        tasks_lib.check_selection(final_tasks, final_episodes, "test")
    make_evaluator = pipeline.train_evaluator(cfg, log=log) if cfg.eval.every else None
    with loop.claim_workdir(cfg):  # one run's, from the first step to the final report
        result = loop.train(cfg, make_evaluator)
        if final_episodes:
            final = pipeline.run(result["export"], tasks=final_tasks, episodes=final_episodes,
                                 split="test", guidance=cfg.eval.guidance or None,
                                 max_steps=int(cfg.eval.max_steps) or None,
                                 out=os.path.join(result["workdir"], "eval"), log=log,
                                 deterministic=cfg.eval.deterministic,
                                 init_states=cfg.eval.init_states)
            result["eval"] = final["summary"]["overall"]
            result["eval_report"] = final["paths"]
    return result
