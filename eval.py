"""Evaluate an exported action expert on the MJX LIBERO-like suites (one jitted program a scene).

    python eval.py --checkpoint runs/libero_freqfm/export [--suites spatial,goal] [--episodes 50]
        [--guidance stb --lambda0 1 --beta 1] [--split test] [--sweep [--sweep_episodes 10]]
        [--videos 2] [--out DIR]
        [--nodeterministic] [--init_states libero] [--perturb FAMILY[:LEVEL]]

DIR may be an export bundle or a train workdir holding export/. Prints the markdown table and
writes results.json / results.md (+ videos/*.gif) to --out. Protocol: freqfm_jax/evaluation/rollout.py.
--perturb adds the robustness families' levels (freqfm_jax/sim/perturb.py) after the plain
evaluation (level 0), and robustness.png beside the results. The image families (camera, light,
background, sensor_noise) need a pixel policy; `all` on a state policy runs the state families.
distractors perturbs only the tasks that park objects (LIBERO-Object's, LIBERO-10's basket and
living-room table tasks); `all` leaves it out where none of the tasks does.
"""
import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (sim/viewer.py)

from absl import app, flags, logging  # noqa: E402

from freqfm_jax import sampling  # noqa: E402
from freqfm_jax.sim import tasks as tasks_lib  # noqa: E402

_CHECKPOINT = flags.DEFINE_string("checkpoint", None, "export bundle dir or train workdir")
_SUITES = flags.DEFINE_list("suites", [], "suites to evaluate (default: all built)")
_TASKS = flags.DEFINE_list("tasks", [], "task ids or bddl names (default: all of --suites)")
_EPISODES = flags.DEFINE_integer("episodes", 50, "episodes (fixed initial states) per task")
_GUIDANCE = flags.DEFINE_enum("guidance", None, list(sampling.GUIDANCES),
                              "guidance (default: the bundle's sampling.guidance)")
_LAMBDA0 = flags.DEFINE_float("lambda0", None, "CFG lambda0 (default: the bundle's)")
_BETA = flags.DEFINE_float("beta", None, "STB budget multiplier beta (default: the bundle's)")
_NUM_STEPS = flags.DEFINE_integer("num_steps", None, "Euler steps (default: the bundle's)")
_SPLIT = flags.DEFINE_enum("split", "test", list(tasks_lib.SPLITS), "initial-state split")
_SWEEP = flags.DEFINE_bool("sweep", False, "select lambda0 then beta on the validation split "
                           "(STB-CFG), then evaluate on --split with them")
_SWEEP_EPISODES = flags.DEFINE_integer(
    "sweep_episodes", None, "validation episodes per task of --sweep's evaluations (default: "
    "--episodes)")
_VIDEOS = flags.DEFINE_integer("videos", 0, "render the first episode of this many tasks to GIF")
_MAX_STEPS = flags.DEFINE_integer("max_steps", None, "override the registry's max steps")
_OUT = flags.DEFINE_string("out", None, "directory for results.json / results.md / videos")
_INIT_STATES = flags.DEFINE_enum(
    "init_states", "registry", ["registry", "libero"], "initial states: the registry's seeded "
    "layouts of --split, or LIBERO's own 50 per task (sim/libero_states.py; --episodes <= 50)")
_PERTURB = flags.DEFINE_string(
    "perturb", None, "robustness perturbations FAMILY[:LEVEL]: FAMILY robot_init, layout, "
    "distractors (tasks that park objects: up to LEVEL of them put on the table), "
    "state_noise, language, camera, light, background, sensor_noise (the last four: pixel "
    "policies) or all; LEVEL 1-5 (default: every level)")
_DETERMINISTIC = flags.DEFINE_bool(
    "deterministic", True, "compile with XLA:GPU's deterministic ops, so that reruns give the "
    "same episodes (--nodeterministic: XLA's defaults; no effect on a CPU)")


def main(argv):
    del argv
    if not flags.FLAGS["verbosity"].present:
        logging.set_verbosity(logging.WARNING)
    if not _CHECKPOINT.value:
        raise app.UsageError("--checkpoint is required")
    from freqfm_jax.evaluation import pipeline, report
    from freqfm_jax import bundle, compile_cache

    compile_cache.enable()  # $JAX_COMPILATION_CACHE_DIR, else ~/.cache/freqfm_jax/xla

    request = dict(
        suites=_SUITES.value or None, tasks=_TASKS.value or None, episodes=_EPISODES.value,
        guidance=_GUIDANCE.value, lambda0=_LAMBDA0.value, beta=_BETA.value,
        num_steps=_NUM_STEPS.value, split=_SPLIT.value, do_sweep=_SWEEP.value,
        videos=_VIDEOS.value, max_steps=_MAX_STEPS.value, deterministic=_DETERMINISTIC.value,
        init_states=_INIT_STATES.value, perturb=_PERTURB.value,
        sweep_episodes=_SWEEP_EPISODES.value)
    try:  # a bad flag is one line, as absl reports its own
        pipeline.check_request(_CHECKPOINT.value, **request)
    except ValueError as e:
        sys.exit(f"FATAL Flags parsing error: {e}")
    try:
        result = pipeline.run(_CHECKPOINT.value, out=_OUT.value,
                              log=lambda m: print(m, flush=True), **request)
    except bundle.BundleError as e:  # a damaged or edited bundle: the message names the file
        sys.exit(f"FATAL {e}")
    except pipeline.RequestError as e:  # a flag this bundle cannot serve (--perturb camera, ...)
        sys.exit(f"FATAL Flags parsing error: {e}")
    print(report.markdown(result["summary"], result["title"]))
    if "robustness" in result:
        from freqfm_jax.evaluation import robustness
        print(robustness.markdown(result["robustness"], result.get("families_left_out", ()),
                                  result.get("families_inapplicable", ())))
    if "paths" in result:
        print(f"wrote {result['paths']}")


if __name__ == "__main__":
    app.run(main)
