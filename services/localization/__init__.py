"""Localization: the planar pose stream x_msr = [x, y, theta] at 20 Hz for the planner and the supervisor."""
