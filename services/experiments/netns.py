"""Test hosts in Linux network namespaces: a star of veth links around a router namespace.

Topology (the leaves cannot reach each other, so everything crosses the router's host)::

    leaf 1: 10.91.1.2 --- 10.91.1.1 hub 10.91.2.1 --- 10.91.2.2 leaf 2   (and so on, one subnet per leaf)

Needs root and iproute2. Traffic stays inside the namespaces this module creates; :func:`star` deletes them
however it is left.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass


class NetnsError(RuntimeError):
    """Namespaces cannot be created here (no root, no iproute2, a kernel without them)."""


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def why_no_netns() -> str | None:
    """None when namespaces can be created here, else the reason."""
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"grprobe{os.getpid()}"
    try:
        ip("netns", "add", probe)
        ip("netns", "del", probe)
    except (subprocess.CalledProcessError, OSError) as exc:
        return f"cannot create network namespaces here: {exc}"
    return None


@dataclass(frozen=True)
class Star:
    hub: str  # the router's namespace
    leaves: tuple[str, ...]

    def hub_address(self, leaf: int) -> str:
        """The hub's address on the link to leaf ``leaf`` (0-based)."""
        return f"10.91.{leaf + 1}.1"

    def leaf_address(self, leaf: int) -> str:
        return f"10.91.{leaf + 1}.2"


def in_ns(ns: str, *argv: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


@contextmanager
def star(n_leaves: int, tag: str | None = None) -> Iterator[Star]:
    """A hub namespace and ``n_leaves`` leaf namespaces, each on its own veth link to the hub."""
    reason = why_no_netns()
    if reason:
        raise NetnsError(reason)
    tag = tag or f"{os.getpid() % 10000}"
    hub = f"gr{tag}h"
    leaves = tuple(f"gr{tag}l{i}" for i in range(n_leaves))
    try:
        for name in (hub, *leaves):
            ip("netns", "add", name)
            ip("-n", name, "link", "set", "lo", "up")
        for i, leaf in enumerate(leaves):
            hub_if, leaf_if = f"gr{tag}h{i}", f"gr{tag}l{i}h"
            ip("link", "add", hub_if, "netns", hub, "type", "veth", "peer", "name", leaf_if, "netns", leaf)
            ip("-n", hub, "addr", "add", f"10.91.{i + 1}.1/24", "dev", hub_if)
            ip("-n", leaf, "addr", "add", f"10.91.{i + 1}.2/24", "dev", leaf_if)
            ip("-n", hub, "link", "set", hub_if, "up")
            ip("-n", leaf, "link", "set", leaf_if, "up")
        yield Star(hub, leaves)
    finally:
        for name in (hub, *leaves):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)
