"""MJX world: robot, controller, physics settings, objects, fixtures, scenes, tasks, env."""
