"""Settings of the mission service, read once from ``GOALREACH_*`` variables in ``main``.

| variable | field | default |
|---|---|---|
| GOALREACH_HTTP_HOST | http_host | 127.0.0.1 |
| GOALREACH_HTTP_PORT | http_port | 8080 |
| GOALREACH_API_TOKEN | api_token (bearer token of every mutating endpoint) | random, logged at start |
| GOALREACH_DB_PATH | db_path (SQLite file) | runs/mission.sqlite3 |
| GOALREACH_WEB_DIR | web_dir (the dashboard's static files) | the repository's web/ |
| GOALREACH_TELEMETRY_HZ | telemetry_hz (WebSocket frame rate, wall clock) | 20 |
| GOALREACH_TRAIL_POINTS | trail_points (trajectory points kept in memory) | 5000 |

The settings common to every process (robot id, bus, clock) come from :class:`shared.settings.Settings`.
"""

from __future__ import annotations

import secrets
from collections.abc import Mapping
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, SecretStr, ValidationError

from shared.settings import ENV_PREFIX, Settings, SettingsError

REPO_WEB_DIR = Path(__file__).resolve().parents[2] / "web"


class MissionSettings(BaseModel):
    """Everything the mission service needs, validated once."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    common: Settings = Field(default_factory=Settings)
    http_host: str = Field(default="127.0.0.1", min_length=1)
    http_port: int = Field(default=8080, ge=0, le=65535, description="0 lets the OS pick a free port")
    api_token: SecretStr = Field(min_length=8, description="bearer token of every mutating endpoint")
    token_generated: bool = Field(default=False, description="no token was configured: one was generated")
    db_path: Path = Path("runs/mission.sqlite3")
    web_dir: Path = REPO_WEB_DIR
    telemetry_hz: float = Field(default=20.0, ge=10.0, le=50.0, description="WebSocket frames per wall s")
    trail_points: int = Field(default=5000, ge=10, le=200_000)

    @classmethod
    def from_env(cls, env: Mapping[str, str], **overrides: object) -> MissionSettings:
        """Build the settings from ``env`` (pass ``os.environ``); ``overrides`` win (command-line flags)."""

        def get(name: str) -> str | None:
            value = env.get(ENV_PREFIX + name)
            return value if value not in (None, "") else None

        data: dict[str, object] = {"common": Settings.from_env(env)}
        for name, field in (
            ("HTTP_HOST", "http_host"),
            ("HTTP_PORT", "http_port"),
            ("API_TOKEN", "api_token"),
            ("DB_PATH", "db_path"),
            ("WEB_DIR", "web_dir"),
            ("TELEMETRY_HZ", "telemetry_hz"),
            ("TRAIL_POINTS", "trail_points"),
        ):
            if (v := get(name)) is not None:
                data[field] = v
        data.update({k: v for k, v in overrides.items() if v is not None})
        if "api_token" not in data:
            # Mutating endpoints are never open: without a configured token the service makes one up and
            # logs it, so a local user can still drive it while nothing on the network can.
            data["api_token"] = secrets.token_urlsafe(24)
            data["token_generated"] = True
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first.get("loc", ()))
            raise SettingsError(f"setting {where}: {first.get('msg')}") from exc
