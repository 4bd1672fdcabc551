"""The evaluation's agents: a trained policy and a random baseline (sim.agent.Agent).

The scripted expert is an Agent of the simulator (freqfm_jax.sim.experts.expert_agent); every
agent goes through the same episode program (freqfm_jax.sim.rollout).
"""
import jax
import jax.numpy as jnp
import numpy as np

from freqfm_jax import embodiment
from freqfm_jax import observation as observation_lib
from freqfm_jax import sampling
from freqfm_jax.observation import Observation
from freqfm_jax.sim import cameras as cameras_lib
from freqfm_jax.sim import perturb
from freqfm_jax.sim import tasks as tasks_lib
from freqfm_jax.sim.agent import Agent


def random_agent() -> Agent:
    """Uniform actions in [-1, 1]^7 (a floor: it should score about 0)."""
    def init(params, task_id, rng, env_state):
        return ()

    def act(params, carry, env_state, task_id, rng):
        return jax.random.uniform(rng, (embodiment.ACTION_DIM,), minval=-1.0, maxval=1.0), carry

    return Agent(init, act, (), None, ("random",))


def task_tokens(tokenizer, max_tokens: int):
    """The instruction of every registry task, tokenised: ids int32 [T, L], mask bool [T, L]."""
    return tokenizer.encode_batch([t.instruction for t in tasks_lib.TASKS], int(max_tokens))


SAMPLER = "sampler"  # the carry entry of a chunk_agent's sampler diagnostics (rollout reads it)
VIEW = "view"  # the env_state.obs entry a view_agent adds: the episodes' sim.cameras.View [B]


def chunk_agent(sample_fn, params, tokens, token_mask, horizon: int, replan_every: int = 5,
                key=None, diagnostics: bool = False, cameras=None, tokenize=None) -> Agent:
    """Replans every `replan_every` steps and executes the first `replan_every` actions of each
    chunk (openpi's LIBERO protocol). sample_fn(params, Observation [B] (raw state), rngs [B]
    keys) -> actions [B, H, 7], or with `diagnostics` (actions, sampling.SamplerDiagnostics
    [B, H]).

    Carry: chunk [H, 7] (the current chunk) and t [] (steps this agent has acted); with
    diagnostics also carry[SAMPLER] = {"chunks": int32 [] chunks sampled, "sums": the
    SamplerDiagnostics [H] summed over them}. Replanning is decided per episode, but all
    episodes of a rollout start together, so in practice they replan on the same steps;
    `act_batch` samples only when some episode needs it (lax.cond on any). cameras (pixel
    observation modes): a sim.cameras.Cameras of the env's scene; each query renders its
    episodes' images inside the program, only when it samples (never augmented), as the
    View of env_state.obs[VIEW] changes them where a view_agent puts one there.

    The agent's params are {"sampler": params, "tokens": int32 [T, L], "token_mask": bool
    [T, L]}: the instruction tokens of every registry task are traced, so another table of the
    same shape (with_tokens: reworded instructions) runs the same program. tokenize: texts ->
    such a table (Agent.tokenize)."""
    horizon, replan_every = int(horizon), int(replan_every)
    if not 1 <= replan_every <= horizon:
        raise ValueError(f"replan_every must be in [1, H={horizon}], got {replan_every}")
    agent_params = {"sampler": params, "tokens": jnp.asarray(tokens, jnp.int32),
                    "token_mask": jnp.asarray(token_mask, bool)}

    def init(params, task_id, rng, env_state):
        carry = {"chunk": jnp.zeros((horizon, embodiment.ACTION_DIM), jnp.float32),
                 "t": jnp.zeros((), jnp.int32)}
        if diagnostics:
            zeros = jnp.zeros((horizon,), jnp.float32)
            carry[SAMPLER] = {"chunks": jnp.zeros((), jnp.int32),
                              "sums": sampling.SamplerDiagnostics(zeros, zeros, zeros)}
        return carry

    def observe(params, env_state, task_id, rng):
        images = None
        view = env_state.obs.get(VIEW)
        if cameras is not None and view is None:
            images = jax.vmap(cameras.of_data)(env_state.data, env_state.obs["object_state"])
        elif cameras is not None:  # the sensor noise draws from its own stream of the step key
            keys = jax.vmap(lambda k: jax.random.fold_in(k, perturb.IMAGE_NOISE_STREAM))(rng)
            images = jax.vmap(cameras.of_data)(env_state.data, env_state.obs["object_state"],
                                               view, keys)
        return Observation(tokens=params["tokens"][task_id],
                           token_mask=params["token_mask"][task_id],
                           state=env_state.obs["state"],
                           object_state=env_state.obs["object_state"], images=images)

    def act_batch(params, carry, env_state, task_id, rng):
        need = carry["t"] % replan_every == 0  # [B]
        kept = {k: v for k, v in carry.items() if k != "t"}

        def replan():
            out = sample_fn(params["sampler"], observe(params, env_state, task_id, rng), rng)
            chunk, diag = out if diagnostics else (out, None)
            new = {"chunk": jnp.where(need[:, None, None], chunk.astype(jnp.float32),
                                      carry["chunk"])}
            if diagnostics:  # only the episodes that replan add their chunk's diagnostics
                old = carry[SAMPLER]
                new[SAMPLER] = {"chunks": old["chunks"] + need.astype(jnp.int32),
                                "sums": jax.tree_util.tree_map(
                                    lambda s, d: s + jnp.where(need[:, None], d, 0.0),
                                    old["sums"], diag)}
            return new

        new = jax.lax.cond(jnp.any(need), replan, lambda: kept)
        action = jnp.take_along_axis(
            new["chunk"], (carry["t"] % replan_every)[:, None, None], axis=1)[:, 0]
        return action, {**new, "t": carry["t"] + 1}

    def act(params, carry, env_state, task_id, rng):
        add = lambda x: x[None]  # noqa: E731
        action, new = act_batch(params, jax.tree_util.tree_map(add, carry),
                                jax.tree_util.tree_map(add, env_state), add(task_id), add(rng))
        return action[0], jax.tree_util.tree_map(lambda x: x[0], new)

    return Agent(init, act, agent_params, act_batch, key, tokenize)


def with_tokens(agent: Agent, tokens, token_mask) -> Agent:
    """`agent` (a chunk_agent) reading the token table tokens, token_mask [T, L] instead of its
    own: traced params, so the program is the same when the shapes are."""
    tokens, token_mask = np.asarray(tokens, np.int32), np.asarray(token_mask, bool)
    own = agent.params["tokens"]
    if tokens.shape != own.shape or token_mask.shape != own.shape:
        raise ValueError(f"token table must be {tuple(own.shape)} like the agent's, got "
                         f"{tokens.shape} / {token_mask.shape}")
    return agent.with_params({**agent.params, "tokens": jnp.asarray(tokens),
                              "token_mask": jnp.asarray(token_mask)})


def with_scales(agent: Agent, lambda0, beta) -> Agent:
    """`agent` (a policy_agent, or a chunk_agent of one) sampling with guidance scales lambda0
    and beta: scalars, or float32 [B] one per episode of the batch it acts on, so that one
    rollout evaluates several settings (a sweep's points side by side). Traced params: settings
    of the same shape run the same program."""
    lambda0, beta = jnp.asarray(lambda0, jnp.float32), jnp.asarray(beta, jnp.float32)
    if lambda0.shape != beta.shape or lambda0.ndim > 1:
        raise ValueError(f"lambda0 and beta must be scalars or [B] vectors of one shape, got "
                         f"{lambda0.shape} and {beta.shape}")
    sampler = agent.params["sampler"]
    return agent.with_params({**agent.params,
                              "sampler": {**sampler, "lambda0": lambda0, "beta": beta}})


def language_agent(agent: Agent, level: int) -> Agent:
    """`agent` prompted with every registry task's instruction reworded at the language
    family's `level` (sim/perturb.py; level 0: the instructions themselves). Agents that read no
    instructions (tokenize None: the scripted expert, the random agent) are returned as they
    are."""
    texts = perturb.instructions(level)
    if agent.tokenize is None:
        return agent
    return with_tokens(agent, *agent.tokenize(texts))


def sampled_as(guidance: sampling.Guidance) -> sampling.Guidance:
    """The guidance a policy agent samples with for `guidance`: standard CFG as STB-CFG at
    beta = inf, whose guided velocity is CFG's bit for bit (sampling.guided_velocity), so that
    both kinds share one compiled rollout; the others as they are."""
    if guidance.kind == "cfg":
        return guidance.replace(kind="stb", beta=float("inf"))
    return guidance


def agent_maker(policy, spec, replan_every: int = 5, model_state=None):
    """-> make_agent(env) -> Agent: `policy` sampling with guidance `spec`, one Agent for every
    env, or, for pixel observations, one per scene (its cameras render each query's images),
    built once (a robustness family's levels and a sweep's stages reuse it)."""
    if not observation_lib.uses_pixels(policy.config.model.get("observation", "state")):
        agent = policy_agent(policy, spec, replan_every, model_state=model_state)
        return lambda env: agent
    agents = {}

    def make_agent(env):
        if env.scene not in agents:
            agents[env.scene] = policy_agent(policy, spec, replan_every,
                                             model_state=model_state, env=env)
        return agents[env.scene]
    return make_agent


def policy_agent(policy, guidance: sampling.Guidance | None = None, replan_every: int = 5,
                 model_state=None, env=None) -> Agent:
    """A trained freqfm_jax.policy.Policy as an Agent (guidance None: the policy's own).
    params = {model_state, stats, lambda0, beta} are traced (a sweep, a new EMA or another
    bundle's statistics reuse the program); the guidance kind and num_steps are static;
    lambda0 and beta are scalars, or one per episode of the batch (with_scales); standard CFG
    samples as `sampled_as` says. Each
    episode's chunk is sampled with its own key (batch 1 under vmap): results do not depend on
    which episodes share a batch, and the vmapped model runs as one batched call. A guided
    agent ("cfg", "stb") keeps its sampler diagnostics in its carry (chunk_agent). env: the
    sim.env.Env the agent acts in, required by pixel observation modes (its scene's cameras)."""
    guidance = sampled_as(policy.guidance if guidance is None else guidance)
    diagnostics = guidance.kind != "none"
    sampler = policy.sample_fn(guidance, diagnostics)

    def sample(params, obs, rngs):
        def one(o, r, lambda0, beta):
            o = jax.tree_util.tree_map(lambda x: x[None], o)
            out = sampler(params["model_state"], params["stats"], o, r, lambda0, beta)
            return jax.tree_util.tree_map(lambda x: x[0], out)
        batch = (rngs.shape[0],)  # scalar scales, or one per episode (with_scales)
        return jax.vmap(one)(obs, rngs, jnp.broadcast_to(params["lambda0"], batch),
                             jnp.broadcast_to(params["beta"], batch))

    max_tokens = int(policy.config.data.max_tokens)
    tokens, mask = task_tokens(policy.tokenizer, max_tokens)
    params = {"model_state": policy.model_state if model_state is None else model_state,
              "stats": policy.sampler_stats,
              "lambda0": jnp.float32(guidance.lambda0), "beta": jnp.float32(guidance.beta)}
    horizon = int(policy.config.data.horizon)
    # The key holds every static input by value (the token table is a traced param), so
    # bundles of one architecture share the compiled rollout.
    static = tuple(sorted(policy.static_settings(guidance, diagnostics).items()))
    cameras, scene = None, None
    if observation_lib.uses_pixels(policy.config.model.get("observation", "state")):
        if env is None:
            raise ValueError("a policy of pixel observations needs the env it acts in (env=)")
        scene, size = env.scene, int(policy.config.model.image_size)
        cameras = cameras_lib.Cameras.of_scene(scene, size)
    return chunk_agent(sample, params, tokens, mask, horizon, replan_every,
                       key=("policy", static, tokens.shape, replan_every, horizon, scene),
                       diagnostics=diagnostics, cameras=cameras,
                       tokenize=lambda texts: policy.tokenizer.encode_batch(texts, max_tokens))



def state_noise_agent(agent: Agent, level: int) -> Agent:
    """`agent` reading every step's object-state observation with the state_noise family's
    Gaussian noise at `level` (sim/perturb.py); the env, and what it records, never sees it.
    The stds are traced params (every level runs one program; level 0 adds exact zeros) and the
    noise is drawn from the agent's step key folded with perturb.NOISE_STREAM and the level, so
    the agent's own draws are unchanged and every agent meets the same noise."""
    pos_std, rot_std = perturb.noise_stds(level)
    params = {"agent": agent.params, "pos_std": jnp.float32(pos_std),
              "rot_std": jnp.float32(rot_std), "level": jnp.int32(level)}
    inner = agent.batched_act()

    def init(params, task_id, rng, env_state):
        return agent.init(params["agent"], task_id, rng, env_state)

    def act_batch(params, carry, env_state, task_id, rng):
        keys = jax.vmap(lambda k: jax.random.fold_in(
            jax.random.fold_in(k, perturb.NOISE_STREAM), params["level"]))(rng)
        noisy = jax.vmap(perturb.noisy_object_state, in_axes=(0, 0, None, None))(
            env_state.obs["object_state"], keys, params["pos_std"], params["rot_std"])
        seen = env_state.replace(obs={**env_state.obs, "object_state": noisy})
        return inner(params["agent"], carry, seen, task_id, rng)

    def act(params, carry, env_state, task_id, rng):
        add = lambda x: x[None]  # noqa: E731
        action, new = act_batch(params, jax.tree_util.tree_map(add, carry),
                                jax.tree_util.tree_map(add, env_state), add(task_id), add(rng))
        return action[0], jax.tree_util.tree_map(lambda x: x[0], new)

    key = None if agent.key is None else ("state_noise", agent.key)
    return Agent(init, act, params, act_batch, key)


def view_agent(agent: Agent, views) -> Agent:
    """`agent` (a chunk_agent of a pixel policy) seeing its episodes' images as `views` (a
    sim.cameras.View [B] of the batch's episodes, in order; sim/perturb.image_views) change
    them: camera pose, lights, colours, sensor noise. The views are traced params (every level
    runs one program); the env, and what it records, never sees them. It acts on whole batches
    only (the evaluation's "steps" loop)."""
    views = jax.tree_util.tree_map(jnp.asarray, views)
    batch = int(views.noise_kind.shape[0])
    params = {"agent": agent.params, "view": views}
    inner = agent.batched_act()

    def init(params, task_id, rng, env_state):
        return agent.init(params["agent"], task_id, rng, env_state)

    def act_batch(params, carry, env_state, task_id, rng):
        if task_id.shape[0] != params["view"].noise_kind.shape[0]:
            raise ValueError(f"view_agent has views of {batch} episodes, acting on "
                             f"{task_id.shape[0]}: it acts on the whole batch (loop 'steps')")
        seen = env_state.replace(obs={**env_state.obs, VIEW: params["view"]})
        return inner(params["agent"], carry, seen, task_id, rng)

    def act(params, carry, env_state, task_id, rng):
        raise ValueError("view_agent acts on the whole batch of its views (loop 'steps')")

    key = None if agent.key is None else ("view", agent.key)
    return Agent(init, act, params, act_batch, key)
