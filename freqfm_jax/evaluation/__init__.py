"""Batched on-device evaluation: rollouts (LIBERO protocol), metrics, reports, sweeps."""
from freqfm_jax.evaluation.agents import chunk_agent, policy_agent, random_agent
from freqfm_jax.evaluation.metrics import summarize, trajectory_jerk, wilson_interval
from freqfm_jax.evaluation.rollout import EnvCache, Rollouts, evaluate, rollout_scene
from freqfm_jax.sim.agent import Agent
from freqfm_jax.sim.experts import expert_agent
