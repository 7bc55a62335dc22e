"""The userspace impairment proxy (skyseal.lab): loss, delay, jitter, reorder,
duplication, blackouts, caps and life cycle, on loopback only.

Waits are on deadlines, never fixed sleeps. Statistical assertions use a
fixed seed, so they are exact repeats from run to run; their bounds are set
a few standard deviations wide so another seed would pass too. Timing
assertions are lower bounds only (the proxy must not release early), which
load on the machine cannot break.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import selectors
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator

import pytest

from skyseal.lab import (
    Impairment,
    ImpairmentValueError,
    LabError,
    ProxyStats,
    TcpImpairment,
    UdpImpairment,
    free_port,
    proxy_for,
)
from skyseal.transport import Publisher, Session, SessionConfig

DEADLINE = 10.0
HOST = "127.0.0.1"


def wait_until(pred: Callable[[], bool], timeout: float = DEADLINE) -> bool:
    """Poll ``pred`` until it holds or the deadline passes."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def proxy_threads() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("skyseal-impair-")]


# --------------------------------------------------------------------------- peers


class UdpEcho:
    """A UDP server that records every datagram and sends it back."""

    def __init__(self, *, echo: bool = True) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind((HOST, 0))
        self.port: int = self.sock.getsockname()[1]
        self.received: list[bytes] = []
        self.echo = echo
        self._stop_r, self._stop_w = socket.socketpair()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with selectors.DefaultSelector() as sel:
            sel.register(self.sock, selectors.EVENT_READ)
            sel.register(self._stop_r, selectors.EVENT_READ)
            while True:
                for key, _ in sel.select():
                    if key.fileobj is self._stop_r:
                        return
                    data, addr = self.sock.recvfrom(65535)
                    self.received.append(data)
                    if self.echo:
                        self.sock.sendto(data, addr)

    def close(self) -> None:
        self._stop_w.send(b"x")
        self._thread.join(DEADLINE)
        for s in (self.sock, self._stop_r, self._stop_w):
            s.close()


class UdpClient:
    """A UDP client that records what comes back from the address it sends to, with the
    time it came. A datagram from anywhere else (a late one of an earlier test, sent to
    the port this socket now has) is only counted in ``strays``."""

    def __init__(self, address: tuple[str, int]) -> None:
        self.address = address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind((HOST, 0))
        self.replies: list[tuple[float, bytes]] = []
        self.strays = 0
        self._stop_r, self._stop_w = socket.socketpair()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        with selectors.DefaultSelector() as sel:
            sel.register(self.sock, selectors.EVENT_READ)
            sel.register(self._stop_r, selectors.EVENT_READ)
            while True:
                for key, _ in sel.select():
                    if key.fileobj is self._stop_r:
                        return
                    data, source = self.sock.recvfrom(65535)
                    if source != self.address:
                        self.strays += 1
                        continue
                    self.replies.append((time.monotonic(), data))

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.address)

    def close(self) -> None:
        self._stop_w.send(b"x")
        self._thread.join(DEADLINE)
        for s in (self.sock, self._stop_r, self._stop_w):
            s.close()


@pytest.fixture
def echo() -> Iterator[UdpEcho]:
    server = UdpEcho()
    yield server
    server.close()


@contextlib.contextmanager
def udp_client(address: tuple[str, int]) -> Iterator[UdpClient]:
    client = UdpClient(address)
    try:
        yield client
    finally:
        client.close()


def numbered(i: int) -> bytes:
    return i.to_bytes(4, "big")


def number(data: bytes) -> int:
    return int.from_bytes(data[:4], "big")


def send_paced(proxy: UdpImpairment, client: UdpClient, count: int, *, burst: int = 50,
               payload: Callable[[int], bytes] = numbered) -> None:
    """Send ``count`` numbered datagrams in bursts, each burst once the proxy has
    read the one before (so no socket buffer on the way overflows)."""
    start = proxy.stats().upstream.packets_in

    def read(n: int) -> Callable[[], bool]:
        return lambda: proxy.stats().upstream.packets_in - start >= n

    for i in range(count):
        client.send(payload(i))
        if (i + 1) % burst == 0 or i + 1 == count:
            assert wait_until(read(i + 1))


def settled(proxy: UdpImpairment) -> bool:
    """Nothing waits in the proxy and every echo has been read back in."""
    s = proxy.stats()
    return s.held_packets == 0 and s.downstream.packets_in == s.upstream.forwarded


# --------------------------------------------------------------------------- values


def test_impairment_is_a_frozen_validated_value() -> None:
    imp = Impairment(loss=0.2, delay_ms=50, jitter_ms=20, blackouts=[(1, 0.5)], seed=3)
    assert imp.blackouts == ((1.0, 0.5),)
    assert isinstance(imp.delay_ms, float)
    with pytest.raises(dataclasses.FrozenInstanceError):
        imp.loss = 0.5  # type: ignore[misc]  # frozen on purpose: the assignment must fail
    assert Impairment.lossy_link(seed=9) == Impairment(
        loss=0.2, delay_ms=50, jitter_ms=20, reorder=0.05, duplicate=0.01, seed=9)
    assert hash(imp) == hash(dataclasses.replace(imp))


@pytest.mark.parametrize("kwargs", [
    {"loss": 1.5}, {"loss": -0.1}, {"loss": float("nan")}, {"loss": True}, {"loss": "0.2"},
    {"reorder": 2}, {"duplicate": -1}, {"delay_ms": -1}, {"jitter_ms": float("inf")},
    {"rto_ms": object()}, {"reorder_gap": 0}, {"reorder_gap": 1.5}, {"seed": 1.0},
    {"seed": None}, {"blackouts": [(1.0,)]}, {"blackouts": [(1.0, -2.0)]},
    {"blackouts": "0,1"}, {"blackouts": 5}, {"reorder_timeout_ms": -5},
])
def test_impairment_refuses_bad_fields(kwargs: dict[str, object]) -> None:
    with pytest.raises(ImpairmentValueError) as info:
        Impairment(**kwargs)  # type: ignore[arg-type]  # test-only: wrong types on purpose
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, LabError)


@pytest.mark.parametrize("target", [
    ("192.0.2.1", 9), ("0.0.0.0", 9), ("10.0.0.1", 9),  # noqa: S104 - refused ("::1", 9), ("localhost", 9),
    ("example.com", 9), 0, 70000, -1, "9", None, (HOST,), True,
])
@pytest.mark.parametrize("cls", [UdpImpairment, TcpImpairment])
def test_non_loopback_or_bad_targets_are_refused(cls: type[UdpImpairment | TcpImpairment],
                                                 target: object) -> None:
    before = proxy_threads()
    with pytest.raises(ImpairmentValueError, match="target"):
        cls(target)  # type: ignore[arg-type]  # test-only: wrong types on purpose
    assert proxy_threads() == before


@pytest.mark.parametrize("cls", [UdpImpairment, TcpImpairment])
def test_listen_address_and_caps_are_checked(cls: type[UdpImpairment | TcpImpairment]) -> None:
    with pytest.raises(ImpairmentValueError, match=r"listen host 0\.0\.0\.0"):
        cls(9, host="0.0.0.0")  # noqa: S104 - the address being refused
    with pytest.raises(ImpairmentValueError, match="max_held_packets"):
        cls(9, max_held_packets=0)
    with pytest.raises(ImpairmentValueError, match="impairment must be an Impairment"):
        cls(9, {"loss": 0.1})  # type: ignore[arg-type]  # test-only: wrong types on purpose
    port = free_port(udp=cls is UdpImpairment)
    with pytest.raises(ImpairmentValueError, match="is the proxy itself"):
        cls(port, port=port)
    assert proxy_threads() == []


def test_loopback_aliases_are_accepted_and_endpoints_named() -> None:
    with UdpImpairment(("127.0.0.2", 9)) as u, TcpImpairment(9, protocol="tls") as t, \
            proxy_for("quic", 9) as q:
        assert u.target == ("127.0.0.2", 9)
        assert u.endpoint() == f"udp/127.0.0.1:{u.port}"
        assert t.endpoint() == f"tls/127.0.0.1:{t.port}"
        assert isinstance(q, UdpImpairment)
        assert q.endpoint() == f"quic/127.0.0.1:{q.port}"
        assert q.port != 0
    with pytest.raises(ImpairmentValueError, match="ws"):
        proxy_for("ws", 9)
    with pytest.raises(ImpairmentValueError, match="not 'tcp'"):
        UdpImpairment(9, protocol="tcp")


# --------------------------------------------------------------------------- UDP


def lossy_run(seed: int) -> tuple[set[int], set[int], ProxyStats]:
    """2000 datagrams through loss=0.2 to an echo server and back."""
    server = UdpEcho()
    try:
        with UdpImpairment(server.port, Impairment(loss=0.2, seed=seed)) as proxy, \
                udp_client(proxy.address) as client:
            send_paced(proxy, client, 2000)
            assert wait_until(lambda: settled(proxy))
            assert wait_until(lambda: len(client.replies) == proxy.stats().downstream.forwarded)
            stats = proxy.stats()
            arrived = [number(d) for d in server.received]
            back = [number(d) for _, d in client.replies]
    finally:
        server.close()
    assert arrived == sorted(arrived), "no reorder configured, none seen"
    assert len(set(arrived)) == len(arrived), "no duplicate configured, none seen"
    assert set(back) <= set(arrived)
    lost_up = set(range(2000)) - set(arrived)
    lost_down = set(arrived) - set(back)
    return lost_up, lost_down, stats


def test_udp_loss_is_within_bounds_and_the_same_for_the_same_seed() -> None:
    lost_up, lost_down, stats = lossy_run(seed=11)
    assert 0.15 <= len(lost_up) / 2000 <= 0.25
    echoed = 2000 - len(lost_up)
    assert 0.15 <= len(lost_down) / echoed <= 0.25
    up, down = stats.upstream, stats.downstream
    assert (up.packets_in, up.dropped_loss, up.forwarded) == (2000, len(lost_up), echoed)
    assert (down.packets_in, down.dropped_loss) == (echoed, len(lost_down))
    assert up.dropped == up.dropped_loss
    assert (stats.flows, stats.flows_total) == (1, 1)

    again = lossy_run(seed=11)
    assert again[:2] == (lost_up, lost_down), "the same seed drops the same datagrams"
    other = lossy_run(seed=12)
    assert other[0] != lost_up


def test_udp_delay_and_jitter_show_in_round_trips(echo: UdpEcho) -> None:
    imp = Impairment(delay_ms=50, jitter_ms=20, seed=1)
    with UdpImpairment(echo.port, imp) as proxy, udp_client(proxy.address) as client:
        sent: dict[int, float] = {}
        for i in range(40):
            sent[i] = time.monotonic()
            client.send(numbered(i))
            time.sleep(0.005)  # pacing, not waiting: 5 ms apart
        assert wait_until(lambda: len(client.replies) == 40)
    rtts = [(t - sent[number(d)]) * 1000 for t, d in client.replies]
    # two one-way delays of 50 ± 20 ms each: never below 2 x 30 ms
    assert min(rtts) >= 60.0
    assert statistics.median(rtts) >= 80.0
    assert max(rtts) - min(rtts) > 5.0, "jitter spreads the round trips"
    assert [number(d) for _, d in client.replies] == list(range(40)), "jitter keeps order"


def out_of_order(values: list[int]) -> int:
    """How many values arrived after a larger one."""
    top, late = -1, 0
    for v in values:
        if v < top:
            late += 1
        top = max(top, v)
    return late


@pytest.mark.parametrize("gap", [1, 3])
def test_udp_reorder_holds_datagrams_behind_later_ones(echo: UdpEcho, gap: int) -> None:
    imp = Impairment(reorder=0.1, reorder_gap=gap, delay_ms=5, jitter_ms=5, seed=4)
    with UdpImpairment(echo.port, imp) as proxy, udp_client(proxy.address) as client:
        send_paced(proxy, client, 500)
        assert wait_until(lambda: settled(proxy))
        stats = proxy.stats()
    arrived = [number(d) for d in echo.received]
    assert sorted(arrived) == list(range(500)), "reordered, not lost"
    late = out_of_order(arrived)
    assert 25 <= stats.upstream.reordered <= 75
    assert 0 < late <= stats.upstream.reordered
    # a held-back datagram leaves once at least `gap` that came after it have left
    # (away from the end of the stream, where its timeout lets it go first)
    top = -1
    for v in arrived:
        if v < top and v < 480:
            assert top >= v + gap
        top = max(top, v)


def test_udp_without_reorder_keeps_order_despite_jitter(echo: UdpEcho) -> None:
    imp = Impairment(delay_ms=20, jitter_ms=20, loss=0.1, seed=4)
    with UdpImpairment(echo.port, imp) as proxy, udp_client(proxy.address) as client:
        send_paced(proxy, client, 500)
        assert wait_until(lambda: settled(proxy))
        assert proxy.stats().upstream.reordered == 0
    arrived = [number(d) for d in echo.received]
    assert out_of_order(arrived) == 0
    assert len(arrived) < 500


def test_udp_duplicates(echo: UdpEcho) -> None:
    with UdpImpairment(echo.port, Impairment(duplicate=0.1, seed=2)) as proxy, \
            udp_client(proxy.address) as client:
        send_paced(proxy, client, 500)
        assert wait_until(lambda: settled(proxy))
        up = proxy.stats().upstream
    arrived = [number(d) for d in echo.received]
    dups = len(arrived) - len(set(arrived))
    assert set(arrived) == set(range(500))
    assert 20 <= dups <= 80
    assert dups == up.duplicated
    assert up.forwarded == 500 + dups
    # a copy follows its original
    assert all(arrived[i - 1] == v for i, v in enumerate(arrived) if v in arrived[:i])


def test_udp_blackout_drops_everything_then_traffic_resumes(echo: UdpEcho) -> None:
    with UdpImpairment(echo.port) as proxy, udp_client(proxy.address) as client:
        send_paced(proxy, client, 20)
        assert wait_until(lambda: len(client.replies) == 20)
        proxy.blackout(0.5)
        end = time.monotonic() + 0.5
        send_paced(proxy, client, 20, payload=lambda i: numbered(100 + i))
        during = proxy.stats()
        assert wait_until(lambda: time.monotonic() >= end)
        send_paced(proxy, client, 20, payload=lambda i: numbered(200 + i))
        assert wait_until(lambda: len(client.replies) == 40)
        after = proxy.stats()
    assert time.monotonic() >= end
    assert during.upstream.dropped_blackout == 20
    assert after.upstream.dropped_blackout == 20
    arrived = [number(d) for d in echo.received]
    assert arrived == list(range(20)) + list(range(200, 220))


def test_udp_scheduled_blackout_is_relative_to_the_start(echo: UdpEcho) -> None:
    with UdpImpairment(echo.port, Impairment(blackouts=[(0.0, 0.4)])) as proxy, \
            udp_client(proxy.address) as client:
        end = time.monotonic() + 0.4  # the proxy started before this line
        client.send(numbered(1))
        assert wait_until(lambda: proxy.stats().upstream.dropped_blackout == 1)
        assert wait_until(lambda: time.monotonic() >= end)
        client.send(numbered(2))
        assert wait_until(lambda: len(client.replies) == 1)
    assert [number(d) for d in echo.received] == [2]


def test_udp_hold_cap_drops_and_counts(echo: UdpEcho) -> None:
    with UdpImpairment(echo.port, Impairment(delay_ms=5_000), max_held_packets=10) as proxy, \
            udp_client(proxy.address) as client:
        send_paced(proxy, client, 50)
        s = proxy.stats()
        assert (s.held_packets, s.upstream.dropped_overflow) == (10, 40)
        assert s.held_bytes == 40
    with UdpImpairment(echo.port, Impairment(delay_ms=5_000), max_held_bytes=100) as proxy, \
            udp_client(proxy.address) as client:
        send_paced(proxy, client, 10, payload=lambda i: numbered(i) * 10)
        s = proxy.stats()
        assert (s.held_packets, s.held_bytes, s.upstream.dropped_overflow) == (2, 80, 8)
    assert echo.received == []


def test_udp_clients_are_kept_apart_like_a_nat(echo: UdpEcho) -> None:
    with UdpImpairment(echo.port, max_flows=2) as proxy, udp_client(proxy.address) as a, \
            udp_client(proxy.address) as b, udp_client(proxy.address) as c:
        a.send(b"a1")
        b.send(b"b1")
        assert wait_until(lambda: len(a.replies) == 1 and len(b.replies) == 1)
        c.send(b"c1")  # a third client: the least recently active (a) is forgotten
        assert wait_until(lambda: len(c.replies) == 1)
        a.send(b"a2")
        assert wait_until(lambda: len(a.replies) == 2)
        s = proxy.stats()
    assert [d for _, d in a.replies] == [b"a1", b"a2"]
    assert [d for _, d in b.replies] == [b"b1"]
    assert [d for _, d in c.replies] == [b"c1"]
    assert (s.flows, s.flows_total, s.flows_refused) == (2, 4, 2)


def test_set_impairment_applies_from_now(echo: UdpEcho) -> None:
    with UdpImpairment(echo.port) as proxy, udp_client(proxy.address) as client:
        send_paced(proxy, client, 100)
        assert wait_until(lambda: settled(proxy))
        proxy.set_impairment(Impairment(loss=1.0))
        send_paced(proxy, client, 100)
        assert proxy.impairment.loss == 1.0
        assert proxy.stats().upstream.dropped_loss == 100
    assert len(echo.received) == 100


# --------------------------------------------------------------------------- TCP


class TcpEcho:
    """A TCP server that echoes each connection until EOF, then closes it."""

    def __init__(self) -> None:
        self.sock = socket.create_server((HOST, 0))
        self.port: int = self.sock.getsockname()[1]
        self._threads: list[threading.Thread] = []
        self._accept = threading.Thread(target=self._run, daemon=True)
        self._accept.start()

    def _run(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            t = threading.Thread(target=self._echo, args=(conn,), daemon=True)
            self._threads.append(t)
            t.start()

    @staticmethod
    def _echo(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def close(self) -> None:
        self.sock.shutdown(socket.SHUT_RDWR)
        self.sock.close()
        self._accept.join(DEADLINE)
        for t in self._threads:
            t.join(DEADLINE)


@pytest.fixture
def tcp_echo() -> Iterator[TcpEcho]:
    server = TcpEcho()
    yield server
    server.close()


def tcp_round_trip(proxy: TcpImpairment, data: bytes, *,
                   during: Callable[[], None] = lambda: None) -> bytes:
    """Send ``data`` through the proxy to the echo server, half-close, read to EOF."""
    with socket.create_connection(proxy.address, timeout=DEADLINE) as conn:
        def send() -> None:
            view = memoryview(data)
            for i in range(0, len(view), 4096):
                conn.sendall(view[i:i + 4096])
            conn.shutdown(socket.SHUT_WR)

        sender = threading.Thread(target=send, daemon=True)
        sender.start()
        during()
        got = bytearray()
        while chunk := conn.recv(65536):
            got += chunk
        sender.join(DEADLINE)
    return bytes(got)


def test_tcp_bytes_arrive_complete_and_in_order_through_delay_loss_and_blackout(
        tcp_echo: TcpEcho) -> None:
    data = os.urandom(400_000)
    imp = Impairment(delay_ms=10, jitter_ms=10, loss=0.2, rto_ms=50, seed=6)
    with TcpImpairment(tcp_echo.port, imp) as proxy:
        t0 = time.monotonic()
        got = tcp_round_trip(proxy, data, during=lambda: proxy.blackout(0.3))
        elapsed = time.monotonic() - t0
        assert wait_until(lambda: proxy.stats().flows == 0), "closed after both EOFs"
        s = proxy.stats()
    assert got == data
    assert elapsed >= 0.3, "the blackout stalled the stream"
    up, down = s.upstream, s.downstream
    assert up.bytes_in == up.bytes_forwarded == down.bytes_in == down.bytes_forwarded == len(data)
    assert up.retransmitted > 0
    assert down.retransmitted > 0
    assert up.stalled > 0
    assert up.dropped == down.dropped == 0
    assert s.held_bytes == s.held_packets == 0


def tcp_rtts(proxy: TcpImpairment, count: int) -> list[float]:
    with socket.create_connection(proxy.address, timeout=DEADLINE) as conn:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        rtts = []
        for i in range(count):
            t = time.monotonic()
            conn.sendall(numbered(i))
            assert conn.recv(16) == numbered(i)
            rtts.append(time.monotonic() - t)
    return rtts


def test_tcp_delay_and_retransmission_latency_apply_per_direction(tcp_echo: TcpEcho) -> None:
    with TcpImpairment(tcp_echo.port, Impairment(delay_ms=40, seed=1)) as proxy:
        assert min(tcp_rtts(proxy, 5)) >= 0.080
        assert proxy.stats().upstream.retransmitted == 0
    # every chunk "lost": each direction adds one RTO
    with TcpImpairment(tcp_echo.port, Impairment(loss=1.0, rto_ms=100, seed=1)) as proxy:
        assert min(tcp_rtts(proxy, 3)) >= 0.200
        s = proxy.stats()
    assert s.upstream.retransmitted == s.downstream.retransmitted == 3


def test_tcp_ignores_duplicate_and_reorder_and_says_so(tcp_echo: TcpEcho) -> None:
    data = os.urandom(100_000)
    imp = Impairment(duplicate=0.5, reorder=0.5, seed=1)
    with TcpImpairment(tcp_echo.port, imp) as proxy:
        assert proxy.ignored == ("duplicate", "reorder")
        assert tcp_round_trip(proxy, data) == data
        s = proxy.stats()
    assert s.upstream.duplicated == s.upstream.reordered == 0
    with TcpImpairment(tcp_echo.port, Impairment(loss=0.1)) as proxy:
        assert proxy.ignored == ()


def test_tcp_hold_cap_pauses_reading_instead_of_dropping() -> None:
    """A target that does not read: the proxy holds up to its cap, then TCP's flow
    control stops the sender; nothing is lost once the target reads."""
    server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    server.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    server.bind((HOST, 0))
    server.listen(1)
    server.settimeout(DEADLINE)
    try:
        with TcpImpairment(server.getsockname()[1], max_held_bytes=64_000) as proxy, \
                socket.create_connection(proxy.address, timeout=DEADLINE) as conn:
            peer, _ = server.accept()
            conn.setblocking(False)
            sent = bytearray()
            block = os.urandom(8192)

            def fill() -> bool:
                with contextlib.suppress(BlockingIOError):
                    while True:
                        sent.extend(block[:conn.send(block)])
                return proxy.stats().upstream.paused > 0

            assert wait_until(fill)
            s = proxy.stats()
            assert s.held_bytes <= 64_000 + 1448
            conn.setblocking(True)
            conn.shutdown(socket.SHUT_WR)
            got = bytearray()
            peer.settimeout(DEADLINE)
            with peer:
                while chunk := peer.recv(65536):
                    got += chunk
            assert got == sent
            assert proxy.stats().upstream.dropped == 0
    finally:
        server.close()


def test_tcp_target_not_listening_closes_the_client() -> None:
    port = free_port()
    with TcpImpairment(port) as proxy, \
            socket.create_connection(proxy.address, timeout=DEADLINE) as conn:
        with contextlib.suppress(ConnectionResetError):
            assert conn.recv(16) == b""
        assert wait_until(lambda: proxy.stats().flows_refused == 1)
        assert proxy.stats().flows == 0


# --------------------------------------------------------------------------- life cycle


def test_close_stops_every_thread_and_frees_the_ports(echo: UdpEcho,
                                                      tcp_echo: TcpEcho) -> None:
    udp = UdpImpairment(echo.port, Impairment(delay_ms=1_000))
    tcp = TcpImpairment(tcp_echo.port, Impairment(delay_ms=1_000))
    assert len(proxy_threads()) == 3
    with udp_client(udp.address) as client:
        client.send(b"held")  # still waiting when the proxy closes
        assert wait_until(lambda: udp.stats().held_packets == 1)
        conn = socket.create_connection(tcp.address, timeout=DEADLINE)
        conn.sendall(b"held too")
        assert wait_until(lambda: tcp.stats().held_packets == 1)
        with udp, tcp:
            pass
        udp.close()  # idempotent
    assert udp.closed
    assert tcp.closed
    assert proxy_threads() == []
    # the proxy closed its side of the open connection
    with conn, contextlib.suppress(ConnectionResetError):
        assert conn.recv(16) == b""
    for kind, port in ((socket.SOCK_DGRAM, udp.port), (socket.SOCK_STREAM, tcp.port)):
        with socket.socket(socket.AF_INET, kind) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((HOST, port))
    assert echo.received == []


def test_close_runs_on_exceptions_too(echo: UdpEcho) -> None:
    with pytest.raises(KeyError), UdpImpairment(echo.port):
        raise KeyError("boom")
    assert proxy_threads() == []


# --------------------------------------------------------------------------- Zenoh


@contextlib.contextmanager
def zenoh_pair(proto: str, impairment: Impairment, *, clean_first: bool
               ) -> Iterator[tuple[Session, Session, UdpImpairment | TcpImpairment]]:
    """A listening peer, a proxy in front of it, and a peer connected through it."""
    port = free_port(udp=proto == "udp")
    with contextlib.ExitStack() as stack:
        listener = stack.enter_context(
            Session(SessionConfig(mode="peer", listen=(f"{proto}/{HOST}:{port}",))))
        proxy = proxy_for(proto, port, None if clean_first else impairment)
        stack.enter_context(proxy)
        talker = stack.enter_context(
            Session(SessionConfig(mode="peer", connect=(proxy.endpoint(),))))
        yield listener, talker, proxy


class Inbox:
    def __init__(self) -> None:
        self.items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, _keyexpr: str, payload: bytes) -> None:
        with self._lock:
            self.items.append(payload)

    def take(self) -> list[bytes]:
        with self._lock:
            return list(self.items)


def put_until_seen(pub: Publisher, payload: bytes, inbox: Inbox) -> bool:
    """Put ``payload`` again and again until the subscriber has it (on a deadline)."""
    end = time.monotonic() + DEADLINE
    while time.monotonic() < end:
        pub.put(payload)
        if wait_until(lambda: payload in inbox.take(), 0.05):
            return True
    return False


def publish_through(listener: Session, talker: Session, proxy: UdpImpairment | TcpImpairment,
                    impairment: Impairment, count: int, *, block: bool) -> list[int]:
    """``count`` numbered samples from talker to listener under ``impairment``;
    returns the numbers the subscriber got."""
    inbox = Inbox()
    listener.subscribe("lab/impair/**", inbox)
    pub = talker.publisher("lab/impair/x", block=block)
    assert put_until_seen(pub, b"hello", inbox), "the link came up"
    proxy.set_impairment(impairment)
    for i in range(count):
        pub.put(numbered(i))
        time.sleep(0.002)  # pacing: each sample its own datagram
    # a marker on a clean link: on a FIFO link, everything before it is in or lost
    proxy.set_impairment(Impairment())
    assert put_until_seen(pub, b"end", inbox)
    return [number(p) for p in inbox.take() if len(p) == 4]


def test_zenoh_over_udp_through_loss_gets_about_one_minus_loss() -> None:
    imp = Impairment(loss=0.2, seed=8)
    with zenoh_pair("udp", imp, clean_first=True) as (listener, talker, proxy):
        got = publish_through(listener, talker, proxy, imp, 400, block=False)
        dropped = proxy.stats().upstream.dropped_loss
    assert got == sorted(set(got)), "no reorder or duplicates configured"
    assert 0.70 <= len(got) / 400 <= 0.90
    assert dropped > 0


def test_zenoh_over_tcp_through_loss_and_delay_gets_everything() -> None:
    imp = Impairment(loss=0.2, delay_ms=10, jitter_ms=5, seed=8)
    with zenoh_pair("tcp", imp, clean_first=False) as (listener, talker, proxy):
        got = publish_through(listener, talker, proxy, imp, 300, block=True)
        retransmitted = proxy.stats().upstream.retransmitted
    assert got == list(range(300))
    assert retransmitted > 0


# --------------------------------------------------------------------------- boundaries


def test_the_impairment_module_needs_only_the_standard_library() -> None:
    """``_impair`` runs anywhere Python does (benches, helper processes); the
    package never imports the CLI."""
    code = (
        "import sys\n"
        "before = set(sys.modules)\n"
        "import skyseal.lab._impair\n"
        "new = set(sys.modules) - before\n"
        "print(','.join(sorted(n for n in new if n.split('.')[0] not in\n"
        "    sys.stdlib_module_names and n.split('.')[0] != 'skyseal')))\n"
        "print(','.join(sorted(n for n in new if n.startswith('skyseal.')\n"
        "    and not n.startswith('skyseal.lab'))))\n"
        "import skyseal.lab\n"
        "print(any(n.startswith('skyseal.cli') for n in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=60)
    third_party, skyseal_modules, cli = out.stdout.splitlines()
    assert third_party == ""
    assert skyseal_modules == "skyseal.errors"
    assert cli == "False"
