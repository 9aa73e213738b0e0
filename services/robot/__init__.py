"""The simulated 6000 kg skid-steered robot with four hydraulic in-wheel drives (BRIEF section 7).

Deployed: the simulated robot's process: ``node``, ``core`` (the step), ``dynamics`` and ``model`` (the
plant); ``fleet`` (several robots in one process, loaded only when asked for). Tooling (CLI commands,
training, benches; never imported by the running service, checked by tests/test_layout.py): ``bench``,
``cli``, ``response``.
"""

# Modules of this package the service process loads only when configured to (module docstring).
DEPLOYED_LAZY: tuple[str, ...] = ("fleet",)  # several robots in one process (--robots)
# Modules that are tooling, not part of the running service.
TOOLING: tuple[str, ...] = ("bench", "cli", "response")
