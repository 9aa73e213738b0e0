"""The impairing relay (services/experiments/relay.py) on real sockets on 127.0.0.1."""

from __future__ import annotations

import socket
import socketserver
import threading
import time
from collections.abc import Iterator

import pytest

from services.experiments.relay import Relay, main


class _Echo(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        while data := self.request.recv(65_536):
            self.request.sendall(data)


class _Sink(socketserver.BaseRequestHandler):
    """Reads everything and answers the byte count once the client half-closes."""

    def handle(self) -> None:
        n = 0
        while data := self.request.recv(65_536):
            n += len(data)
        self.request.sendall(str(n).encode())


def _server(handler: type[socketserver.BaseRequestHandler]) -> Iterator[tuple[str, int]]:
    srv = socketserver.ThreadingTCPServer(("127.0.0.1", 0), handler)
    srv.daemon_threads = True
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    try:
        yield ("127.0.0.1", srv.server_address[1])
    finally:
        srv.shutdown()
        srv.server_close()
        t.join(5.0)


@pytest.fixture
def echo() -> Iterator[tuple[str, int]]:
    yield from _server(_Echo)


@pytest.fixture
def sink() -> Iterator[tuple[str, int]]:
    yield from _server(_Sink)


def _recv_exactly(s: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            break
        buf += chunk
    return bytes(buf)


def test_round_trip_is_delayed_both_ways_and_bytes_stay_in_order_under_jitter(echo: tuple[str, int]) -> None:
    with Relay(echo, delay_ms=20, jitter_ms=15, seed=1) as r:
        with socket.create_connection(("127.0.0.1", r.listen_port), timeout=5) as s:
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            t0 = time.monotonic()
            s.sendall(b"ping")
            assert _recv_exactly(s, 4) == b"ping"
            rtt = time.monotonic() - t0
            # Many small writes under jitter: each chunk has its own delay, the stream must not reorder.
            payload = b"".join(i.to_bytes(4, "big") for i in range(3000))
            for i in range(0, len(payload), 400):
                s.sendall(payload[i : i + 400])
                if i % 4000 == 0:
                    time.sleep(0.002)
            got = _recv_exactly(s, len(payload))
        st = r.stats()
    assert rtt >= 2 * 0.020, f"round trip {rtt * 1e3:.1f} ms"
    assert got == payload
    assert st["up"]["chunks"] > 1 and st["down"]["chunks"] > 1
    assert 20.0 <= st["up"]["delay_p50_ms"] < 20.0 + 15.0 + 20.0, st["up"]
    assert st["up"]["bytes"] == st["down"]["bytes"] == 4 + len(payload)


@pytest.mark.slow
def test_bandwidth_cap_holds_within_20_percent_for_1_mb(sink: tuple[str, int]) -> None:
    rate = 500_000.0  # bytes/s: 1 MB takes about 2 s
    data = bytes(range(256)) * 4096  # 1 MiB
    with Relay(sink, bandwidth_bps=rate) as r:
        with socket.create_connection(("127.0.0.1", r.listen_port), timeout=10) as s:
            t0 = time.monotonic()
            s.sendall(data)
            s.shutdown(socket.SHUT_WR)
            answer = s.recv(64)
            elapsed = time.monotonic() - t0
    assert int(answer) == len(data)
    measured = len(data) / elapsed
    assert abs(measured - rate) <= 0.2 * rate, f"{measured:.0f} B/s against a cap of {rate:.0f} B/s"


def test_partition_drops_connections_and_refuses_new_ones_then_heal_forwards_again(
    echo: tuple[str, int],
) -> None:
    with Relay(echo, delay_ms=5) as r:
        port = r.listen_port
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"a")
        assert _recv_exactly(s, 1) == b"a"
        r.partition()
        try:
            s.sendall(b"b")
            assert s.recv(1) == b"", "the connection was dropped"
        except OSError:
            pass  # reset: also dropped
        finally:
            s.close()
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", port), timeout=2).close()
        assert r.partitioned and r.stats()["partition_closed"] == 1
        r.heal()
        assert r.listen_port == port
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s2:
            s2.sendall(b"c")
            assert _recv_exactly(s2, 1) == b"c"


def test_a_reader_that_never_reads_gets_its_connection_closed_and_the_buffer_stays_bounded() -> None:
    lazy = socket.socket()
    lazy.bind(("127.0.0.1", 0))
    lazy.listen(1)
    with lazy, Relay(lazy.getsockname(), max_buffer_bytes=256 << 10, stall_timeout_s=0.3) as r:
        c = socket.create_connection(("127.0.0.1", r.listen_port), timeout=5)
        held, _ = lazy.accept()  # accepted, never read
        c.setblocking(False)
        sent = 0
        deadline = time.monotonic() + 3.0
        closed = False
        while time.monotonic() < deadline and not closed:
            try:
                sent += c.send(b"x" * 65_536)
            except BlockingIOError:
                time.sleep(0.01)
            except OSError:
                closed = True
            if r.stats()["slow_closed"]:
                break
        st = r.stats()
        c.close()
        held.close()
    assert st["slow_closed"] == 1, st
    # At most the buffer plus the one read that filled it waited in the relay.
    assert st["up"]["dropped_bytes"] <= (256 << 10) + 16_384, st["up"]
    assert sent < 64 << 20


def _udp_run(seed: int, n: int = 2000) -> tuple[set[int], dict[str, object]]:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(0.5)
    got: set[int] = set()
    with sink, Relay(sink.getsockname(), udp=True, loss=0.05, seed=seed, delay_ms=2) as r:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as c:
            for i in range(n):
                c.sendto(i.to_bytes(4, "big"), ("127.0.0.1", r.listen_port))
                if i % 50 == 49:
                    time.sleep(0.002)  # below any socket buffer: only the relay's draw drops
                    got |= _drain(sink)
            deadline = time.monotonic() + 2.0
            while len(got) < n - r.stats()["up"]["dropped"] and time.monotonic() < deadline:
                got |= _drain(sink, block=True)
        st = r.stats()
    return got, st


def _drain(sink: socket.socket, block: bool = False) -> set[int]:
    out: set[int] = set()
    sink.setblocking(block)
    if block:
        sink.settimeout(0.2)
    while True:
        try:
            out.add(int.from_bytes(sink.recv(16), "big"))
        except (BlockingIOError, TimeoutError):
            return out


@pytest.mark.slow
def test_udp_loss_is_about_the_probability_and_the_same_seed_drops_the_same_datagrams() -> None:
    n = 2000
    got1, st1 = _udp_run(seed=7, n=n)
    got2, _ = _udp_run(seed=7, n=n)
    got3, _ = _udp_run(seed=8, n=n)
    up = st1["up"]
    assert isinstance(up, dict)
    assert 0.03 * n <= n - len(got1) <= 0.07 * n, f"{n - len(got1)} dropped"
    assert up["lost"] == n - len(got1) and up["overflow"] == 0
    assert got1 == got2, "the same seed drops the same datagrams"
    assert got1 != got3


def test_udp_answers_come_back_through_the_clients_own_upstream_socket() -> None:
    server = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    server.bind(("127.0.0.1", 0))
    server.settimeout(2.0)
    with server, Relay(server.getsockname(), udp=True, delay_ms=5) as r:
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        with a, b:
            a.settimeout(2.0)
            b.settimeout(2.0)
            for cli, word in ((a, b"from-a"), (b, b"from-b")):
                cli.sendto(word, ("127.0.0.1", r.listen_port))
                data, peer = server.recvfrom(64)
                server.sendto(data.upper(), peer)
            assert a.recv(64) == b"FROM-A"
            assert b.recv(64) == b"FROM-B"
        st = r.stats()
    assert st["up"]["chunks"] == 2 and st["down"]["chunks"] == 2
    assert st["down"]["delay_p50_ms"] >= 5.0


def test_close_leaves_no_thread_running(echo: tuple[str, int]) -> None:
    before = set(threading.enumerate())
    r = Relay(echo, delay_ms=1)
    with r:
        with socket.create_connection(("127.0.0.1", r.listen_port), timeout=5) as s:
            s.sendall(b"x")
            assert _recv_exactly(s, 1) == b"x"
            assert r.alive
        # A connection still open at close is dropped too.
        s2 = socket.create_connection(("127.0.0.1", r.listen_port), timeout=5)
    s2.close()
    assert not r.alive
    left = [t for t in set(threading.enumerate()) - before if t.name.startswith("relay")]
    assert not left, left
    with pytest.raises(RuntimeError):
        r.partition()


def test_loss_on_tcp_and_bad_arguments_are_refused(echo: tuple[str, int]) -> None:
    with pytest.raises(ValueError):
        Relay(echo, loss=0.01)
    with pytest.raises(ValueError):
        Relay(echo, delay_ms=-1)
    with pytest.raises(SystemExit):
        main(["--listen-port", "1", "--target", "nohostport"])
    with Relay(echo) as tcp:
        with pytest.raises(ValueError, match="needs UDP"):
            tcp.set_loss(0.05)
        with pytest.raises(ValueError, match="probability"):
            tcp.set_loss(1.5)
        tcp.set_loss(0.0)
