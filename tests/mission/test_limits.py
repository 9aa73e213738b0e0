"""Hostile and heavy clients against the real mission-service process (uvicorn on 127.0.0.1, a real router).

* A 100 MB POST, unauthenticated, with Content-Length or chunked: answered 401/413 at once, the server's
  resident memory grows by less than 1 MiB (peak RSS from ``/proc/<pid>/status``, the peak reset first via
  ``/proc/<pid>/clear_refs`` where the kernel allows it, else sampled every few milliseconds).
* The same chunked body with the token: 413 once the limit is passed, the rest never read.
* 200 telemetry WebSockets (the cap): the 201st is refused with 503; ten clients that never read are
  dropped; the others keep their frame rate; the API answers quickly; the bus worker keeps up with 100 Hz
  of poses (nothing dropped, the latest pose is current).
* Origin and authorization of the WebSocket; the generated token is written to a 0600 file, never logged.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import os
import select
import socket
import stat
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from websockets.asyncio.client import connect as aconnect
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from services.launcher import ProcessGroup
from shared.keys import Topic
from shared.messages import Pose
from tests.mission.conftest import (
    AUTH,
    TOKEN,
    MissionService,
    bus_sessions,
    start_mission_service,
    start_router,
    wait_until,
)

pytestmark = pytest.mark.integration
log = logging.getLogger(__name__)
MiB = 1 << 20
HUGE = 100_000_000
WS_CAP = 200
SLOW_CLIENTS = 10


@pytest.fixture(scope="module")
def limited(tmp_path_factory) -> Iterator[tuple[MissionService, str]]:
    """A router and the mission service with the default body limit and a 200-client WebSocket cap."""
    group = ProcessGroup()
    try:
        endpoint = start_router(group)
        svc = start_mission_service(
            group,
            endpoint,
            tmp_path_factory.mktemp("limits") / "mission.sqlite3",
            extra_env={
                "GOALREACH_WS_MAX_CLIENTS": str(WS_CAP),
                "GOALREACH_WS_SEND_TIMEOUT_S": "0.5",
                # A smaller kernel buffer than the default 64 KiB: the stalled clients fill it sooner.
                "GOALREACH_HTTP_SEND_BUFFER_BYTES": "16384",
            },
        )
        yield svc, endpoint
        svc.client.close()
    finally:
        group.stop()


# --- memory -------------------------------------------------------------------------------------


def _status_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {field} in /proc/{pid}/status")


class PeakRss:
    """The server's resident-memory growth over a block: peak minus the level before, in bytes."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self._stop = threading.Event()
        self._peak_sampled = 0

    def __enter__(self) -> PeakRss:
        try:
            # "5" resets VmHWM to the current RSS, so the kernel's own peak covers exactly this block.
            Path(f"/proc/{self.pid}/clear_refs").write_text("5")
            self.exact = True
        except OSError:
            self.exact = False
        self.before = _status_kib(self.pid, "VmRSS")
        self._peak_sampled = self.before
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self) -> None:
        deadline = time.monotonic() + 60.0
        while not self._stop.is_set() and time.monotonic() < deadline:
            self._peak_sampled = max(self._peak_sampled, _status_kib(self.pid, "VmRSS"))
            time.sleep(0.002)

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5.0)
        peak = self._peak_sampled
        if self.exact:
            peak = max(peak, _status_kib(self.pid, "VmHWM"))
        self.growth = (peak - self.before) * 1024


# --- a client that sends a huge body ----------------------------------------------------------


def post_huge(port: int, *, chunked: bool, auth: bool, total: int = HUGE) -> tuple[int, float, int]:
    """POST ``total`` bytes to /api/v1/missions over a raw socket, stopping when the server answers.

    Returns the status, the seconds from the first byte sent to the status line, and the bytes sent.
    """
    head = f"POST /api/v1/missions HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Type: application/json\r\n"
    head += "Transfer-Encoding: chunked\r\n" if chunked else f"Content-Length: {total}\r\n"
    if auth:
        head += f"Authorization: Bearer {TOKEN}\r\n"
    piece = b" " * 65536
    frame = (b"10000\r\n" + piece + b"\r\n") if chunked else piece
    sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    try:
        t0 = time.perf_counter()
        sock.sendall((head + "\r\n").encode())
        sock.setblocking(False)
        sent, offset, reply = 0, 0, b""
        deadline = time.monotonic() + 20.0
        while b"\r\n" not in reply and time.monotonic() < deadline:
            readable, writable, _ = select.select([sock], [sock] if sent < total else [], [], 0.2)
            if readable:
                data = sock.recv(65536)
                if not data:
                    break
                reply += data
                continue
            if writable:
                try:
                    n = sock.send(memoryview(frame)[offset:])
                except (BrokenPipeError, ConnectionResetError, BlockingIOError):
                    continue
                sent += n
                offset = (offset + n) % len(frame)
        latency = time.perf_counter() - t0
    finally:
        sock.close()
    assert reply.startswith(b"HTTP/1.1 "), f"no answer after sending {sent} bytes: {reply[:200]!r}"
    return int(reply.split()[1]), latency, sent


def _warm_up(svc: MissionService) -> None:
    # Load every code path once (the error responses included) so the measurement sees no first-use cost.
    for _ in range(3):
        svc.client.post("/api/v1/missions", content=b"{}", headers={"Content-Type": "application/json"})
        post_huge(svc.port, chunked=False, auth=False, total=2 * MiB)
        post_huge(svc.port, chunked=True, auth=False, total=2 * MiB)


@pytest.mark.parametrize("chunked", [False, True], ids=["content-length", "chunked"])
def test_huge_unauthenticated_post_is_refused_at_once_without_memory_growth(limited, chunked: bool) -> None:
    svc, _ = limited
    _warm_up(svc)
    with PeakRss(svc.proc.pid) as rss:  # type: ignore[attr-defined]
        status, latency, sent = post_huge(svc.port, chunked=chunked, auth=False)
    assert status in (401, 413), status
    assert latency < 1.0, f"answered after {latency:.3f} s"
    assert sent < HUGE // 2, f"the client could send {sent} bytes: the server kept reading"
    assert rss.growth < MiB, f"server RSS grew by {rss.growth / 1024:.0f} KiB (exact peak: {rss.exact})"
    log.info(
        "unauthenticated %s 100 MB POST: %d after %.1f ms, client sent %.1f MiB, server RSS growth %.0f KiB",
        "chunked" if chunked else "Content-Length",
        status,
        latency * 1000,
        sent / MiB,
        rss.growth / 1024,
    )


def test_oversized_authenticated_bodies_get_413_before_they_are_read(limited) -> None:
    svc, _ = limited
    status, latency, sent = post_huge(svc.port, chunked=False, auth=True)
    assert status == 413 and latency < 1.0, (status, latency)
    with PeakRss(svc.proc.pid) as rss:  # type: ignore[attr-defined]
        status, latency, sent = post_huge(svc.port, chunked=True, auth=True)
    assert status == 413, status
    assert latency < 2.0 and sent < HUGE // 2, (latency, sent)
    # The app may hold up to the 1 MiB limit (and one copy of it) before it stops.
    assert rss.growth < 4 * MiB, f"server RSS grew by {rss.growth / 1024:.0f} KiB"
    r = svc.client.post("/api/v1/missions", content=b"[" * (2 * MiB), headers=AUTH)
    assert r.status_code == 413 and r.json()["detail"] == "body_too_large", r.text
    counters = svc.get("/api/v1/health").json()["counters"]
    assert counters["http_body_too_large"] >= 3, counters


# --- the WebSocket --------------------------------------------------------------------------------


def test_websocket_needs_the_token_or_a_ticket_and_the_pages_origin(limited) -> None:
    svc, _ = limited
    url = f"ws://127.0.0.1:{svc.port}/api/v1/telemetry/ws"
    for headers, code in (({}, 401), ({"Authorization": "Bearer not-the-token"}, 403)):
        with pytest.raises(InvalidStatus) as refused:
            connect(url, open_timeout=5, additional_headers=headers).close()
        assert refused.value.response.status_code == code
    with pytest.raises(InvalidStatus) as refused:
        evil = "http://evil.example"
        connect(url, open_timeout=5, additional_headers=AUTH, origin=evil).close()  # type: ignore[arg-type]
    assert refused.value.response.status_code == 403
    assert b"origin_not_allowed" in refused.value.response.body
    ticket = svc.post("/api/v1/telemetry/ticket").json()["ticket"]
    same_origin = f"http://127.0.0.1:{svc.port}"
    with connect(f"{url}?ticket={ticket}", open_timeout=5, origin=same_origin) as ws:  # type: ignore[arg-type]
        assert json.loads(ws.recv(timeout=5.0))["type"] == "telemetry"
    with pytest.raises(InvalidStatus) as refused:
        connect(f"{url}?ticket={ticket}", open_timeout=5).close()
    assert refused.value.response.status_code == 401, "a ticket is good for one connection"


def _stalled_client(port: int) -> socket.socket:
    """A WebSocket client with a tiny receive buffer that completes the handshake and then never reads."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    sock.settimeout(5.0)
    sock.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            f"GET /api/v1/telemetry/ws?hz=50 HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            f"Authorization: Bearer {TOKEN}\r\n\r\n"
        ).encode()
    )
    reply = b""
    while b"\r\n\r\n" not in reply and len(reply) < 4096:
        reply += sock.recv(1)  # byte by byte: not one byte of a frame is read past the handshake
    assert reply.startswith(b"HTTP/1.1 101"), reply
    return sock


def test_200_websocket_clients_slow_ones_are_dropped_and_the_rest_keep_up(limited) -> None:
    svc, endpoint = limited
    url = f"ws://127.0.0.1:{svc.port}/api/v1/telemetry/ws?hz=10"
    stop = threading.Event()
    published: list[float] = []

    with bus_sessions(endpoint, "localization") as (bus,):
        pub = bus.publisher(Topic.POSE)

        def poses() -> None:
            # 100 Hz of poses through the bridge's worker while the WebSockets are busy.
            t = 0.0
            deadline = time.monotonic() + 60.0
            while not stop.is_set() and time.monotonic() < deadline:
                t += 0.01
                pub.put(Pose(stamp_s=t, x_m=t % 10.0, y_m=1.0, theta_rad=0.0))
                published.append(t)
                time.sleep(0.01)

        feeder = threading.Thread(target=poses, daemon=True)
        feeder.start()
        stalled = [_stalled_client(svc.port) for _ in range(SLOW_CLIENTS)]
        try:
            result = asyncio.run(_fast_clients(svc, url, WS_CAP - SLOW_CLIENTS))
        finally:
            stop.set()
            feeder.join(5.0)
            for s in stalled:
                s.close()

    counts, window_s, health_s, dropped, refused_201st = result
    rates = sorted(c / window_s for c in counts)
    log.info(
        "%d reading + %d stalled clients: frame rate min %.1f / median %.1f Hz (asked 10), /health max "
        "%.0f ms, stalled dropped %d, 201st client: %d",
        len(counts),
        SLOW_CLIENTS,
        rates[0],
        rates[len(rates) // 2],
        max(health_s) * 1000,
        dropped,
        refused_201st,
    )
    assert refused_201st == 503, "the cap refuses the 201st client"
    assert dropped >= SLOW_CLIENTS, f"only {dropped} of the {SLOW_CLIENTS} stalled clients were dropped"
    assert rates[0] >= 5.0, f"a reading client got only {rates[0]:.1f} frames/s while others stalled"
    assert max(health_s) < 1.0, f"/api/v1/health took up to {max(health_s):.2f} s"
    counters = svc.get("/api/v1/health").json()["counters"]
    drops = [k for k in counters if k.startswith("inbox_dropped_")]
    assert not drops, f"the bus worker fell behind: {counters}"
    pose = svc.get("/api/v1/telemetry").json()["pose"]
    assert pose is not None and published, "poses arrive"
    assert pose["stamp_s"] >= published[-1] - 0.5, f"the latest pose is stale: {pose}, sent {published[-1]}"
    wait_until(lambda: svc.get("/api/v1/health").json()["counters"]["ws_clients"] == 0, 10.0, "slots freed")


async def _fast_clients(
    svc: MissionService, url: str, n: int
) -> tuple[list[int], float, list[float], int, int]:
    clients = []
    for _ in range(n):
        clients.append(await aconnect(url, open_timeout=10, additional_headers=AUTH, max_queue=4))
    refused = 0
    try:
        await aconnect(url, open_timeout=10, additional_headers=AUTH)
    except InvalidStatus as exc:
        refused = exc.response.status_code
    counts = [0] * n

    async def read(i: int) -> None:
        async for _ in clients[i]:
            counts[i] += 1

    readers = [asyncio.ensure_future(read(i)) for i in range(n)]
    health_s: list[float] = []
    dropped = 0
    async with httpx.AsyncClient(base_url=svc.base_url, timeout=5.0) as http:
        await asyncio.sleep(0.5)  # the readers are running
        counts[:] = [0] * n
        t0 = time.monotonic()
        deadline = t0 + 20.0
        # At least 3 s of measurement, and until the stalled clients have been dropped (bounded).
        while time.monotonic() < deadline:
            t = time.monotonic()
            r = await http.get("/api/v1/health")
            health_s.append(time.monotonic() - t)
            dropped = r.json()["counters"]["ws_dropped_slow"]
            if dropped >= SLOW_CLIENTS and time.monotonic() - t0 >= 3.0:
                break
            await asyncio.sleep(0.1)
        window_s = time.monotonic() - t0
        snapshot = list(counts)
    for task in readers:
        task.cancel()
    await asyncio.gather(*readers, return_exceptions=True)
    await asyncio.gather(*(c.close() for c in clients), return_exceptions=True)
    return snapshot, window_s, health_s, dropped, refused


# --- the generated token ------------------------------------------------------------------------


def test_a_generated_token_goes_to_a_private_file_and_never_to_the_log(group, tmp_path) -> None:
    endpoint = start_router(group)
    log_path = tmp_path / "mission.log"
    svc = start_mission_service(
        group,
        endpoint,
        tmp_path / "mission.sqlite3",
        extra_env={"GOALREACH_API_TOKEN": "", "GOALREACH_LOG_LEVEL": "INFO"},
        log_path=log_path,
    )
    token_file = tmp_path / "mission.token"
    token = token_file.read_text().strip()
    assert len(token) >= 16
    assert stat.S_IMODE(token_file.stat().st_mode) == 0o600
    log_text = log_path.read_text()
    assert str(token_file) in log_text, log_text
    assert token not in log_text, "the token must never be logged"
    r = svc.client.post("/api/v1/telemetry/ticket", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 201, r.text
