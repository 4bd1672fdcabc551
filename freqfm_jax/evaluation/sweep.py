"""The paper's guidance selection on the validation initial states, then the test evaluation.

Stage 1 picks lambda0 with STB-CFG at beta = inf (standard CFG on every dim, so lambda0 is chosen
without the budget); stage 2 freezes it and picks beta. lambda0 and beta are traced params of the
"stb" agent, per episode in a stage (all its points in one batch), so both stages share one
program per scene.
Ties go to the smaller value (less guidance).
"""
import json
import os

from freqfm_jax import files
from freqfm_jax import sampling
from freqfm_jax.evaluation import agents as agents_lib
from freqfm_jax.evaluation import metrics
from freqfm_jax.evaluation import report
from freqfm_jax.evaluation import rollout as rollout_lib
from freqfm_jax.sim import tasks as tasks_lib

# The guidance grids (of this sweep and of the paper tables' jerk study). The paper names none:
# lambda0 "is selected via a validation sweep", then beta "on validation after lambda0 has been
# frozen" (eqs. cfg_residual, stb_projection). STB-CFG clips where b_k > beta R_k (eq.
# stb_scale), and a trained policy's residual sits far inside the reference ball (b_k / R_k
# well below 1 at every k: bench/RESULTS.md), so the beta grid halves from 1, where the budget
# hardly binds, to 1/32, where it binds at every frequency. As many points as lambda0's: both
# stages share one program.
DEFAULT_LAMBDA0S = (0.0, 0.25, 0.5, 1.0, 2.0, 3.0)
DEFAULT_BETAS = (0.03125, 0.0625, 0.125, 0.25, 0.5, 1.0)


def sweep(policy, task_ids, episodes: int, lambda0s=DEFAULT_LAMBDA0S, betas=DEFAULT_BETAS,
          num_steps=None, max_steps=None, envs=None, log=None, deterministic=True,
          progress=None, identity=None):
    """-> {"lambda0": [rows], "beta": [rows], "selected": {lambda0, beta}} on the validation
    split (rows: lambda0, beta, success_rate, summary, sampler: metrics.sampler_diagnostics of
    the point). deterministic: as rollout.evaluate's.

    Each stage evaluates its points side by side in one rollout per scene (rollout.evaluate's
    replicas, per-episode scales): the points meet the same initial states and keys, each as an
    evaluation of its own would, and both stages run one program per scene (the shorter grid
    padded with its last point, whose copy is dropped). progress: a JSON file that keeps each
    finished stage with the settings it ran under (and `identity`, e.g. the checkpoint), so a
    killed sweep resumes at the next stage; None: nothing kept."""
    lambda0s = [float(x) for x in lambda0s]
    betas = [float(x) for x in betas]
    if not lambda0s or not betas:
        raise ValueError("sweep needs at least one lambda0 and one beta")
    for lam in lambda0s:
        sampling.Guidance(lambda0=lam)
    for b in betas:
        sampling.Guidance(beta=b)
    task_ids = [int(t) for t in tasks_lib.check_selection(task_ids, episodes, "validation")]
    envs = envs or rollout_lib.EnvCache()
    guidance = policy.guidance.replace(kind="stb", num_steps=num_steps)
    width = max(len(lambda0s), len(betas))
    settings = {"task_ids": task_ids, "episodes_per_task": int(episodes),
                "lambda0s": lambda0s, "betas": betas, "num_steps": guidance.num_steps,
                "max_steps": max_steps, "deterministic": bool(deterministic),
                "identity": identity}
    kept = _read_progress(progress, settings)
    agent_for = agents_lib.agent_maker(policy, guidance)  # both stages' agents
    radius_sq = policy.sampler_stats.radius_sq

    def score(stage, points):
        if stage in kept:
            if log:
                log(f"[sweep] {stage} stage: kept from {progress}")
            return kept[stage]
        parts = rollout_lib.evaluate_scales(agent_for, points, task_ids, episodes, "validation",
                                            width, max_steps=max_steps, envs=envs, log=log,
                                            deterministic=deterministic)
        rows = []
        for (lam, beta), r in zip(points, parts):
            summary = metrics.summarize(r)
            rate = summary["overall"]["success_rate"]
            if log:
                log(f"[sweep] lambda0={lam:g} beta={beta:g}: validation success "
                    f"{100 * rate:.1f}%")
            # The clip rate tells whether beta acted at all: at gamma_k = 1 everywhere the
            # point is standard CFG bit for bit, and only batch rounding can tell them apart.
            rows.append({"lambda0": lam, "beta": beta, "success_rate": rate,
                         "summary": summary,
                         "sampler": metrics.sampler_diagnostics(r, radius_sq)})
        kept[stage] = rows
        if progress:
            files.write_atomic(progress, report.dumps({"settings": settings, **kept}))
        return rows

    stage1 = score("lambda0", [(lam, float("inf")) for lam in lambda0s])
    best_lam = _best(stage1, "lambda0")
    stage2 = score("beta", [(best_lam, b) for b in betas])
    best_beta = _best(stage2, "beta")
    return {"lambda0": stage1, "beta": stage2,
            "selected": {"lambda0": best_lam, "beta": best_beta}}


def _read_progress(path, settings) -> dict:
    """The stages a killed sweep finished under the same settings ({} when none)."""
    if not path or not os.path.exists(path):
        return {}
    with open(path) as f:
        saved = json.load(f)
    if saved.get("settings") != report.json_plain(settings):
        return {}
    return {stage: [{**row, "lambda0": float(row["lambda0"]), "beta": float(row["beta"])}
                    for row in saved[stage]]  # beta inf was written as "inf"
            for stage in ("lambda0", "beta") if stage in saved}


def _best(rows, key):
    """The row value of the highest success rate; ties to the smaller value, whatever the grid's
    order (less guidance)."""
    return min(rows, key=lambda r: (-r["success_rate"], r[key]))[key]
