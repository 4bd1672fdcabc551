"""Scripted experts for the registered LIBERO tasks, as a phase machine in JAX.

    skills.py   the building blocks: Phase and the phase lists of pick, place, push, hook_pull
    plans.py    per-task plans: the phase list of every task (task_phases)
    machine.py  the phase machine: Expert (init / action / agent) over the plans as tables
    demos.py    demonstrations: the experts through the shared episode program (rollout_demos)
"""
from freqfm_jax.sim.experts.demos import Demos, rollout_demos
from freqfm_jax.sim.experts.machine import Expert, ExpertState, expert_agent
from freqfm_jax.sim.experts.plans import (BOWL_GRASP, PULL_PITCH, SPATIAL_BOWL_GRASP,
                                          task_phases)
from freqfm_jax.sim.experts.skills import (CARRY, DONE, GRASP, KINDS, MAX_PHASES, PUSH, REACH,
                                           RELEASE, Phase, pad_tip)
