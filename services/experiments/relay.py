"""A user-space relay that impairs one link: delay, jitter, loss (UDP), a bandwidth cap and partitions.

This machine's kernel has no ``netem`` qdisc (and no iptables), so the impairments the network experiments
need beyond ``tbf`` and ``ip link set down`` are made here, between a client and its server: the relay
listens on one port (127.0.0.1 unless told otherwise) and forwards everything to one ``target``.

- **TCP** (default): per accepted connection one upstream connection to the target; in each direction every
  chunk read is held for ``delay_ms`` plus a uniform jitter in ``[0, jitter_ms)`` and then written. A chunk
  is never written before the chunk read before it (its due time is the later of its own and the previous
  chunk's), so the byte stream never reorders; jitter shows as bunching, as on a real TCP link. An optional
  cap ``bandwidth_bps`` (bytes per second, per direction) paces the writes through a token bucket of
  ``burst_bytes``. ``loss`` does not exist here: TCP would retransmit it, so loss needs UDP.
- **UDP** (``udp=True``): each datagram from a client address goes out through that client's own upstream
  socket (connected to the target), and the answers come back the same way. Each datagram is dropped with
  probability ``loss``, drawn independently per datagram from a generator seeded by ``seed`` (one generator
  per direction, so the same seed drops the same datagrams of each direction); the others are delayed like
  TCP chunks (order kept) and, with ``bandwidth_bps``, serialised at that rate with a tail drop when more
  than ``max_queue_s`` of traffic is waiting.
- :meth:`Relay.partition` stops forwarding: every connection is dropped (both sides reset), the listening
  socket is closed so that new connections are refused, and datagrams are discarded. :meth:`Relay.heal`
  listens again on the same port.

Everything is bounded: at most ``max_buffer_bytes`` plus one read (``chunk_bytes``) wait per TCP
direction (reading stops until the writer catches up, which is TCP's own flow control towards the sender);
a reader that does not take its bytes within ``stall_timeout_s`` has its connection closed (counted as
``slow_closed``); UDP keeps at most ``max_pending`` datagrams per direction and ``max_peers`` client sockets
(the least recently used is closed).
All of it runs on one asyncio loop in one thread, which :meth:`Relay.close` stops and joins.

Counters (:meth:`Relay.stats`): per direction (``up``: client to target, ``down``: back) bytes and
chunks or datagrams forwarded and dropped, and the measured added delay (p50, p99) of the forwarded ones, from
the moment the relay read them to the moment it handed them to the kernel.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import signal
import socket
import sys
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

DELAY_SAMPLES = 100_000  # measured delays kept per direction (the most recent)


@dataclass
class DirStats:
    """Counters of one direction."""

    bytes: int = 0
    chunks: int = 0  # TCP chunks or UDP datagrams forwarded
    dropped_bytes: int = 0
    dropped: int = 0  # chunks or datagrams dropped (loss, partition, overflow)
    lost: int = 0  # UDP datagrams dropped by the loss draw
    overflow: int = 0  # UDP datagrams dropped because the queue was full
    delays_s: deque[float] = field(default_factory=lambda: deque(maxlen=DELAY_SAMPLES))

    def snapshot(self) -> dict[str, Any]:
        d = sorted(self.delays_s)

        def q(p: float) -> float | None:
            return 1e3 * d[min(len(d) - 1, int(p * len(d)))] if d else None

        return {
            "bytes": self.bytes,
            "chunks": self.chunks,
            "dropped_bytes": self.dropped_bytes,
            "dropped": self.dropped,
            "lost": self.lost,
            "overflow": self.overflow,
            "delay_p50_ms": q(0.5),
            "delay_p99_ms": q(0.99),
            "delay_samples": len(d),
        }


class _Pipe:
    """One TCP direction: a reader filling a bounded delay line and a writer emptying it on time."""

    def __init__(
        self, relay: Relay, src: asyncio.StreamReader, dst: asyncio.StreamWriter, d: DirStats
    ) -> None:
        self.relay, self.src, self.dst, self.d = relay, src, dst, d
        self.queue: deque[tuple[float, float, bytes]] = deque()  # (read at, due, data)
        self.queued = 0
        self.space = asyncio.Event()
        self.space.set()
        self.avail = asyncio.Event()
        self.eof = False
        self.last_due = 0.0

    async def pump_in(self) -> None:
        loop = asyncio.get_running_loop()
        r = self.relay
        while True:
            await self.space.wait()
            data = await self.src.read(r.chunk_bytes)
            if not data:
                break
            now = loop.time()
            due = max(now + r._draw_delay_s(), self.last_due)
            self.last_due = due
            self.queue.append((now, due, data))
            self.queued += len(data)
            if self.queued >= r.max_buffer_bytes:
                self.space.clear()
            self.avail.set()
        self.eof = True
        self.avail.set()

    async def pump_out(self) -> None:
        loop = asyncio.get_running_loop()
        r = self.relay
        rate = r.bandwidth_bps
        tokens = float(r.burst_bytes)
        t_fill = loop.time()
        while True:
            while not self.queue:
                if self.eof:
                    if self.dst.can_write_eof():
                        self.dst.write_eof()
                    return
                self.avail.clear()
                await self.avail.wait()
            read_at, due, data = self.queue[0]
            wait = due - loop.time()
            if wait > 0:
                await asyncio.sleep(wait)
            if rate:
                now = loop.time()
                tokens = min(float(r.burst_bytes), tokens + (now - t_fill) * rate)
                t_fill = now
                tokens -= len(data)
                if tokens < 0:
                    await asyncio.sleep(-tokens / rate)
            self.queue.popleft()
            self.queued -= len(data)
            with r._lock:  # counted before the write, so a reader that has the bytes sees them counted
                self.d.bytes += len(data)
                self.d.chunks += 1
                self.d.delays_s.append(loop.time() - read_at)
            self.dst.write(data)
            try:
                # asyncio.timeout, not wait_for: 3.11's wait_for can lose a cancel landing as the drain ends
                async with asyncio.timeout(r.stall_timeout_s):
                    await self.dst.drain()
            except TimeoutError:
                r._count("slow_closed")
                raise ConnectionAbortedError("the reader did not drain in time") from None
            if self.queued < r.max_buffer_bytes:
                self.space.set()

    def drop_queued(self) -> None:
        with self.relay._lock:
            self.d.dropped += len(self.queue)
            self.d.dropped_bytes += self.queued
        self.queue.clear()
        self.queued = 0


class _Conn:
    def __init__(self, client: asyncio.StreamWriter, upstream: asyncio.StreamWriter) -> None:
        self.client, self.upstream = client, upstream
        self.pipes: list[_Pipe] = []
        self.tasks: list[asyncio.Task[None]] = []

    def abort(self) -> None:
        for w in (self.client, self.upstream):
            w.transport.abort()
        for t in self.tasks:
            t.cancel()


class _UdpPeer:
    """One client address: its upstream socket and the two directions' delay lines."""

    def __init__(self, addr: tuple[str, int], sock: socket.socket) -> None:
        self.addr, self.sock = addr, sock
        self.lines: dict[str, deque[tuple[float, float, bytes]]] = {"up": deque(), "down": deque()}
        self.last_due = {"up": 0.0, "down": 0.0}
        self.free_at = {"up": 0.0, "down": 0.0}  # when the capped link is free again
        self.used = 0.0


class Relay:
    """The relay; use as ``with Relay(target=("127.0.0.1", 7447), delay_ms=10) as r: r.listen_port``."""

    def __init__(
        self,
        target: tuple[str, int],
        *,
        listen_host: str = "127.0.0.1",
        listen_port: int = 0,
        udp: bool = False,
        delay_ms: float = 0.0,
        jitter_ms: float = 0.0,
        loss: float = 0.0,
        bandwidth_bps: float | None = None,
        burst_bytes: int = 16_384,
        seed: int = 0,
        chunk_bytes: int = 16_384,
        max_buffer_bytes: int = 4 << 20,
        stall_timeout_s: float = 5.0,
        connect_timeout_s: float = 5.0,
        max_pending: int = 10_000,
        max_queue_s: float = 1.0,
        max_peers: int = 256,
    ) -> None:
        if delay_ms < 0 or jitter_ms < 0:
            raise ValueError("delay and jitter must not be negative")
        if not 0.0 <= loss <= 1.0:
            raise ValueError("loss is a probability in [0, 1]")
        if loss and not udp:
            raise ValueError("loss needs UDP (TCP would retransmit the lost bytes)")
        if bandwidth_bps is not None and bandwidth_bps <= 0:
            raise ValueError("the bandwidth cap must be positive")
        self.target = target
        self.listen_host, self.listen_port = listen_host, listen_port
        self.udp = udp
        self.delay_s, self.jitter_s, self.loss = delay_ms / 1e3, jitter_ms / 1e3, loss
        self.bandwidth_bps = bandwidth_bps
        self.burst_bytes = max(burst_bytes, 1)
        self.chunk_bytes = min(chunk_bytes, self.burst_bytes) if bandwidth_bps else chunk_bytes
        self.max_buffer_bytes = max_buffer_bytes
        self.stall_timeout_s, self.connect_timeout_s = stall_timeout_s, connect_timeout_s
        self.max_pending, self.max_queue_s, self.max_peers = max_pending, max_queue_s, max_peers
        self._jitter_rng = random.Random(f"jitter:{seed}")
        self._loss_rng = {"up": random.Random(f"loss:up:{seed}"), "down": random.Random(f"loss:down:{seed}")}
        self._lock = threading.Lock()
        self._dirs = {"up": DirStats(), "down": DirStats()}
        self._counts = {
            "connections": 0,
            "refused": 0,
            "partition_closed": 0,
            "slow_closed": 0,
            "connect_failed": 0,
            "peers_evicted": 0,
        }
        self._partitioned = False
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._server: asyncio.AbstractServer | None = None
        self._conns: set[_Conn] = set()
        self._front: socket.socket | None = None
        self._peers: OrderedDict[tuple[str, int], _UdpPeer] = OrderedDict()
        self._pending = {"up": 0, "down": 0}

    # -- life cycle ---------------------------------------------------------------------------------------

    def start(self) -> Relay:
        if self._thread is not None:
            raise RuntimeError("the relay is already started")
        self._thread = threading.Thread(target=self._run, name=f"relay-{self.listen_port}", daemon=True)
        self._thread.start()
        self._ready.wait(10.0)
        if self._error is not None:
            self._thread.join(5.0)
            raise self._error
        if not self._ready.is_set():
            raise RuntimeError("the relay did not start")
        return self

    def close(self) -> None:
        loop, stop, thread = self._loop, self._stop, self._thread
        if thread is None:
            return
        if loop is not None and stop is not None and not loop.is_closed():
            try:
                loop.call_soon_threadsafe(stop.set)
            except RuntimeError:
                pass  # the loop ended already
        thread.join(10.0)
        self._thread = None

    def __enter__(self) -> Relay:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def set_loss(self, loss: float) -> None:
        """Change the UDP loss probability from now on (e.g. once the sessions are open and declared: Zenoh
        1.10 never repeats a lost declaration, README "Zenoh over UDP")."""
        if not 0.0 <= loss <= 1.0:
            raise ValueError("loss is a probability in [0, 1]")
        if loss and not self.udp:
            raise ValueError("loss needs UDP (TCP would retransmit the lost bytes)")
        self.loss = loss  # one float, read by the relay's loop per datagram

    def partition(self) -> None:
        """Stop forwarding: drop every connection, refuse new ones, discard datagrams."""
        self._call(self._partition())

    def heal(self) -> None:
        """Forward again (listen again on the same port)."""
        self._call(self._heal())

    @property
    def partitioned(self) -> bool:
        return self._partitioned

    def stats(self) -> dict[str, Any]:
        with self._lock:
            out: dict[str, Any] = {
                "mode": "udp" if self.udp else "tcp",
                "listen": f"{self.listen_host}:{self.listen_port}",
                "target": f"{self.target[0]}:{self.target[1]}",
                "delay_ms": 1e3 * self.delay_s,
                "jitter_ms": 1e3 * self.jitter_s,
                "loss": self.loss,
                "bandwidth_bps": self.bandwidth_bps,
                "partitioned": self._partitioned,
                **self._counts,
            }
            for name, d in self._dirs.items():
                out[name] = d.snapshot()
        return out

    # -- internals ----------------------------------------------------------------------------------------

    def _call(self, coro: Any) -> None:
        loop = self._loop
        if loop is None or not self.alive:
            coro.close()
            raise RuntimeError("the relay is not running")
        asyncio.run_coroutine_threadsafe(coro, loop).result(10.0)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._counts[name] += n

    def _draw_delay_s(self) -> float:
        return self.delay_s + (self._jitter_rng.random() * self.jitter_s if self.jitter_s else 0.0)

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # noqa: BLE001 - handed to start()
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        if self.udp:
            self._open_front()
        else:
            await self._listen()
        self._ready.set()
        try:
            await self._stop.wait()
        finally:
            await self._shutdown()

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(
            self._on_client, self.listen_host, self.listen_port, reuse_address=True
        )
        self.listen_port = self._server.sockets[0].getsockname()[1]

    async def _shutdown(self) -> None:
        if self._server is not None:
            self._server.close()
            self._server = None
        await self._drop_all()
        if self._front is not None:
            assert self._loop is not None
            self._loop.remove_reader(self._front.fileno())
            self._front.close()
            self._front = None
        for peer in list(self._peers.values()):
            self._close_peer(peer)

    async def _drop_all(self) -> None:
        conns = list(self._conns)
        for c in conns:
            for p in c.pipes:
                p.drop_queued()
            c.abort()
        for c in conns:
            await asyncio.gather(*c.tasks, return_exceptions=True)
        self._conns.clear()

    async def _partition(self) -> None:
        if self._partitioned:
            return
        self._partitioned = True
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        self._count("partition_closed", len(self._conns))
        await self._drop_all()
        for peer in self._peers.values():
            for name, line in peer.lines.items():
                self._drop(name, line)
                line.clear()

    async def _heal(self) -> None:
        if not self._partitioned:
            return
        self._partitioned = False
        if not self.udp:
            await self._listen()

    # TCP

    async def _on_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._partitioned:
            self._count("refused")
            writer.transport.abort()
            return
        try:
            async with asyncio.timeout(self.connect_timeout_s):
                up_r, up_w = await asyncio.open_connection(self.target[0], self.target[1])
        except (OSError, TimeoutError):
            self._count("connect_failed")
            writer.transport.abort()
            return
        self._count("connections")
        conn = _Conn(writer, up_w)
        conn.pipes = [
            _Pipe(self, reader, up_w, self._dirs["up"]),
            _Pipe(self, up_r, writer, self._dirs["down"]),
        ]
        for p in conn.pipes:
            conn.tasks += [asyncio.create_task(p.pump_in()), asyncio.create_task(p.pump_out())]
        self._conns.add(conn)
        try:
            pending: set[asyncio.Task[None]] = set(conn.tasks)
            while pending:
                done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
                if any(not t.cancelled() and t.exception() is not None for t in done):
                    break  # a reset or a stalled reader on either side ends the whole connection
        finally:
            for p in conn.pipes:
                p.drop_queued()
            conn.abort()
            await asyncio.gather(*conn.tasks, return_exceptions=True)
            self._conns.discard(conn)

    # UDP

    def _open_front(self) -> None:
        assert self._loop is not None
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind((self.listen_host, self.listen_port))
        s.setblocking(False)
        self.listen_port = s.getsockname()[1]
        self._front = s
        self._loop.add_reader(s.fileno(), self._on_front)

    def _on_front(self) -> None:
        assert self._front is not None
        for _ in range(256):
            try:
                data, addr = self._front.recvfrom(65_536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            peer = self._peers.get(addr) or self._new_peer(addr)
            if peer is not None:
                self._udp_in(peer, "up", data)

    def _new_peer(self, addr: tuple[str, int]) -> _UdpPeer | None:
        assert self._loop is not None
        while len(self._peers) >= self.max_peers:
            _, old = self._peers.popitem(last=False)
            self._close_peer(old)
            self._count("peers_evicted")
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            s.connect(self.target)
            s.setblocking(False)
        except OSError:
            s.close()
            self._count("connect_failed")
            return None
        peer = _UdpPeer(addr, s)
        self._peers[addr] = peer
        self._loop.add_reader(s.fileno(), self._on_back, peer)
        return peer

    def _close_peer(self, peer: _UdpPeer) -> None:
        assert self._loop is not None
        for name, line in peer.lines.items():
            self._drop(name, line)
            line.clear()
        self._loop.remove_reader(peer.sock.fileno())
        peer.sock.close()

    def _on_back(self, peer: _UdpPeer) -> None:
        for _ in range(256):
            try:
                data = peer.sock.recv(65_536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ECONNREFUSED from an earlier send: nothing to forward
            self._udp_in(peer, "down", data)

    def _drop(self, name: str, line: deque[tuple[float, float, bytes]]) -> None:
        with self._lock:
            d = self._dirs[name]
            d.dropped += len(line)
            d.dropped_bytes += sum(len(x[2]) for x in line)
        self._pending[name] -= len(line)

    def _udp_in(self, peer: _UdpPeer, name: str, data: bytes) -> None:
        assert self._loop is not None
        d = self._dirs[name]
        lost = self.loss > 0 and self._loss_rng[name].random() < self.loss  # drawn for every datagram
        now = self._loop.time()
        peer.used = now
        if name == "up":
            self._peers.move_to_end(peer.addr)
        if lost or self._partitioned or self._pending[name] >= self.max_pending:
            with self._lock:
                d.dropped += 1
                d.dropped_bytes += len(data)
                if lost:
                    d.lost += 1
                elif not self._partitioned:
                    d.overflow += 1
            return
        due = max(now + self._draw_delay_s(), peer.last_due[name])
        if self.bandwidth_bps:
            start = max(due, peer.free_at[name])
            if start - now > self.max_queue_s:
                with self._lock:
                    d.dropped += 1
                    d.dropped_bytes += len(data)
                    d.overflow += 1
                return
            peer.free_at[name] = start + len(data) / self.bandwidth_bps
            due = start
        peer.last_due[name] = due
        peer.lines[name].append((now, due, data))
        self._pending[name] += 1
        self._loop.call_at(due, self._flush, peer, name)

    def _flush(self, peer: _UdpPeer, name: str) -> None:
        assert self._loop is not None
        line = peer.lines[name]
        now = self._loop.time()
        d = self._dirs[name]
        while line and line[0][1] <= now + 1e-4:
            read_at, _due, data = line.popleft()
            self._pending[name] -= 1
            with self._lock:  # counted before the send (and taken back if it fails)
                d.bytes += len(data)
                d.chunks += 1
                d.delays_s.append(self._loop.time() - read_at)
            try:
                if name == "up":
                    peer.sock.send(data)
                else:
                    assert self._front is not None
                    self._front.sendto(data, peer.addr)
            except OSError:
                with self._lock:
                    d.bytes -= len(data)
                    d.chunks -= 1
                    d.delays_s.pop()
                    d.dropped += 1
                    d.dropped_bytes += len(data)
                    d.overflow += 1


def _host_port(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"expected host:port, got {text!r}")
    return host, int(port)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m services.experiments.relay",
        description="Forward one local port to host:port with delay, jitter, loss (UDP) and a bandwidth cap.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    ap.add_argument("--listen-host", default="127.0.0.1", help="address to listen on")
    ap.add_argument("--listen-port", type=int, required=True, help="port to listen on")
    ap.add_argument("--target", type=_host_port, required=True, help="host:port to forward to")
    ap.add_argument("--udp", action="store_true", help="relay UDP datagrams instead of TCP connections")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="added one-way delay per direction")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="extra uniform delay in [0, jitter)")
    ap.add_argument("--loss", type=float, default=0.0, help="drop probability per datagram (UDP only)")
    ap.add_argument("--bandwidth-bps", type=float, default=None, help="cap in bytes/s per direction")
    ap.add_argument("--burst-bytes", type=int, default=16_384, help="token bucket size of the cap")
    ap.add_argument("--seed", type=int, default=0, help="seed of the loss and jitter draws")
    ap.add_argument(
        "--stats-every-s", type=float, default=0.0, help="print the counters this often (0: at exit)"
    )
    a = ap.parse_args(argv)
    try:
        relay = Relay(
            a.target,
            listen_host=a.listen_host,
            listen_port=a.listen_port,
            udp=a.udp,
            delay_ms=a.delay_ms,
            jitter_ms=a.jitter_ms,
            loss=a.loss,
            bandwidth_bps=a.bandwidth_bps,
            burst_bytes=a.burst_bytes,
            seed=a.seed,
        )
    except ValueError as exc:
        ap.error(str(exc))
    done = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: done.set())
    with relay:
        _say(f"relaying {relay.stats()['listen']} -> {relay.stats()['target']}")
        while not done.wait(a.stats_every_s or 3600.0):
            if a.stats_every_s:
                _say(json.dumps(relay.stats()))
    _say(json.dumps(relay.stats()))
    return 0


def _say(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    raise SystemExit(main())
