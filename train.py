"""Train a FreqFM (or baseline) action expert.

    python train.py --config configs/libero.py[:VARIANT[,BACKBONE]] [--config.FIELD=VALUE ...]

Fields are documented in freqfm_jax/config.py. The run writes workdir/{checkpoints, assets,
metrics.jsonl, export}; --config.resume=True continues it where it stopped.
"""
from absl import app, flags, logging
from ml_collections import config_flags

_CONFIG = config_flags.DEFINE_config_file("config", "configs/libero.py", "experiment config",
                                          lock_config=True)


def main(argv):
    del argv
    if not flags.FLAGS["verbosity"].present:  # orbax / tfds log every file at INFO
        logging.set_verbosity(logging.WARNING)
    from freqfm_jax import experiment  # after flag parsing: JAX starts only for a valid run
    from freqfm_jax import compile_cache

    compile_cache.enable()  # $JAX_COMPILATION_CACHE_DIR, else ~/.cache/freqfm_jax/xla

    result = experiment.run(_CONFIG.value)
    print(f"trained {result['step']} steps; workdir {result['workdir']}")
    if "export" in result:
        print(f"inference bundle: {result['export']}")
    if "eval" in result:
        print(f"test success {result['eval']['success_rate']:.1%}; "
              f"report: {result['eval_report']['markdown']}")


if __name__ == "__main__":
    app.run(main)
