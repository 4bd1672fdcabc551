"""MJX world: robot, controller, physics settings, objects, fixtures, scenes, tasks, env; the
scripted experts and the batched episode program that demonstrations and evaluation share."""
