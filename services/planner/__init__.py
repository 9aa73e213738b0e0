"""The tabular Q-learning motion planner (paper section 2, tables 2, 3, 9 and 10).

Pure core, each equation written once over the SCALAR / VECTOR backends of :mod:`~services.planner.ops`:
:mod:`~services.planner.features` (eq. 2-4), :mod:`~services.planner.kinematics` (eq. 5),
:mod:`~services.planner.reward` (eq. 7-11), :mod:`~services.planner.policy_side` (the paper's hysteresis and
zero-lock), :mod:`~services.planner.governors` (ours), :mod:`~services.planner.decision` (the greedy decision
and the order of the mechanisms), :mod:`~services.planner.episodes` (transition, termination, environments),
:mod:`~services.planner.variants` (table 9), :mod:`~services.planner.policy` (the frozen policy and the
service's planner core), :mod:`~services.planner.tables` (the shipped Q-tables) and
:mod:`~services.planner.baseline` (a classical move-to-pose controller). Offline jobs:
:mod:`~services.planner.trainer`, :mod:`~services.planner.evaluate`, :mod:`~services.planner.experiments`,
:mod:`~services.planner.bench`. The bus wiring is :mod:`~services.planner.node`.

Deployed: the planner process: ``node``, ``policy`` and the decision process it shares with training
(``decision``, ``features``, ``kinematics``, ``reward``, ``policy_side``, ``governors``, ``episodes``,
``ops``, ``tables``, ``errors``); ``baseline`` when a mission names it. Tooling (CLI commands, training,
benches; never imported by the running service, checked by tests/test_layout.py): ``bench``, ``cli``,
``evaluate``, ``experiments``, ``plots``, ``trainer``, ``variants``.
"""

# Modules of this package the service process loads only when configured to (module docstring).
DEPLOYED_LAZY: tuple[str, ...] = ("baseline",)
# Modules that are tooling, not part of the running service.
TOOLING: tuple[str, ...] = ("bench", "cli", "evaluate", "experiments", "plots", "trainer", "variants")
