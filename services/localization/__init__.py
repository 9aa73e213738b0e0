"""Localization: the planar pose stream x_msr = [x, y, theta] at 20 Hz for the planner and the supervisor.

Deployed: the localization process: ``node``, ``core`` (the stand-in), ``vision`` and ``stereo`` (the
odometry); ``slam``, ``slam_mapper`` and ``slam_vocab`` when the SLAM back end runs. Tooling (CLI commands,
training, benches; never imported by the running service, checked by tests/test_layout.py): ``bench``,
``cli``, ``slam_cli``, ``slam_eval``, ``slam_turns``, ``slam_vocab_train``, ``trajectory``.
"""

# Modules of this package the service process loads only when configured to (module docstring).
DEPLOYED_LAZY: tuple[str, ...] = ("slam", "slam_mapper", "slam_vocab")
# Modules that are tooling, not part of the running service.
TOOLING: tuple[str, ...] = (
    "bench",
    "cli",
    "slam_cli",
    "slam_eval",
    "slam_turns",
    "slam_vocab_train",
    "trajectory",
)
