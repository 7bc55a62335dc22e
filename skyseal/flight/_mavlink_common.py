"""MAVLink 2 plumbing shared by the vehicle face and the setpoint sink (docs/mavlink.md).

Everything that touches :mod:`pymavlink` lives in ``skyseal.flight``; this module
keeps its untyped objects inside a few small adapters:

- :class:`LinkSigning` checks the signature block of every received frame itself,
  following the MAVLink 2 signing rules more strictly than pymavlink does
  (signature before timestamp, constant-time compare, our own frames reflected
  back refused, far-future timestamps refused without touching any state,
  replay state per stream, each refusal counted separately) and keeps the
  link's outgoing signing timestamp on its own clock.
- :class:`Channel` encodes (signed when a key is set) and decodes datagrams: one
  datagram is parsed on its own, so a partial frame never joins the next one.
- :class:`UdpLink` is one UDP socket in ``udpin:`` or ``udpout:`` mode; in
  ``udpin`` mode it answers only peers that sent an accepted frame.
- Small pure helpers: PX4 custom-mode encoding, SET_POSITION_TARGET type masks,
  signing timestamps.

Why not pymavlink's own signing check: it records the stream timestamp of a
frame *before* it compares the signature, so one forged frame with a far-future
timestamp makes every later genuine frame of that stream look replayed; it
compares digests with ``!=``; it lifts its own outgoing timestamp to any
accepted frame's, so one key holder with a clock a day ahead drags every later
frame of ours a day ahead; and it reports every refusal as one exception.
pymavlink still builds and signs outgoing frames (its signing of *outgoing*
frames is plain and correct).
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import ipaddress
import math
import select
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Final

from pymavlink.dialects.v20 import common as _mav

from skyseal.flight.errors import MavlinkConfigError, MavlinkError, NoAckError

__all__ = [
    "PX4_MAIN_MODE",
    "SIGNING_KEY_LEN",
    "Channel",
    "Counters",
    "Endpoint",
    "LinkSigning",
    "MavResult",
    "MavlinkConfigError",
    "MavlinkError",
    "NoAckError",
    "Verdict",
    "decode_custom_mode",
    "encode_custom_mode",
    "parse_url",
    "setpoint_from_type_mask",
    "signing_timestamp",
    "type_mask_for",
    "wall_clock_us",
]

mavlink: Any = _mav
"""The pymavlink MAVLink 2 ``common`` dialect (untyped), for constants and message classes."""

SIGNING_KEY_LEN: Final = 32
"""A MAVLink 2 signing secret is 32 bytes."""

SIGNING_EPOCH_US: Final = 1_420_070_400 * 1_000_000
"""Signing timestamps count 10 µs units from 2015-01-01T00:00:00Z."""

STALE_WINDOW: Final = 6_000_000
"""A new stream's first timestamp may lag the local one by at most one minute (10 µs units)."""

FUTURE_WINDOW: Final = 6_000_000
"""Any frame's timestamp may lead the local one by at most one minute (10 µs units)."""

_SIG_BLOCK: Final = 13  # link id (1) + timestamp (6) + signature (6)
_MAX_DATAGRAM: Final = 65_535


# --------------------------------------------------------------------------- errors


# MavlinkError, MavlinkConfigError and NoAckError live in skyseal.flight.errors
# (imported above; re-exported here for the face and the sink).


# --------------------------------------------------------------------------- results


class MavResult(enum.IntEnum):
    """MAV_RESULT: the outcome a COMMAND_ACK reports."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6


class Verdict(enum.Enum):
    """What the signature check made of one received frame; the value is its counter name."""

    ACCEPTED = "accepted"
    UNSIGNED = "unsigned_refused"
    BAD_SIGNATURE = "bad_signature_refused"
    REFLECTED = "reflected_refused"
    REPLAYED = "replayed_refused"
    STALE = "stale_refused"
    FUTURE = "future_refused"


class Counters:
    """Thread-safe named counters; :meth:`snapshot` is what ``metrics()`` returns."""

    __slots__ = ("_counts", "_lock")

    def __init__(self, names: Sequence[str]) -> None:
        """All of ``names`` at zero."""
        self._lock = threading.Lock()
        self._counts: dict[str, int] = dict.fromkeys(names, 0)

    def add(self, name: str, n: int = 1) -> None:
        """Add ``n`` to ``name`` (a name given at construction).

        Raises:
            KeyError: ``name`` is not a counter of this object.
        """
        with self._lock:
            if name not in self._counts:
                raise KeyError(name)
            self._counts[name] += n

    def snapshot(self) -> dict[str, int]:
        """A consistent copy of every counter."""
        with self._lock:
            return dict(self._counts)


VERDICT_COUNTERS: Final = tuple(v.value for v in Verdict)


# --------------------------------------------------------------------------- clocks


def wall_clock_us() -> int:
    """Microseconds since the Unix epoch, from the system clock (the default clock)."""
    return time.time_ns() // 1_000


def signing_timestamp(unix_us: int) -> int:
    """The MAVLink signing timestamp (10 µs units since 2015-01-01) for ``unix_us``."""
    return max(0, (unix_us - SIGNING_EPOCH_US) // 10)


# --------------------------------------------------------------------------- signing


def _check_key(key: object) -> bytes:
    if not isinstance(key, bytes | bytearray | memoryview):
        raise MavlinkConfigError("signing_key must be bytes")
    raw = bytes(key)
    if len(raw) != SIGNING_KEY_LEN:
        raise MavlinkConfigError(f"signing_key must be {SIGNING_KEY_LEN} bytes")
    if raw == bytes(SIGNING_KEY_LEN):
        # MAVLink treats an all-zero key (with timestamp 0) as "signing off".
        raise MavlinkConfigError("an all-zero signing_key disables signing; refused")
    return raw


class LinkSigning:
    """The signing state of one link: key, link id, local timestamp, stream table.

    Receive rules (MAVLink 2 "Message Signing", applied in this order; the
    first that matches decides):

    1. a frame without a signature block (MAVLink 1, or MAVLink 2 without the
       signed flag) is refused as ``UNSIGNED``;
    2. the 48-bit signature must match (compared in constant time), else
       ``BAD_SIGNATURE``;
    3. a frame whose source system and component are this endpoint's own
       (``own``, given by the :class:`Channel`) is one of our frames sent back
       to us: ``REFLECTED``, on every link id;
    4. a timestamp more than :data:`FUTURE_WINDOW` (one minute) ahead of the
       local timestamp is refused as ``FUTURE``;
    5. on a known stream ``(link id, system id, component id)`` the timestamp
       must be strictly greater than the last accepted one of *that* stream,
       else ``REPLAYED``;
    6. a new stream's timestamp may lag the local timestamp by at most
       :data:`STALE_WINDOW` (one minute), else ``STALE``.

    Only an accepted frame changes state, and only its own stream's entry: a
    refused frame (rules 1-6) changes nothing, so a frame from a key holder
    whose clock is far ahead cannot make later frames of any stream look
    replayed. The local timestamp is ``max(clock, last sent + 1)`` and is never
    lifted to a received timestamp (the MAVLink guide's rule for systems
    without a clock; here every end has one), so no peer can push our outgoing
    timestamps ahead of our clock either. Outgoing timestamps therefore never
    go backwards and do not fall behind the clock (pymavlink alone only adds
    one per frame).
    """

    __slots__ = ("_clock", "_key", "_lock", "_streams", "_timestamp", "link_id")

    def __init__(self, key: bytes, *, link_id: int = 0,
                 clock: Callable[[], int] = wall_clock_us) -> None:
        """Signing with ``key`` on link ``link_id``; ``clock`` gives µs since the Unix epoch.

        Raises:
            MavlinkConfigError: ``key`` is not 32 non-zero bytes, or ``link_id``
                is not 0..255.
        """
        self._key = _check_key(key)
        if not isinstance(link_id, int) or not 0 <= link_id <= 255:
            raise MavlinkConfigError("link_id must be an int in 0..255")
        self.link_id = link_id
        self._clock = clock
        self._lock = threading.Lock()
        self._timestamp = signing_timestamp(clock())
        self._streams: dict[tuple[int, int, int], int] = {}

    @property
    def timestamp(self) -> int:
        """The local signing timestamp (10 µs units since 2015-01-01): clock or last sent."""
        with self._lock:
            return self._local()

    def _local(self) -> int:
        # Caller holds the lock. Never from a received frame: see the class docstring.
        return max(self._timestamp, signing_timestamp(self._clock()))

    def next_timestamp(self) -> int:
        """The timestamp for the next outgoing frame (advances the local one)."""
        with self._lock:
            self._timestamp = max(self._timestamp + 1, signing_timestamp(self._clock()))
            return self._timestamp

    def check(self, frame: bytes | bytearray, *,  # noqa: PLR0911 - one return per rule
              own: tuple[int, int] | None = None) -> Verdict:
        """Apply the receive rules to one whole frame (header to signature).

        Args:
            frame: the frame's bytes.
            own: this endpoint's ``(system id, component id)``: a frame from
                that source is ``REFLECTED``. ``None`` skips rule 3.
        """
        if len(frame) < 10 + 2 + _SIG_BLOCK or frame[0] != mavlink.PROTOCOL_MARKER_V2:
            return Verdict.UNSIGNED
        if not frame[2] & mavlink.MAVLINK_IFLAG_SIGNED:
            return Verdict.UNSIGNED
        digest = hashlib.sha256(self._key + bytes(frame[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(frame[-6:])):
            return Verdict.BAD_SIGNATURE
        if own is not None and (frame[5], frame[6]) == own:
            return Verdict.REFLECTED
        link_id = frame[-_SIG_BLOCK]
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, frame[5], frame[6])  # (link, system id, component id)
        with self._lock:
            local = self._local()
            if stamp > local + FUTURE_WINDOW:
                return Verdict.FUTURE
            last = self._streams.get(stream)
            if last is not None:
                if stamp <= last:
                    return Verdict.REPLAYED
            elif stamp + STALE_WINDOW < local:
                return Verdict.STALE
            self._streams[stream] = stamp
        return Verdict.ACCEPTED


# --------------------------------------------------------------------------- channel


class Channel:
    """Encode and decode MAVLink 2 for one link; thread-safe.

    Outgoing frames carry ``system_id``/``component_id`` and are signed when
    ``signing`` is given. Incoming datagrams are parsed with a parser that has
    no key (so pymavlink never judges signatures) and each frame is then put
    through :meth:`LinkSigning.check` with this channel's ids as ``own``;
    without ``signing`` every well-formed frame is accepted except one whose
    source is this channel's own ids (``REFLECTED``).
    """

    def __init__(self, *, system_id: int, component_id: int,
                 signing: LinkSigning | None) -> None:
        """A channel sending as ``system_id``/``component_id``.

        Raises:
            MavlinkConfigError: an id is not 1..255 (system) / 0..255 (component),
                or pymavlink was told by ``MAV_IGNORE_CRC`` to skip CRC checks.
        """
        if not isinstance(system_id, int) or not 1 <= system_id <= 255:
            raise MavlinkConfigError("system_id must be an int in 1..255")
        if not isinstance(component_id, int) or not 0 <= component_id <= 255:
            raise MavlinkConfigError("component_id must be an int in 0..255")
        if mavlink.MAVLINK_IGNORE_CRC:
            raise MavlinkConfigError("MAV_IGNORE_CRC is set: pymavlink would skip CRC checks")
        self.system_id = system_id
        self.component_id = component_id
        self.signing = signing
        self._own = (system_id, component_id)
        self._lock = threading.Lock()
        self._encoder: Any = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        if signing is not None:
            self._encoder.signing.secret_key = signing._key  # same package
            self._encoder.signing.link_id = signing.link_id
            self._encoder.signing.sign_outgoing = True

    def encode(self, msg: Any) -> bytes:
        """The wire bytes of ``msg`` (a pymavlink message), signed if this link signs."""
        with self._lock:
            if self.signing is not None:
                self._encoder.signing.timestamp = self.signing.next_timestamp()
            buf = bytes(msg.pack(self._encoder))
            self._encoder.seq = (self._encoder.seq + 1) % 256
            return buf

    def decode(self, datagram: bytes) -> Iterator[tuple[Any, Verdict | None]]:
        """Yield ``(message, verdict)`` per frame of one datagram.

        ``verdict`` is ``None`` for bytes that are not a well-formed frame of a
        known message (bad CRC, bad length, truncated, unknown id): the message is
        then a pymavlink ``BAD_DATA``/``UNKNOWN_*`` object and must only be counted.
        """
        parser: Any = mavlink.MAVLink(None)
        parser.robust_parsing = True
        msgs = parser.parse_buffer(datagram) or []
        if parser.buf_len() > 0:
            # A truncated frame (or a lone start byte) at the end: never completed
            # by the next datagram, reported as bad data.
            msgs.append(mavlink.MAVLink_bad_data(bytes(parser.buf[parser.buf_index:]),
                                                 "truncated"))
        for msg in msgs:
            msg_id = msg.get_msgId()
            if msg_id < 0 or msg.get_type().startswith("UNKNOWN_"):
                yield msg, None
                continue
            if self.signing is not None:
                yield msg, self.signing.check(msg.get_msgbuf(), own=self._own)
            elif (msg.get_srcSystem(), msg.get_srcComponent()) == self._own:
                yield msg, Verdict.REFLECTED  # unsigned links too never learn from our own
            else:
                yield msg, Verdict.ACCEPTED


# --------------------------------------------------------------------------- UDP


@dataclass(frozen=True, slots=True, kw_only=True)
class Endpoint:
    """A parsed ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` URL."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        """The URL form."""
        return f"{self.mode}:{self.host}:{self.port}"


def parse_url(url: str) -> Endpoint:
    """Parse a pymavlink-style UDP URL: ``udpin:HOST:PORT`` or ``udpout:HOST:PORT``.

    ``udpin`` binds HOST:PORT and answers whoever sends accepted frames
    (port 0 picks a free port); ``udpout`` sends to HOST:PORT from a free local
    port and receives the replies. ``udp:`` is accepted as ``udpin:`` (as in
    pymavlink). The ``//`` of MAVSDK-style URLs is tolerated.

    Raises:
        MavlinkConfigError: any other form.
    """
    if not isinstance(url, str):
        raise MavlinkConfigError("url must be a str")
    scheme, sep, rest = url.partition(":")
    rest = rest.removeprefix("//")
    host, sep2, port_text = rest.rpartition(":")
    mode = {"udpin": "udpin", "udp": "udpin", "udpout": "udpout"}.get(scheme)
    if not sep or not sep2 or mode is None or not host:
        raise MavlinkConfigError(f"expected udpin:HOST:PORT or udpout:HOST:PORT, got {url!r}")
    try:
        port = int(port_text)
    except ValueError:
        raise MavlinkConfigError(f"bad port in {url!r}") from None
    if not 0 <= port <= 65_535 or (mode == "udpout" and port == 0):
        raise MavlinkConfigError(f"bad port in {url!r}")
    return Endpoint(mode=mode, host=host, port=port)


class UdpLink:
    """One UDP socket carrying MAVLink datagrams.

    ``udpout``: every datagram goes to the configured address. ``udpin``: a
    datagram goes to each peer that sent an accepted frame in the last
    ``peer_timeout`` seconds (at most ``max_peers``, the oldest forgotten
    first); the caller reports accepted frames with :meth:`note_peer`, so a
    forged, unsigned, replayed or reflected datagram can never redirect the
    link.
    """

    def __init__(self, endpoint: Endpoint, *, peer_timeout: float = 10.0,
                 max_peers: int = 8) -> None:
        """Open the socket.

        Raises:
            MavlinkError: the socket could not be opened or bound.
        """
        self.endpoint = endpoint
        self._peer_timeout = peer_timeout
        self._max_peers = max_peers
        self._peers: dict[tuple[str, int], float] = {}
        self._lock = threading.Lock()
        try:
            infos = socket.getaddrinfo(endpoint.host, endpoint.port, socket.AF_INET,
                                       socket.SOCK_DGRAM)
            sockaddr = infos[0][4]
            self._addr: tuple[str, int] = (str(sockaddr[0]), int(sockaddr[1]))
            self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        except OSError as exc:
            raise MavlinkError(f"cannot open {endpoint}: {exc.strerror or exc}") from exc
        try:
            if endpoint.mode == "udpin":
                self._sock.bind(self._addr)
            else:
                # Replies come back to an ephemeral port; stay on loopback for a loopback peer.
                loopback = ipaddress.ip_address(self._addr[0]).is_loopback
                self._sock.bind(("127.0.0.1" if loopback else "0.0.0.0", 0))  # noqa: S104
        except OSError as exc:
            self._sock.close()
            raise MavlinkError(f"cannot bind {endpoint}: {exc.strerror or exc}") from exc
        self._sock.setblocking(False)
        self._closed = False

    @property
    def local_port(self) -> int:
        """The local UDP port (useful with ``udpin:HOST:0``)."""
        port: int = self._sock.getsockname()[1]
        return port

    def note_peer(self, addr: tuple[str, int]) -> None:
        """Record that ``addr`` sent an accepted frame (``udpin`` answers it)."""
        if self.endpoint.mode != "udpin":
            return
        now = time.monotonic()
        with self._lock:
            self._peers.pop(addr, None)
            self._peers[addr] = now
            while len(self._peers) > self._max_peers:
                del self._peers[next(iter(self._peers))]

    def has_peer(self) -> bool:
        """Whether a datagram sent now would go anywhere."""
        return bool(self._targets())

    def _targets(self) -> list[tuple[str, int]]:
        if self.endpoint.mode == "udpout":
            return [self._addr]
        cutoff = time.monotonic() - self._peer_timeout
        with self._lock:
            for addr in [a for a, t in self._peers.items() if t < cutoff]:
                del self._peers[addr]
            return list(self._peers)

    def send(self, data: bytes) -> bool:
        """Send one datagram; ``False`` if there was nobody to send it to.

        Transient socket errors (e.g. ICMP port unreachable from an earlier
        datagram) count as a lost datagram, as UDP would lose it anyway.
        """
        targets = self._targets()
        for addr in targets:
            try:
                self._sock.sendto(data, addr)
            except (BlockingIOError, ConnectionRefusedError, InterruptedError):
                continue
        return bool(targets)

    def recv(self, timeout: float) -> tuple[bytes, tuple[str, int]] | None:
        """One datagram and its sender, or ``None`` after ``timeout`` seconds.

        Raises:
            MavlinkError: the socket failed (other than a timeout).
        """
        try:
            ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout))
        except (OSError, ValueError):
            if self._closed:
                return None
            raise
        if not ready:
            return None
        try:
            data, addr = self._sock.recvfrom(_MAX_DATAGRAM)
        except (BlockingIOError, ConnectionRefusedError, InterruptedError):
            return None
        except OSError as exc:
            if self._closed:
                return None
            raise MavlinkError(f"receive on {self.endpoint} failed") from exc
        return data, (addr[0], addr[1])

    def close(self) -> None:
        """Close the socket (idempotent)."""
        self._closed = True
        self._sock.close()


# --------------------------------------------------------------------------- PX4 modes

PX4_MAIN_MODE: Final = {
    "MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6,
    "STABILIZED": 7, "RATTITUDE_LEGACY": 8,
}
"""PX4_CUSTOM_MAIN_MODE (``px4_custom_mode.h``)."""

def encode_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """HEARTBEAT.custom_mode for a PX4 main/sub mode (``union px4_custom_mode``).

    The union is ``{uint16 reserved; uint8 main_mode; uint8 sub_mode}`` read as
    a little-endian uint32, so main mode is bits 16..23 and sub mode 24..31.
    """
    return ((main_mode & 0xFF) << 16) | ((sub_mode & 0xFF) << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """``(main_mode, sub_mode)`` of a PX4 HEARTBEAT.custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


# --------------------------------------------------------------------------- setpoints

_IGNORE_BITS: Final = (
    (1, 2, 4),         # POSITION_TARGET_TYPEMASK_{X,Y,Z}_IGNORE
    (8, 16, 32),       # {VX,VY,VZ}_IGNORE
    (64, 128, 256),    # {AX,AY,AZ}_IGNORE
)
YAW_IGNORE: Final = 1024
YAW_RATE_IGNORE: Final = 2048
FORCE_SET: Final = 512

Vec3 = tuple[float, float, float]
NAN3: Final[Vec3] = (math.nan, math.nan, math.nan)


def _vec3(name: str, value: Sequence[float]) -> Vec3:
    try:
        x, y, z = (_scalar(name, v) for v in value)
    except (TypeError, ValueError):
        raise MavlinkConfigError(f"{name} must be three numbers (NaN = uncontrolled)") from None
    return x, y, z


def _scalar(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MavlinkConfigError(f"{name} must be a number (NaN = uncontrolled)")
    f = float(value)
    return f if math.isfinite(f) else math.nan


VECTOR_IGNORE: Final = 0b1_1111_1111
"""The ignore bits of position, velocity and acceleration together."""


def type_mask_for(position: Sequence[float], velocity: Sequence[float],
                  acceleration: Sequence[float], yaw: float, yawspeed: float
                  ) -> tuple[int, Vec3, Vec3, Vec3, float, float]:
    """SET_POSITION_TARGET type_mask and field values for a PX4-style setpoint.

    A NaN field (PX4 TrajectorySetpoint's "uncontrolled") sets its ignore bit
    and goes on the wire as 0.0. Infinite values count as NaN, as PX4's own
    receiver treats every non-finite field (``PX4_ISFINITE``). When
    ``type_mask & VECTOR_IGNORE == VECTOR_IGNORE`` nothing is controlled and
    PX4 would drop the message as invalid.

    Returns:
        ``(type_mask, position, velocity, acceleration, yaw, yawspeed)``.

    Raises:
        MavlinkConfigError: a vector is not three numbers, or a scalar is not a number.
    """
    vecs = (_vec3("position", position), _vec3("velocity", velocity),
            _vec3("acceleration", acceleration))
    mask = 0
    wire: list[Vec3] = []
    for vec, bits in zip(vecs, _IGNORE_BITS, strict=True):
        out = []
        for v, bit in zip(vec, bits, strict=True):
            if math.isnan(v):
                mask |= bit
                out.append(0.0)
            else:
                out.append(v)
        wire.append((out[0], out[1], out[2]))
    scalars = []
    for name, v, bit in (("yaw", yaw, YAW_IGNORE), ("yawspeed", yawspeed, YAW_RATE_IGNORE)):
        f = _scalar(name, v)
        if math.isnan(f):
            mask |= bit
            scalars.append(0.0)
        else:
            scalars.append(f)
    return mask, wire[0], wire[1], wire[2], scalars[0], scalars[1]


@dataclass(frozen=True, slots=True, kw_only=True)
class TargetFields:
    """A decoded SET_POSITION_TARGET_LOCAL_NED: NaN where the type_mask ignores a field."""

    position: Vec3
    velocity: Vec3
    acceleration: Vec3
    yaw: float
    yawspeed: float

    @property
    def controls_something(self) -> bool:
        """PX4's validity rule: some position, velocity or acceleration is set."""
        return any(not math.isnan(v)
                   for vec in (self.position, self.velocity, self.acceleration) for v in vec)


def setpoint_from_type_mask(type_mask: int, values: Sequence[float]) -> TargetFields:
    """Apply ``type_mask`` to ``values`` (x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate).

    Mirrors PX4's ``handle_message_set_position_target_local_ned`` for
    MAV_FRAME_LOCAL_NED: each ignore bit turns its field into NaN; non-finite
    wire values are treated as NaN too.
    """
    vals = [float(v) if math.isfinite(v) else math.nan for v in values]
    vecs: list[Vec3] = []
    for i, bits in enumerate(_IGNORE_BITS):
        trio = [math.nan if type_mask & bit else vals[3 * i + j] for j, bit in enumerate(bits)]
        vecs.append((trio[0], trio[1], trio[2]))
    return TargetFields(
        position=vecs[0], velocity=vecs[1], acceleration=vecs[2],
        yaw=math.nan if type_mask & YAW_IGNORE else vals[9],
        yawspeed=math.nan if type_mask & YAW_RATE_IGNORE else vals[10],
    )
