"""The run's training data: the dataset from data.dir (built first when missing), its cached
statistics, and the checkpointable batch sampler."""
import dataclasses
import os

from absl import logging

from freqfm_jax import data as data_lib
from freqfm_jax.model.tokenizer import Tokenizer

SYNTHETIC_EPISODES = 64  # the synthetic debug set: smooth random trajectories, no MJX


@dataclasses.dataclass
class RunData:
    train: data_lib.TrainData
    sampler: data_lib.BatchSampler

    @property
    def stats(self):
        return self.train.stats


def build_dataset(cfg) -> str:
    """Writes the dataset of cfg.data.generator into cfg.data.dir (all or nothing)."""
    if cfg.data.generator == "synthetic":
        episodes = data_lib.synthetic_episodes(SYNTHETIC_EPISODES, seed=cfg.seed)
        return data_lib.write_dataset(episodes, cfg.data.dir, cfg.data.name)
    from freqfm_jax.data import generate  # MJX: imported only when demonstrations are needed

    return generate.generate_dataset(cfg.data.dir, cfg.data.name, suites=tuple(cfg.data.suites),
                                     demos_per_task=cfg.data.demos_per_task, seed=cfg.seed)


def load_train_data(cfg, tokenizer: Tokenizer) -> RunData:
    data_dir = os.path.abspath(cfg.data.dir)
    if not data_lib.dataset_exists(data_dir, cfg.data.name):
        if not cfg.data.generate_if_missing:
            raise FileNotFoundError(
                f"config field 'data.dir': no dataset {cfg.data.name!r} under {data_dir} "
                "(set data.generate_if_missing=True to build it)")
        logging.info("building dataset %s in %s", cfg.data.name, data_dir)
        print(f"dataset {cfg.data.name!r} missing under {data_dir}: building it "
              f"({cfg.data.generator})")
        build_dataset(cfg)
    suites = None if cfg.data.generator == "synthetic" else tuple(cfg.data.suites)
    train = data_lib.TrainData.load(
        data_dir, name=cfg.data.name, horizon=cfg.data.horizon,
        normalization=cfg.data.normalization, suites=suites,
        tokenize=lambda text: tokenizer.encode(text, cfg.data.max_tokens))
    sampler = data_lib.BatchSampler(train, cfg.data.batch_size, cfg.seed)
    return RunData(train=train, sampler=sampler)
