"""MJX world: robot, controller, physics settings, objects, fixtures, scenes, tasks (the registry)
and what they compile into (layouts, goals), env; the scripted experts and the batched episode
program that demonstrations and evaluation share."""
