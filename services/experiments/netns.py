"""Test hosts in Linux network namespaces: a star of veth links around a router namespace.

Topology (the leaves cannot reach each other, so everything crosses the router's host)::

    leaf 1: 10.91.1.2 --- 10.91.1.1 hub 10.91.2.1 --- 10.91.2.2 leaf 2   (and so on, one subnet per leaf)

Needs root and iproute2. Traffic stays inside the namespaces this module creates; :func:`star` deletes them
however it is left.

Besides the star itself: :func:`entered` runs the calling thread inside a namespace (so that one process can
open Zenoh sessions and HTTP connections from a leaf), :func:`set_link` takes a link down and up (a
partition), :func:`tbf` caps a link's egress with a token bucket (this kernel has no ``netem``), and
:func:`link_counters` and :func:`qdisc_counters` read what crossed a link.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

CLONE_NEWNET = 0x40000000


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
    tag: str = ""

    def hub_link(self, leaf: int) -> str:
        """The hub's end (in the hub namespace) of the veth link to leaf ``leaf``."""
        return f"gr{self.tag}h{leaf}"

    def leaf_link(self, leaf: int) -> str:
        """The leaf's end (in the leaf's namespace) of its veth link to the hub."""
        return f"gr{self.tag}l{leaf}h"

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
        made = Star(hub, leaves, tag)
        for i, leaf in enumerate(leaves):
            hub_if, leaf_if = made.hub_link(i), made.leaf_link(i)
            ip("link", "add", hub_if, "netns", hub, "type", "veth", "peer", "name", leaf_if, "netns", leaf)
            ip("-n", hub, "addr", "add", f"10.91.{i + 1}.1/24", "dev", hub_if)
            ip("-n", leaf, "addr", "add", f"10.91.{i + 1}.2/24", "dev", leaf_if)
            ip("-n", hub, "link", "set", hub_if, "up")
            ip("-n", leaf, "link", "set", leaf_if, "up")
        yield made
    finally:
        for name in (hub, *leaves):
            subprocess.run(["ip", "netns", "del", name], capture_output=True, timeout=10)


@contextmanager
def entered(ns: str) -> Iterator[None]:
    """Run the calling thread inside namespace ``ns`` until exit, then back in its own.

    Only the calling thread moves (``setns(2)``); threads it starts meanwhile are born in ``ns`` and stay
    there. Zenoh's runtime threads are created with the first session of a process and live as long as it,
    so a process that opened a session in here must not open sessions elsewhere later: keep this to
    processes that exist for it (an experiment's command, a test's subprocess), never a test runner.
    """
    libc = ctypes.CDLL(None, use_errno=True)
    own = os.open("/proc/thread-self/ns/net", os.O_RDONLY)
    try:
        target = os.open(f"/run/netns/{ns}", os.O_RDONLY)
    except OSError as exc:
        os.close(own)
        raise NetnsError(f"no network namespace {ns!r}: {exc}") from exc
    try:
        if libc.setns(target, CLONE_NEWNET) != 0:
            raise NetnsError(f"setns into {ns!r}: {os.strerror(ctypes.get_errno())}")
        try:
            yield
        finally:
            if libc.setns(own, CLONE_NEWNET) != 0:
                raise NetnsError(f"setns back from {ns!r}: {os.strerror(ctypes.get_errno())}")
    finally:
        os.close(target)
        os.close(own)


def set_link(ns: str, link: str, up: bool) -> None:
    """``ip link set <link> up|down`` in ``ns``; down cuts a veth pair both ways (the peer loses carrier)."""
    ip("-n", ns, "link", "set", link, "up" if up else "down")


def tbf(ns: str, link: str, rate_bps: float, burst_bytes: int, latency_ms: float) -> None:
    """Cap ``link``'s egress in ``ns`` with a token bucket: ``rate_bps`` bits/s, ``burst_bytes`` deep, and a
    queue of at most ``latency_ms`` at that rate (tbf drops what would wait longer)."""
    subprocess.run(
        [
            *in_ns(ns, "tc"),
            "qdisc",
            "replace",
            "dev",
            link,
            "root",
            "tbf",
            "rate",
            f"{round(rate_bps)}bit",
            "burst",
            str(burst_bytes),
            "latency",
            f"{latency_ms:g}ms",
        ],
        check=True,
        capture_output=True,
        timeout=10,
    )


def clear_qdisc(ns: str, link: str) -> None:
    """Remove ``link``'s root qdisc (back to the default); no error when there is none."""
    subprocess.run([*in_ns(ns, "tc"), "qdisc", "del", "dev", link, "root"], capture_output=True, timeout=10)


def link_counters(ns: str, link: str) -> dict[str, int]:
    """The kernel's counters of ``link`` in ``ns``: ``rx_bytes``, ``tx_bytes``, ``rx_packets``,
    ``tx_packets``."""
    out = subprocess.run(
        ["ip", "-n", ns, "-s", "-j", "link", "show", "dev", link],
        check=True,
        capture_output=True,
        text=True,
        timeout=10,
    )
    stats = json.loads(out.stdout)[0]["stats64"]
    return {
        "rx_bytes": int(stats["rx"]["bytes"]),
        "tx_bytes": int(stats["tx"]["bytes"]),
        "rx_packets": int(stats["rx"]["packets"]),
        "tx_packets": int(stats["tx"]["packets"]),
    }


def qdisc_counters(ns: str, link: str) -> dict[str, Any]:
    """The root qdisc of ``link`` and its counters (``kind``, ``bytes``, ``packets``, ``drops``,
    ``overlimits``, ``backlog``), as ``tc -s -j`` gives them."""
    out = subprocess.run(
        [*in_ns(ns, "tc"), "-s", "-j", "qdisc", "show", "dev", link],
        check=True,
        capture_output=True,
        text=True,
        timeout=10,
    )
    for q in json.loads(out.stdout):
        if q.get("root"):
            keys = ("kind", "bytes", "packets", "drops", "overlimits", "backlog", "requeues")
            return {k: q[k] for k in keys if k in q}
    return {}
