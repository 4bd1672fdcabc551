"""Load an exported inference bundle; `Policy.sample(observation, rng)` -> actions, jitted.

    policy = freqfm_jax.policy.load("runs/libero_freqfm_pi0/export")
    actions = policy.sample({"instruction": "turn on the stove", "state": s, "object_state": o},
                            jax.random.key(0))          # [B, H, 7], un-normalised, time coords

`sample_actions` is the same computation as a pure function of (model_state, observation, rng),
for embedding in larger jitted programs (batched evaluation rollouts).
"""
import functools

import jax
import jax.numpy as jnp
import ml_collections
from flax import nnx

from freqfm_jax import bundle
from freqfm_jax import embodiment
from freqfm_jax import flow
from freqfm_jax import sampling
from freqfm_jax import spectrum
from freqfm_jax.model import ActionExpert, ModelConfig, make_velocity_fn
from freqfm_jax.model.tokenizer import Tokenizer


def sample_actions(model_state, observation, rng, lambda0, beta, *, graphdef, stats, spec,
                   guidance, num_steps):
    """observation: tokens [B,L], token_mask [B,L], state [B,8] raw, object_state [B,N,F].

    Returns un-normalised actions [B, H, 7]. lambda0 and beta are traced: sweeping them does not
    recompile; guidance ("none" | "cfg" | "stb") and num_steps are static.
    """
    model = nnx.merge(graphdef, model_state)
    obs = dict(observation)
    obs["state"] = stats.state.normalize(obs["state"], stats.normalization)
    batch = obs["state"].shape[0]
    velocity_fn = make_velocity_fn(model, obs, guided=guidance != "none")
    power = jnp.asarray(stats.coordinate_power(spec.coords), jnp.float32)
    return sampling.sample_chunk(
        velocity_fn, rng, batch,
        horizon=power.shape[0], action_dim=power.shape[1], power=power, spec=spec,
        smooth_mask=embodiment.SMOOTH_DIMS, guidance=guidance, lambda0=lambda0, beta=beta,
        num_steps=num_steps, action_stats=stats.action, normalization=stats.normalization)


class Policy:
    """An exported action expert with its statistics, tokenizer and sampling settings."""

    def __init__(self, cfg: ml_collections.ConfigDict, stats: spectrum.DatasetStats, graphdef,
                 model_state, tokenizer: Tokenizer):
        self.config, self.stats, self.tokenizer = cfg, stats, tokenizer
        self.graphdef, self.model_state = graphdef, model_state
        self.spec = flow.FlowSpec.from_config(cfg.flow)
        self._jitted = {}

    def sample_fn(self, guidance=None, num_steps=None):
        """The pure sampler with this bundle's static settings bound (see sample_actions)."""
        return functools.partial(
            sample_actions, graphdef=self.graphdef, stats=self.stats, spec=self.spec,
            guidance=guidance or self.config.sampling.guidance,
            num_steps=int(num_steps or self.config.sampling.num_steps))

    def prepare(self, observation) -> dict:
        """Host side: tokenise instructions and add a batch axis to unbatched inputs."""
        obs = dict(observation)
        if "instruction" in obs:
            text = obs.pop("instruction")
            ids, mask = self.tokenizer.encode_batch(
                [text] if isinstance(text, str) else list(text), self.config.data.max_tokens)
            obs["tokens"], obs["token_mask"] = ids, mask
        missing = {"tokens", "token_mask", "state", "object_state"} - set(obs)
        if missing:
            raise ValueError(f"observation lacks {sorted(missing)} (give 'instruction' or tokens)")
        obs = {k: jnp.asarray(v) for k, v in obs.items()}
        if obs["state"].ndim == 1:
            obs["state"] = obs["state"][None]
            obs["object_state"] = obs["object_state"][None]
        batch = obs["state"].shape[0]
        if obs["tokens"].shape[0] != batch:
            obs["tokens"] = jnp.broadcast_to(obs["tokens"], (batch,) + obs["tokens"].shape[1:])
            obs["token_mask"] = jnp.broadcast_to(obs["token_mask"],
                                                 (batch,) + obs["token_mask"].shape[1:])
        if obs["state"].shape[-1] != embodiment.STATE_DIM:
            raise ValueError(f"observation 'state' must have {embodiment.STATE_DIM} values, "
                             f"got shape {obs['state'].shape}")
        return obs

    def sample(self, observation, rng, *, guidance=None, lambda0=None, beta=None,
               num_steps=None):
        key = (guidance or self.config.sampling.guidance,
               int(num_steps or self.config.sampling.num_steps))
        if key not in self._jitted:
            self._jitted[key] = jax.jit(self.sample_fn(*key))
        lam = self.config.sampling.lambda0 if lambda0 is None else lambda0
        b = self.config.sampling.beta if beta is None else beta
        return self._jitted[key](self.model_state, self.prepare(observation), rng,
                                 jnp.float32(lam), jnp.float32(b))


def load(directory: str) -> Policy:
    """The policy of the bundle at `directory` (freqfm_jax.bundle)."""
    cfg = bundle.read_config(directory)
    stats = bundle.read_stats(directory)
    tokenizer = Tokenizer.load()
    model_cfg = ModelConfig.from_config(cfg, tokenizer.vocab_size)
    abstract = nnx.eval_shape(lambda: ActionExpert(model_cfg, rngs=nnx.Rngs(0)))
    graphdef, abstract_state = nnx.split(abstract)
    model_state = bundle.read_params(directory, abstract_state)
    return Policy(cfg, stats, graphdef, model_state, tokenizer)
