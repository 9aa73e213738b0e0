"""compose.yaml cannot run here (no Docker engine), so check what it says against the code it runs."""

from __future__ import annotations

from pathlib import Path

import yaml

from services.launcher import SERVICE_ORDER
from shared.settings import Settings

REPO = Path(__file__).resolve().parents[2]


def load() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def test_compose_runs_the_router_and_every_service() -> None:
    services = load()["services"]
    assert set(services) == {"router", *SERVICE_ORDER}
    for name in SERVICE_ORDER:
        assert services[name]["command"] == ["service", name]
        assert services[name]["depends_on"] == ["router"]
    assert services["router"]["command"][0] == "router"
    listen = services["router"]["command"][services["router"]["command"].index("--listen") + 1]
    assert listen.startswith("tcp/0.0.0.0:"), "an IPv4 router must listen on 0.0.0.0, not [::]"


def test_compose_environment_is_valid_goalreach_settings() -> None:
    services = load()["services"]
    for name, svc in services.items():
        env = {k: str(v) for k, v in svc["environment"].items() if not str(v).startswith("${")}
        settings = Settings.from_env(env)
        assert settings.bus.connect == ["tcp/router:7447"], name
        assert not settings.bus.multicast_scouting


def test_compose_builds_from_the_dockerfile_that_installs_the_package() -> None:
    services = load()["services"]
    dockerfile = REPO / services["robot"]["build"]["dockerfile"]
    text = dockerfile.read_text()
    assert 'ENTRYPOINT ["goalreach"]' in text and "pip install" in text
    for copied in ("shared", "services", "pyproject.toml"):
        assert copied in text
        assert (REPO / copied).exists()
    install = [line for line in text.splitlines() if "pip install" in line]
    assert install and all("train" not in line and "torch" not in line for line in install), (
        "running services must not need torch"
    )


def test_compose_keeps_the_latch_and_requires_the_token() -> None:
    services = load()["services"]
    sup = services["supervisor"]
    state = sup["environment"]["GOALREACH_STATE_DIR"]
    assert any(v.endswith(":" + state) for v in sup["volumes"]), "the latch must outlive the container"
    token = services["mission"]["environment"]["GOALREACH_API_TOKEN"]
    assert token.startswith("${GOALREACH_API_TOKEN:?"), "no default token: compose must refuse without one"
    assert services["localization"]["environment"]["GOALREACH_LOCALIZATION"] == "stereo"
