"""Evaluation metrics: success rates with 95% Wilson intervals, mean absolute jerk (of the
joints and of the actions), lengths, the guided sampler's diagnostics.

Jerk (docs/design.md §5), two measures, each per episode over the steps the agent executed (the
wait steps, which only hold the home pose, are left out), then averaged over episodes:
  - "joint": the time average of ||Δ³q_t||_2 / dt³ over the commanded arm joint targets q_t [7],
    in rad/s³;
  - "action": the time average of ||Δ³a_t||_2 over the executed normalised actions a_t (LIBERO's
    [-1, 1] units, clipped as the env executes them) of the six arm (delta-pose) dims, per
    control step, without dt: the paper's "mean absolute jerk of the executed arm trajectories
    ... the time-averaged l2 norm of the third-order difference" (its 0.442 -> 0.193). The
    gripper, a discrete open / close command, is left out.
Δ³x_t (freqfm_jax/jerk.py) is zero on constant, linear and quadratic trajectories and x_t = c t³
(t in steps) has jerk 6 |c| (/ dt³ for the joints).
"""
import math

import numpy as np

from freqfm_jax import embodiment
from freqfm_jax.jerk import trajectory_jerk
from freqfm_jax.sim import physics
from freqfm_jax.sim import tasks as tasks_lib

Z95 = 1.959963984540054  # standard normal quantile at 0.975


def wilson_interval(successes: int, trials: int, z: float = Z95):
    """(low, high) Wilson score interval of a binomial proportion; (0, 1) for 0 trials."""
    if trials <= 0:
        return 0.0, 1.0
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def difference_interval(successes_a: int, trials_a: int, successes_b: int, trials_b: int,
                        z: float = Z95):
    """(low, high) 95% interval of p_a - p_b for two independent binomial proportions:
    Newcombe's hybrid score interval (method 10 of Newcombe 1998), built from the two Wilson
    intervals, so it stays inside [-1, 1] and behaves at 0% / 100%."""
    pa = successes_a / trials_a if trials_a > 0 else 0.0
    pb = successes_b / trials_b if trials_b > 0 else 0.0
    return _newcombe(pa, wilson_interval(successes_a, trials_a, z), pb,
                     wilson_interval(successes_b, trials_b, z))


def _newcombe(pa, interval_a, pb, interval_b):
    """Newcombe's hybrid of two single-proportion intervals -> (low, high) of pa - pb."""
    (la, ua), (lb, ub), d = interval_a, interval_b, pa - pb
    return (max(-1.0, d - math.sqrt((pa - la) ** 2 + (ub - pb) ** 2)),
            min(1.0, d + math.sqrt((ua - pa) ** 2 + (pb - lb) ** 2)))


def mean_rate_interval(successes, trials, z: float = Z95):
    """The unweighted mean of K binomial proportions (LIBERO's average: the mean of the suites'
    success rates, each suite a stratum) -> (mean, low, high). The interval is Wilson's at Kish's
    effective sample size n_eff = p (1 - p) / Var(p), Var(p) = sum_k p_k (1 - p_k) / n_k / K^2,
    capped at the pooled count sum_k n_k (Korn & Graubard 1998): with equal n_k the mean is the
    pooled rate and n_eff >= sum_k n_k (Jensen), so the interval is the pooled counts' Wilson
    interval; with unequal n_k it widens as the small strata weigh in. successes, trials: [K]."""
    k, n = np.asarray(successes, float), np.asarray(trials, float)
    if k.shape != n.shape or k.ndim != 1 or not len(k) or np.any(n <= 0):
        raise ValueError(f"mean_rate_interval needs [K] successes and positive trials, got "
                         f"{successes} / {trials}")
    rates = k / n
    p, total = float(rates.mean()), float(n.sum())
    var = float(np.sum(rates * (1 - rates) / n)) / len(n) ** 2
    n_eff = total if var <= p * (1 - p) / total else p * (1 - p) / var
    return (p, *wilson_interval(p * n_eff, n_eff, z))


def mean_rate_difference_interval(successes_a, trials_a, successes_b, trials_b,
                                  z: float = Z95):
    """(low, high) of mean_k p_a,k - mean_k p_b,k for independent policies: Newcombe's hybrid of
    the two mean_rate_intervals (difference_interval's with one stratum each)."""
    pa, *ia = mean_rate_interval(successes_a, trials_a, z)
    pb, *ib = mean_rate_interval(successes_b, trials_b, z)
    return _newcombe(pa, ia, pb, ib)


JERK_MEASURES = ("joint", "action")  # the per-episode columns jerk_<m>, summary mean_jerk_<m>


def episode_jerks(rollouts, dt: float = physics.CONTROL_DT) -> dict:
    """{"joint": [B], "action": [B]} jerk of each episode over its executed agent steps (module
    docstring); nan if fewer than 4, and "action" nan for rollouts without actions."""
    n = len(rollouts.task_id)
    out = {m: np.full(n, np.nan) for m in JERK_MEASURES}
    arm = np.asarray(embodiment.SMOOTH_DIMS)
    for b in range(n):
        steps = np.flatnonzero(rollouts.executed[b])
        steps = steps[steps >= rollouts.num_wait]
        out["joint"][b] = trajectory_jerk(rollouts.joint_target[b, steps], dt)
        if rollouts.action is not None:
            out["action"][b] = trajectory_jerk(rollouts.action[b, steps][:, arm], 1.0)
    return out


def _mean_finite(x):
    finite = x[np.isfinite(x)]
    return float(np.mean(finite)) if finite.size else float("nan")


def _summary(success, jerks, length):
    n, k = len(success), int(np.sum(success))
    low, high = wilson_interval(k, n)
    return {"episodes": n, "successes": k, "success_rate": k / n if n else float("nan"),
            "ci95": [low, high],
            **{f"mean_jerk_{m}": _mean_finite(jerks[m]) for m in JERK_MEASURES},
            "mean_length": float(np.mean(length)) if n else float("nan"),
            "mean_success_length": (float(np.mean(length[success])) if k
                                    else float("nan"))}


def episode_outcomes(rollouts, jerks=None, dt: float = physics.CONTROL_DT,
                     init_states: str = "registry") -> dict:
    """Per-episode columns {"task_id", "seed", "success" (0/1), "length", "jerk_joint",
    "jerk_action"}, lists in episode order, and "init_states", one string for all of them
    (where the initial states came from: "registry", the seeds' layouts, or "libero", LIBERO's
    own, its episode b of a task starting from LIBERO's state b): what pairs two evaluations on
    identical initial states after the fact (evaluation/paired.py). Columns, not rows, so 1000
    episodes stay a few kB of JSON; jerks (episode_jerks; nan -> None when written) kept to 4
    significant digits. Results written before the action jerk have one column "jerk", the
    joints'; before "init_states", their states are the registry's."""
    jerks = episode_jerks(rollouts, dt) if jerks is None else jerks
    return {"init_states": init_states, "task_id": [int(t) for t in np.asarray(rollouts.task_id)],
            "seed": [int(s) for s in np.asarray(rollouts.seed)],
            "success": [int(bool(x)) for x in np.asarray(rollouts.success)],
            "length": [int(x) for x in np.asarray(rollouts.length)],
            **{f"jerk_{m}": [float(f"{x:.4g}") if math.isfinite(x) else float("nan")
                             for x in np.asarray(jerks[m]).tolist()] for m in JERK_MEASURES}}


def summarize(rollouts, dt: float = physics.CONTROL_DT) -> dict:
    """{"tasks": [per-task rows], "suites": {suite: row}, "overall": row}. A row has episodes,
    successes, success_rate, ci95 [low, high], mean_jerk_joint (rad/s^3), mean_jerk_action
    (normalised action units per step^3), mean_length (env steps, wait steps included),
    mean_success_length; task rows add task_id, suite, name, instruction. Suite and overall
    rates pool their episodes. (Rows written before the action jerk have "mean_jerk", the
    joints'.)"""
    success = np.asarray(rollouts.success, bool)
    length = np.asarray(rollouts.length)
    jerks = episode_jerks(rollouts, dt)
    ids = np.asarray(rollouts.task_id)

    def row(sel):
        return _summary(success[sel], {m: j[sel] for m, j in jerks.items()}, length[sel])
    rows = []
    for t in dict.fromkeys(ids.tolist()):
        task = tasks_lib.get(t)
        rows.append({"task_id": int(t), "suite": task.suite, "name": task.name,
                     "instruction": task.instruction, **row(ids == t)})
    suites = {}
    suite_of = np.array([tasks_lib.get(t).suite for t in ids.tolist()])
    for s in dict.fromkeys(suite_of.tolist()):
        suites[s] = row(suite_of == s)
    return {"tasks": rows, "suites": suites, "overall": row(np.ones(len(ids), bool))}


def sampler_diagnostics(rollouts, radius_sq=None):
    """A guided evaluation's sampler diagnostics pooled over every chunk its episodes sampled
    (Rollouts.sampler): {"chunks": N, "clip_rate": [H] the fraction of (chunk x Euler step)
    solver evaluations with gamma_k < 1 (eq. stb_scale; 0 under standard CFG, which has no
    budget), "w0_norm_minv": [H] mean b_k = ||w0_k||_{M_k^-1}, "w0_norm_l2": [H] mean plain
    ||w0_k||_2 (the CFG residual over smooth dims in model coordinates), "reference_radius": [H]
    R_k (eq. reference_radius) when radius_sq is given, so w0_norm_minv / reference_radius is
    the beta below which STB-CFG clips on average}; None without diagnostics."""
    s = rollouts.sampler
    if s is None:
        return None
    chunks = int(np.sum(s["chunks"]))
    out = {"chunks": chunks}
    for name in ("clip_rate", "w0_norm_minv", "w0_norm_l2"):
        total = np.sum(np.asarray(s[name], np.float64), axis=0)
        out[name] = (total / chunks if chunks else np.full_like(total, np.nan)).tolist()
    if radius_sq is not None:
        out["reference_radius"] = np.sqrt(np.asarray(radius_sq, np.float64)).tolist()
    return out
