"""Flax NNX condition backbone + Flow-Matching action expert (pi0 / pi05) and the tokenizer."""
from freqfm_jax.model.action_expert import (ActionExpert, ModelConfig, PrefixCache, doubled_cache,
                                            make_velocity_fn)
from freqfm_jax.model.flops import (flops_per_sample, prefix_flops_per_sample,
                                    velocity_flops_per_sample)
from freqfm_jax.model.tokenizer import Tokenizer

__all__ = ["ActionExpert", "ModelConfig", "PrefixCache", "Tokenizer", "doubled_cache",
           "flops_per_sample", "make_velocity_fn", "prefix_flops_per_sample",
           "velocity_flops_per_sample"]
