"""``goalreach service supervisor``: the safety supervisor (Run, Warning, Brake, Safe-return)."""

from __future__ import annotations

import json
import logging
import os
import sys

from services.cliformat import service_parser
from services.supervisor.core import Supervisor, SupervisorConfigError, check_guard_band
from services.supervisor.node import SupervisorNode, state_file
from shared.bus import Bus
from shared.exitcodes import ExitCode
from shared.params import ParamsError, load_params
from shared.runtime import serve
from shared.settings import Settings, SettingsError


def main(argv: list[str] | None = None) -> int:
    service_parser("goalreach service supervisor", __doc__).parse_args(argv)
    try:
        settings = Settings.from_env(os.environ)
        params = load_params(settings.profile)
        # The paper's guard-band condition, checked before anything starts.
        check_guard_band(params.supervisor)
    except (SettingsError, ParamsError, SupervisorConfigError) as exc:
        sys.stderr.write(f"goalreach service supervisor: {exc}\n")
        return ExitCode.BAD_INPUT

    path = state_file(settings.state_dir, settings.robot_id) if settings.state_dir is not None else None
    # The goal time budget needs the planner's speed limits (table 3).
    limits = (params.planner.v_max_mps, params.planner.omega_max_radps)
    core = Supervisor(params.supervisor, limits)
    if path is not None and path.exists():
        try:
            core = Supervisor.restore(params.supervisor, json.loads(path.read_text()), limits=limits)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            # Fail closed: a safety state that cannot be read must not be replaced by "nothing happened".
            sys.stderr.write(
                f"goalreach service supervisor: cannot restore {path}: {exc}; inspect it, or remove it to "
                "start without the saved latch\n"
            )
            return ExitCode.BAD_INPUT

    def build(bus: Bus) -> SupervisorNode:
        if path is None:
            logging.getLogger("supervisor").warning(
                "GOALREACH_STATE_DIR is not set: a restart of this supervisor forgets its latch"
            )
        elif core.mission is not None:
            logging.getLogger("supervisor").warning(
                "restored from %s: mission %s, mode %s, latched %s",
                path,
                core.mission.mission_id,
                core.mode.value,
                core.latched,
            )
        return SupervisorNode(bus, settings, core, state_path=path)

    return serve("supervisor", settings, build)


if __name__ == "__main__":
    sys.exit(main())
