"""Train a FreqFM (or baseline) action expert.

    python train.py --config configs/libero.py[:VARIANT[,BACKBONE[,SIZE]]] \\
        [--config.FIELD=VALUE ...]

Fields are documented in freqfm_jax/config.py; an override is typed like the field's default
(freqfm_jax.config.load: --config.resume=True, --config.eval.tasks=0,4). The run writes
workdir/{checkpoints, assets, metrics.jsonl, export}; --config.resume=True continues it where it
stopped.
"""
import sys
import types

from absl import app, flags, logging

from freqfm_jax import config as config_lib

_CONFIG_FILE = flags.DEFINE_string(
    "config", "configs/libero.py", "experiment config FILE[:ARG] (ARG goes to its get_config); "
    "override any field with --config.FIELD=VALUE")
_CONFIG = types.SimpleNamespace(value=None)  # the loaded config, set by _parse_flags
_OVERRIDE = "--config."


def _parse_flags(argv):
    """absl's flags, then --config and its --config.FIELD=VALUE overrides through config.load
    (the one loader of every entry point). --config.FIELD VALUE works too, and a bare
    --config.FIELD is true, as absl's boolean flags."""
    overrides, rest, args, i = [], [], argv[1:], 0
    while i < len(args):
        a, i = args[i], i + 1
        if a == "--":  # absl's end of flags
            rest += args[i - 1:]
            break
        if not a.startswith(_OVERRIDE):
            rest.append(a)
            continue
        field, sep, value = a[len(_OVERRIDE):].partition("=")
        if not sep:  # --config.FIELD VALUE; a bare one (then a flag, or the end) is true
            if i < len(args) and not args[i].startswith("--"):
                value, i = args[i], i + 1
            else:
                value = "true"
        overrides.append(f"{field}={value}")
    remaining = app.parse_flags_with_usage([argv[0], *rest])
    try:
        _CONFIG.value = config_lib.load(_CONFIG_FILE.value, overrides=overrides)
    except ValueError as e:  # reported as absl reports a bad flag
        prefix = _OVERRIDE if isinstance(e, config_lib.OverrideError) else ""
        sys.exit(f"FATAL Flags parsing error: {prefix}{e}\n"
                 "Pass --helpshort or --helpfull to see help on flags.")
    return remaining


def main(argv):
    del argv
    if not flags.FLAGS["verbosity"].present:  # orbax / tfds log every file at INFO
        logging.set_verbosity(logging.WARNING)
    from freqfm_jax import experiment  # after flag parsing: JAX starts only for a valid run
    from freqfm_jax import bundle, compile_cache, data
    from freqfm_jax.train.workdir import RunError

    compile_cache.enable()  # $JAX_COMPILATION_CACHE_DIR, else ~/.cache/freqfm_jax/xla

    try:
        result = experiment.run(_CONFIG.value)
    except (RunError, data.DatasetError, bundle.BundleError) as e:  # the message names the
        sys.exit(f"FATAL {e}")  # problem and its remedy: no traceback
    print(f"trained {result['step']} steps; workdir {result['workdir']}")
    if "export" in result:
        print(f"inference bundle: {result['export']}")
    if "eval" in result:
        print(f"test success {result['eval']['success_rate']:.1%}; "
              f"report: {result['eval_report']['markdown']}")


if __name__ == "__main__":
    app.run(main, flags_parser=_parse_flags)
