"""``goalreach service supervisor``: the safety supervisor (Run, Warning, Brake, Safe-return)."""

from __future__ import annotations

import argparse
import os
import sys

from services.supervisor.core import Supervisor, SupervisorConfigError, check_guard_band
from services.supervisor.node import SupervisorNode
from shared.bus import Bus
from shared.params import ParamsError, load_params
from shared.runtime import serve
from shared.settings import Settings, SettingsError


def main(argv: list[str] | None = None) -> int:
    argparse.ArgumentParser(prog="goalreach service supervisor", description=__doc__).parse_args(argv)
    try:
        settings = Settings.from_env(os.environ)
        params = load_params(settings.profile)
        # The paper's guard-band condition, checked before anything starts.
        check_guard_band(params.supervisor)
    except (SettingsError, ParamsError, SupervisorConfigError) as exc:
        sys.stderr.write(f"goalreach service supervisor: {exc}\n")
        return 2

    def build(bus: Bus) -> SupervisorNode:
        return SupervisorNode(bus, settings, Supervisor(params.supervisor))

    return serve("supervisor", settings, build)


if __name__ == "__main__":
    sys.exit(main())
