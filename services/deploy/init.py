"""``goalreach deploy init DIR``: everything a secure deployment needs, generated into one folder.

Layout (every key, password and config holding a password is mode 0600, folders 0700)::

    DIR/.gitignore                   "*": git ignores the whole folder wherever it lies
    DIR/deployment.json              robots, hosts, identities, paths (no secrets)
    DIR/ca/ca.pem, ca.key            the deployment's CA; ca.key signs nothing after init: keep it offline
    DIR/router/zenoh.json5           router config: tls/ listener, mTLS, usrpwd dictionary, access control
    DIR/router/{ca,cert}.pem key.pem users.txt
    DIR/identities/<id>/zenoh.json5  one client config per identity (TLS, its certificate, user/password)
    DIR/identities/<id>/{ca,cert}.pem key.pem

Each ``router/`` and ``identities/<id>/`` folder is self-contained: copy exactly one of them to the host
that runs that process (the router host gets ``router/``, the robot computer ``identities/robot.r1/`` and
so on). Paths inside the configs are absolute, under ``base`` (default: DIR itself), so the folder must
sit at the same path on the host or in the container that uses it (compose mounts it there).

The configs are written as JSON (a subset of JSON5, read by Zenoh's ``Config.from_file`` by extension) so
that the tests can load them back without a JSON5 parser.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.deploy import acl, pki
from shared.bus import RECONNECT_RETRY
from shared.keys import check_id

log = logging.getLogger(__name__)

MANIFEST = "deployment.json"
ZENOH_FILE = "zenoh.json5"
DEFAULT_PORT = 7447
# Names the router certificate always carries, so that the local stack (`goalreach up --secure`) and the
# tests reach it on loopback with name verification on.
LOOPBACK_HOSTS = ("localhost", "127.0.0.1")


class DeployError(RuntimeError):
    """The deployment folder cannot be written or read (exists already, missing files, bad names)."""


@dataclass(frozen=True)
class Deployment:
    """What :func:`init` wrote, as recorded in ``deployment.json``."""

    directory: Path
    base: Path
    robots: list[str]
    hosts: list[str]

    def router_config(self) -> Path:
        return self.directory / "router" / ZENOH_FILE

    def client_config(self, service: str, robot_id: str | None = None) -> Path:
        """The client config of ``service`` (of ``robot_id``, for a per-robot service)."""
        return self.directory / "identities" / acl.identity(service, robot_id) / ZENOH_FILE

    def credentials(self, service: str, robot_id: str | None = None) -> tuple[str, str]:
        """``(user, password)`` of an identity, read back from its client config."""
        usrpwd = read_config(self.client_config(service, robot_id))["transport"]["auth"]["usrpwd"]
        return usrpwd["user"], usrpwd["password"]


def _write(path: Path, data: bytes | str, *, secret: bool) -> None:
    # Create with the final mode from the start (no window where a secret is world-readable).
    for folder in reversed([path.parent, *path.parent.parents]):
        if not folder.exists():
            folder.mkdir(mode=0o700)
    raw = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
    with os.fdopen(fd, "wb") as out:
        out.write(raw)


def _json5(comment: str, conf: dict[str, Any]) -> str:
    lines = [f"// {line}".rstrip() for line in comment.splitlines()]
    return "\n".join(lines) + "\n" + json.dumps(conf, indent=2) + "\n"


def _tls_link(folder: Path, *, server: bool) -> dict[str, Any]:
    tls: dict[str, Any] = {"root_ca_certificate": str(folder / "ca.pem"), "enable_mtls": True}
    if server:
        tls |= {"listen_certificate": str(folder / "cert.pem"), "listen_private_key": str(folder / "key.pem")}
    else:
        tls |= {
            "connect_certificate": str(folder / "cert.pem"),
            "connect_private_key": str(folder / "key.pem"),
            # Check the router's certificate names the host we dialled (on by default; said so on purpose).
            "verify_name_on_connect": True,
        }
    # Only TLS links exist on a secure node: a tcp/ endpoint fails instead of silently going plain.
    return {"protocols": ["tls"], "tls": tls}


def router_config(base: Path, robots: Sequence[str], listen: str) -> dict[str, Any]:
    """The router's Zenoh config: TLS-only listener, mTLS, user/password dictionary, access control."""
    folder = base / "router"
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": _tls_link(folder, server=True),
            "auth": {"usrpwd": {"dictionary_file": str(folder / "users.txt")}},
        },
        "access_control": acl.access_control(robots),
    }


def client_config(base: Path, who: str, password: str) -> dict[str, Any]:
    """One identity's Zenoh client config; goalreach's settings add mode, endpoints and scouting on top
    (``shared.bus.zenoh_config`` sets ``connect/endpoints``, ``timeout_ms`` and ``exit_on_failure``; the
    reconnection period set here is left alone)."""
    folder = base / "identities" / who
    return {
        "mode": "client",
        # How often the client dials its router again once the session is lost: Zenoh 1.10's client retries
        # for ever (connect/exit_on_failure governs the first connection only), backing off 1, 2, 4, 4 s by
        # default, which brought every session back 3.75 s after a restarted router listened again; with
        # shared.bus's 250 ms doubling to 1 s they came back in 0.51 s (README "Across hosts, measured").
        # Written into the file so that a deployment read by another Zenoh client behaves the same.
        "connect": {"retry": dict(RECONNECT_RETRY)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            "link": _tls_link(folder, server=False),
            "auth": {"usrpwd": {"user": who, "password": password}},
        },
    }


def _check_host(host: str) -> str:
    if not host or any(c.isspace() or c in "/,#@" for c in host):
        raise DeployError(f"bad host name {host!r}: give a DNS name or an IP address")
    return host


def init(
    directory: Path,
    robots: Sequence[str] = ("r1",),
    hosts: Sequence[str] = (),
    *,
    base: Path | None = None,
    listen: str = f"tls/0.0.0.0:{DEFAULT_PORT}",
) -> Deployment:
    """Generate a CA, certificates, credentials and Zenoh configs for ``robots`` into ``directory``.

    ``hosts``: extra names (DNS or IP) the router certificate is valid for, besides localhost and
    127.0.0.1. ``base``: where ``directory`` will be found on the machines that use it (default: its own
    absolute path). Refuses to write into a folder that is not empty: a new CA would silently orphan every
    certificate already copied out of the old one.
    """
    robots = [check_id(r, "robot id") for r in robots]
    if not robots or len(set(robots)) != len(robots):
        raise DeployError(f"robot ids must be given once each, got {robots}")
    hosts = [_check_host(h) for h in hosts]
    directory = directory.resolve()
    if directory.exists() and any(directory.iterdir()):
        raise DeployError(f"{directory} is not empty: deploy init writes a fresh CA into an empty folder")
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    base = (base or directory).absolute()
    acl.check_contract()
    # Wherever the folder lies, even inside a work tree, git ignores all of it (this file included).
    _write(
        directory / ".gitignore",
        "# goalreach deploy init: keys and passwords, never commit\n*\n",
        secret=False,
    )

    ca = pki.new_authority()
    _write(directory / "ca" / "ca.pem", ca.cert_pem, secret=False)
    _write(directory / "ca" / "ca.key", ca.key_pem, secret=True)

    server_names = list(dict.fromkeys([*LOOPBACK_HOSTS, *hosts]))
    router = pki.issue(ca, "router", server_hosts=server_names)
    users: list[str] = []
    identities: list[dict[str, Any]] = []
    for service, robot_id in acl.identities(robots):
        who = acl.identity(service, robot_id)
        # 192 bits from the OS's CSPRNG; urlsafe base64 never contains ':' (the dictionary's separator).
        password = secrets.token_urlsafe(24)
        users.append(f"{who}:{password}")
        issued = pki.issue(ca, who, client=True)
        folder = directory / "identities" / who
        _write(folder / "ca.pem", ca.cert_pem, secret=False)
        _write(folder / "cert.pem", issued.cert_pem, secret=False)
        _write(folder / "key.pem", issued.key_pem, secret=True)
        _write(
            folder / ZENOH_FILE,
            _json5(
                f"goalreach identity {who}: GOALREACH_ZENOH_CONFIG=<this file>, GOALREACH_ZENOH_CONNECT="
                "tls/<router>:7447.\nGenerated by `goalreach deploy init`; holds a password: keep it 0600.",
                client_config(base, who, password),
            ),
            secret=True,
        )
        identities.append({"identity": who, "service": service, "robot_id": robot_id})

    folder = directory / "router"
    _write(folder / "ca.pem", ca.cert_pem, secret=False)
    _write(folder / "cert.pem", router.cert_pem, secret=False)
    _write(folder / "key.pem", router.key_pem, secret=True)
    _write(folder / "users.txt", "\n".join(users) + "\n", secret=True)
    _write(
        folder / ZENOH_FILE,
        _json5(
            "goalreach router: `goalreach router --config <this file>`.\n"
            "Generated by `goalreach deploy init` from the bus contract (services/deploy/acl.py);\n"
            "do not edit: re-run init to change it.",
            router_config(base, robots, listen),
        ),
        secret=False,
    )
    manifest = {
        "created": datetime.now(UTC).isoformat(timespec="seconds"),
        "base": str(base),
        "robots": robots,
        "hosts": server_names,
        "identities": identities,
    }
    _write(directory / MANIFEST, json.dumps(manifest, indent=2) + "\n", secret=False)
    log.info(
        "deployment for robots %s written to %s (%d identities)",
        ", ".join(robots),
        directory,
        len(identities),
    )
    return Deployment(directory, base, robots, server_names)


def read_config(path: Path) -> dict[str, Any]:
    """A config written by :func:`init`, read back: JSON after its leading ``//`` comment lines."""
    lines = path.read_text().splitlines()
    conf: dict[str, Any] = json.loads("\n".join(line for line in lines if not line.startswith("//")))
    return conf


def load(directory: Path) -> Deployment:
    """Read back a deployment folder written by :func:`init`."""
    path = directory / MANIFEST
    try:
        manifest = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise DeployError(
            f"{path}: not a deployment folder ({exc}); run `goalreach deploy init` first"
        ) from exc
    return Deployment(
        directory.resolve(), Path(manifest["base"]), list(manifest["robots"]), list(manifest["hosts"])
    )
