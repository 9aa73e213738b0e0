"""The tabular Q-learning motion planner (paper section 2, tables 2, 3, 7 and 8).

Pure core: :mod:`~services.planner.env` (state binning, equation 5, the reward terms, episodes),
:mod:`~services.planner.policy` (the frozen greedy policy with hysteresis and zero-lock) and
:mod:`~services.planner.baseline` (a classical move-to-pose controller). Offline jobs:
:mod:`~services.planner.trainer`, :mod:`~services.planner.evaluate`, :mod:`~services.planner.experiments`.
The bus wiring is :mod:`~services.planner.node`.
"""
