"""Paired comparisons of two policies evaluated on the same initial states (numpy only).

An evaluation's results.json holds its per-episode outcomes (metrics.episode_outcomes): task id,
seed (which fixes the initial state), success, length, jerks. Two evaluations pair episode by
episode on (task id, seed); within a training seed the pairs share the state, so the difference
in success is estimated with the state-to-state variation cancelled, which an unpaired interval
cannot do. Statistics:

- McNemar's exact test on the discordant pairs (a succeeds where b fails: n_a; the reverse: n_b):
  under H0 n_a ~ Binomial(n_a + n_b, 1/2); two-sided p = min(1, 2 P(X <= min(n_a, n_b))).
- A paired bootstrap clustered by task: resample the tasks with replacement, then within each
  drawn task (and training seed) the episodes; the statistic is the pooled mean of
  success_a - success_b; the 95% interval is the 2.5 / 97.5 percentiles. It targets a new draw
  of tasks and states; counting the episode noise at both stages, it is conservative when that
  noise dominates the task-to-task variation (tests/test_paired.py measures both regimes).
- The minimum detectable effect (mde): see its docstring.
"""
import math

import numpy as np

from freqfm_jax.sim import tasks as tasks_lib

Z95 = 1.959963984540054  # standard normal quantile at 0.975 (two-sided alpha 0.05)
Z80 = 0.8416212335729143  # standard normal quantile at 0.8 (power 0.8)
BOOTSTRAP_SAMPLES = 4000


class PairingError(ValueError):
    """Two evaluations that did not run on the same initial states."""


def mcnemar_exact(n_a: int, n_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant counts (1.0 when there are none).
    Exact integer arithmetic (math.comb), so it holds for thousands of pairs."""
    n, k = int(n_a) + int(n_b), min(int(n_a), int(n_b))
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1))
    return min(1.0, 2 * tail / 2 ** n)


def mde(pairs: int, discordant_rate: float, z_alpha: float = Z95, z_power: float = Z80):
    """Smallest difference in success detectable at two-sided alpha (z_alpha) with power
    (z_power) by a paired test on `pairs` independent pairs whose discordant rate is psi.

    Connor's (1987) sample size for paired proportions,
        N = (z_a sqrt(psi) + z_b sqrt(psi - d^2))^2 / d^2,
    solved for d (a quadratic in d):
        d = sqrt(psi) K,  K = (z_a sqrt(N) + z_b sqrt(N - z_a^2 + z_b^2)) / (N + z_b^2),
    which tends to (z_a + z_b) sqrt(psi / N) for large N. An effect needs at least d discordant
    pairs (psi >= d), so a psi below K^2 gives the floor K^2 (every discordant pair favours one
    policy). None without pairs."""
    n = float(pairs)
    if n <= 0 or discordant_rate is None:
        return None
    k = (z_alpha * math.sqrt(n) + z_power * math.sqrt(max(0.0, n - z_alpha ** 2 + z_power ** 2))
         ) / (n + z_power ** 2)
    return min(1.0, max(math.sqrt(discordant_rate) * k, k * k))


def _keys(episodes):
    keys = zip((int(t) for t in episodes["task_id"]), (int(s) for s in episodes["seed"]))
    if episodes.get("instance") is None:
        return list(keys)
    return [(*k, str(i)) for k, i in zip(keys, episodes["instance"])]


def _key_text(k):
    return f"task {k[0]}, seed {k[1]}" + (f", instance {k[2]}" if len(k) > 2 else "")


def pair(episodes_a: dict, episodes_b: dict):
    """Per-episode columns of two evaluations -> (task_id [N], success_a [N], success_b [N]) in
    a's order, matched on (task id, seed), or (task id, seed, instance) where the columns have an
    "instance" (several perturbed instances of one initial state: robustness's "family:level").
    Refuses (PairingError) evaluations whose initial states differ, naming the first episode of
    either that the other lacks."""
    source_a, source_b = (e.get("init_states", "registry") for e in (episodes_a, episodes_b))
    if source_a != source_b:  # the same (task, seed) starts elsewhere under the other source
        raise PairingError(f"initial states differ: a starts from the {source_a!r} states, b "
                           f"from the {source_b!r} states")
    keys_a, keys_b = _keys(episodes_a), _keys(episodes_b)
    for keys, name in ((keys_a, "a"), (keys_b, "b")):
        if len(set(keys)) != len(keys):
            raise PairingError(f"evaluation {name} repeats an initial state (task, seed)")
    index_b = {k: i for i, k in enumerate(keys_b)}
    for i, k in enumerate(keys_a):
        if k not in index_b:
            raise PairingError(f"initial states differ: episode {i} of a ({_key_text(k)}) "
                               "is not in b")
    if len(keys_b) != len(keys_a):
        k = next(k for k in keys_b if k not in set(keys_a))
        raise PairingError(f"initial states differ: episode {keys_b.index(k)} of b "
                           f"({_key_text(k)}) is not in a")
    order = np.array([index_b[k] for k in keys_a], int)
    success_a = np.asarray(episodes_a["success"], bool)
    success_b = np.asarray(episodes_b["success"], bool)[order]
    return np.array([k[0] for k in keys_a], int), success_a, success_b


def _cluster_counts(pairs, tasks):
    """[S, T] counts of pairs, a-only and b-only successes per (training seed, task)."""
    shape = (len(pairs), len(tasks))
    n, plus, minus = np.zeros(shape, int), np.zeros(shape, int), np.zeros(shape, int)
    for s, (task, a, b) in enumerate(pairs):
        for j, t in enumerate(tasks):
            sel = task == t
            n[s, j], plus[s, j], minus[s, j] = sel.sum(), (a & ~b)[sel].sum(), (b & ~a)[sel].sum()
    return n, plus, minus


def bootstrap(n, plus, minus, samples=BOOTSTRAP_SAMPLES, seed=0, resample_tasks=True):
    """[samples] bootstrap replicates of the pooled paired difference from [S, T] cluster counts:
    tasks drawn with replacement (the same draw for every training seed: a task's difficulty is
    shared), then each drawn (seed, task)'s episodes with replacement, through their outcome
    counts (a-only ~ Binomial(n, p+), b-only ~ Binomial(n - a-only, p- / (1 - p+))).
    resample_tasks=False keeps the tasks (inference about these tasks, new states only)."""
    rng = np.random.default_rng(seed)
    num_tasks = n.shape[1]
    draw = (rng.integers(num_tasks, size=(samples, num_tasks)) if resample_tasks
            else np.broadcast_to(np.arange(num_tasks), (samples, num_tasks)))  # [B, T]
    cn, cp, cm = n[:, draw], plus[:, draw], minus[:, draw]  # [S, B, T]
    safe = np.maximum(cn, 1)
    p_plus = cp / safe
    p_minus = np.where(cn - cp > 0, cm / np.maximum(cn - cp, 1), 0.0)
    bp = rng.binomial(cn, p_plus)
    bm = rng.binomial(cn - bp, np.clip(p_minus, 0.0, 1.0))
    total = cn.sum(axis=(0, 2))
    return (bp - bm).sum(axis=(0, 2)) / np.maximum(total, 1)


def _in_group(task_ids, group):
    if group == "overall":
        return np.ones(len(task_ids), bool)
    return np.array([tasks_lib.get(int(t)).suite == group for t in task_ids], bool)


def compare(episodes_a, episodes_b, group="overall", samples=BOOTSTRAP_SAMPLES, seed=0):
    """a - b on identical initial states, one (episodes_a, episodes_b) pair per training seed.

    -> {"delta": pooled mean of success_a - success_b, "per_seed": each seed's difference, "sd"
    (sample sd over seeds; None for one), "ci95": clustered paired bootstrap percentile interval,
    "interval": "paired bootstrap", "se_bootstrap", "ci95_fixed_tasks" (the same with the tasks
    kept: about these tasks only, nominal where the two-stage one is conservative),
    "discordant": [a-only, b-only],
    "p_mcnemar", "pairs", "tasks", "seeds", "episodes_per_task", "discordant_rate", "mde"
    (McNemar approximation at the observed discordant rate), "mde_bootstrap" ((z_a + z_b) x the
    bootstrap standard error, which carries the task clustering)}; None when the group has no
    pair."""
    pairs = _group_pairs(episodes_a, episodes_b, group)
    if not pairs:
        return None
    tasks = sorted({int(t) for task, _, _ in pairs for t in task})
    n, plus, minus = _cluster_counts(pairs, tasks)
    total, n_a, n_b = int(n.sum()), int(plus.sum()), int(minus.sum())
    per_seed = [float(np.mean(a.astype(float) - b)) for _, a, b in pairs]
    reps = bootstrap(n, plus, minus, samples, seed)
    fixed = bootstrap(n, plus, minus, samples, seed, resample_tasks=False)
    rate = (n_a + n_b) / total
    return {"delta": (n_a - n_b) / total, **_spread(per_seed, reps, fixed),
            "interval": "paired bootstrap", "discordant": [n_a, n_b],
            "p_mcnemar": mcnemar_exact(n_a, n_b), "pairs": total, "tasks": len(tasks),
            "seeds": len(pairs), "episodes_per_task": total / (len(tasks) * len(pairs)),
            "discordant_rate": rate, "mde": mde(total, rate)}


def _group_pairs(episodes_a, episodes_b, group):
    """[(task_id, success_a, success_b)] of `group`'s episodes, one per training seed that has
    them (pair's columns)."""
    pairs = []
    for a, b in zip(episodes_a, episodes_b):
        task, sa, sb = pair(a, b)
        sel = _in_group(task, group)
        if sel.any():
            pairs.append((task[sel], sa[sel], sb[sel]))
    return pairs


def _spread(per_seed, reps, fixed):
    """compare's spread entries from the per-seed differences and the bootstrap replicates
    (two-stage and with the tasks kept)."""
    se = float(np.std(reps, ddof=1)) if len(reps) > 1 else None
    return {"per_seed": per_seed,
            "sd": float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else None,
            "ci95": [float(np.percentile(reps, 2.5)), float(np.percentile(reps, 97.5))],
            "se_bootstrap": se,
            "ci95_fixed_tasks": [float(np.percentile(fixed, 2.5)),
                                 float(np.percentile(fixed, 97.5))],
            "mde_bootstrap": None if se is None else (Z95 + Z80) * se}


def compare_mean(episodes_a, episodes_b, groups, samples=BOOTSTRAP_SAMPLES, seed=0):
    """a - b in the unweighted mean of the groups' success rates (LIBERO's average of its
    suites), on identical initial states, one (episodes_a, episodes_b) pair per training seed.

    A stratified paired bootstrap: each group's replicates as compare draws them (its tasks
    resampled within the group, then the episodes), from its own stream, averaged over the
    groups replicate by replicate. -> compare's keys with "delta" the mean of the groups' pooled
    differences, "interval": "paired bootstrap, suite mean", "groups" (their number), and no
    McNemar test ("p_mcnemar", "mde": None: McNemar tests the pooled difference); None unless
    every group has pairs in every seed."""
    parts = [_group_pairs(episodes_a, episodes_b, g) for g in groups]
    if not parts or any(len(p) != len(episodes_a) or not p for p in parts):
        return None
    deltas, reps, fixed = [], [], []
    for i, pairs in enumerate(parts):
        tasks = sorted({int(t) for task, _, _ in pairs for t in task})
        n, plus, minus = _cluster_counts(pairs, tasks)
        deltas.append((int(plus.sum()) - int(minus.sum())) / int(n.sum()))
        reps.append(bootstrap(n, plus, minus, samples, seed + i))
        fixed.append(bootstrap(n, plus, minus, samples, seed + i, resample_tasks=False))
    per_seed = [float(np.mean([np.mean(p[s][1].astype(float) - p[s][2]) for p in parts]))
                for s in range(len(episodes_a))]
    total = sum(len(task) for p in parts for task, _, _ in p)
    n_a = sum(int((a & ~b).sum()) for p in parts for _, a, b in p)
    n_b = sum(int((b & ~a).sum()) for p in parts for _, a, b in p)
    return {"delta": float(np.mean(deltas)),
            **_spread(per_seed, np.mean(reps, axis=0), np.mean(fixed, axis=0)),
            "interval": "paired bootstrap, suite mean", "discordant": [n_a, n_b],
            "p_mcnemar": None, "pairs": total, "groups": len(parts),
            "tasks": len({int(t) for p in parts for task, _, _ in p for t in task}),
            "seeds": len(episodes_a), "discordant_rate": (n_a + n_b) / total, "mde": None}
