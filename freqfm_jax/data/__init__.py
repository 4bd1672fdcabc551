"""RLDS episodes: schema, TFDS writer and reader, chunking, normalised batching (docs/design.md §4).

Layering: data depends on embodiment, observation and spectrum only (never on model or train);
the caller passes the tokenizer function.
"""
from freqfm_jax.data.builder import dataset_path, validate_episode, write_dataset
from freqfm_jax.data.chunks import ConcatenatedEpisodes, chunk_index, gather_chunks
from freqfm_jax.data.pipeline import Batch, BatchSampler, SceneRows, TrainData, stats_path
from freqfm_jax.data.reader import DatasetError, Episode, dataset_exists, load_episodes
from freqfm_jax.data.synthetic import synthetic_episodes

__all__ = ["Batch", "BatchSampler", "ConcatenatedEpisodes", "DatasetError", "Episode", "SceneRows",
           "TrainData",
           "chunk_index", "dataset_exists", "dataset_path", "gather_chunks", "load_episodes",
           "stats_path", "synthetic_episodes", "validate_episode", "write_dataset"]
