"""``goalreach service mission``: the mission service (HTTP API, dashboard, bus bridge) for one robot."""

from __future__ import annotations

import argparse
import logging
import os
import sys

import uvicorn
import zenoh

from services.mission.app import create_app
from services.mission.bridge import Bridge
from services.mission.db import Database, DatabaseError
from services.mission.settings import MissionSettings
from shared.bus import Bus, open_session
from shared.runtime import setup_logging, stop_event_on_signals
from shared.settings import SettingsError

log = logging.getLogger("mission")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="goalreach service mission", description=__doc__)
    parser.add_argument("--host", help="overrides GOALREACH_HTTP_HOST")
    parser.add_argument("--port", type=int, help="overrides GOALREACH_HTTP_PORT")
    parser.add_argument("--db", help="SQLite file; overrides GOALREACH_DB_PATH")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = MissionSettings.from_env(
            os.environ, http_host=args.host, http_port=args.port, db_path=args.db
        )
    except SettingsError as exc:
        sys.stderr.write(f"goalreach service mission: {exc}\n")
        return 2
    common = settings.common
    setup_logging(common.log_level, "mission")
    if settings.token_generated:
        log.warning(
            "GOALREACH_API_TOKEN is not set: mutating endpoints accept this generated token: %s",
            settings.api_token.get_secret_value(),
        )
    try:
        db = Database(settings.db_path)
    except DatabaseError as exc:
        log.error("%s", exc)
        return 2
    try:
        with open_session(common.bus) as session:
            bus = Bus(session, common.robot_id, "mission")
            bridge = Bridge(bus, db, settings)
            try:
                bridge.start()
                app = create_app(settings, bridge)
                config = uvicorn.Config(
                    app,
                    host=settings.http_host,
                    port=settings.http_port,
                    log_config=None,
                    access_log=common.log_level == "DEBUG",
                    lifespan="off",
                    # Open WebSockets must not hold a stop up: the launcher kills what lingers after 8 s.
                    timeout_graceful_shutdown=3,
                )
                log.info(
                    "mission service for robot %s (%s clock): dashboard at http://%s:%d/, database %s",
                    common.robot_id,
                    common.clock.mode,
                    settings.http_host,
                    settings.http_port,
                    settings.db_path,
                )
                # uvicorn handles SIGINT/SIGTERM itself and, once it has stopped serving, re-raises the signal
                # to the handler it found: ours only records it, so the bus and the file are released below.
                stop_event_on_signals()
                server = uvicorn.Server(config)
                server.run()
                if not server.started:
                    log.error(
                        "the HTTP server did not start on %s:%d", settings.http_host, settings.http_port
                    )
                    return 2
            finally:
                bridge.stop()
                bus.close()
    except zenoh.ZError as exc:
        log.error("cannot join the Zenoh network at %s: %s", ", ".join(common.bus.connect), exc)
        return 2
    finally:
        db.close()
    log.info("mission service stopped")
    return 0


if __name__ == "__main__":
    sys.exit(main())
