"""``skyseal sim``: the simulated PX4 multirotor on ROS 2 until SIGINT or SIGTERM.

The vehicle (:class:`skyseal.flight.SimVehicle`) reads PX4's ``/fmu/in`` topics and
writes its ``/fmu/out`` topics on one ROS 2 domain; a client written for PX4 v1.16
flies it unchanged. Runnable on its own as ``python -m skyseal.cli._sim``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING

from skyseal.cli import CliError
from skyseal.errors import SkysealError

if TYPE_CHECKING:
    from skyseal.flight import VehicleState

__all__ = ["register"]

_HELP = "run the simulated PX4 multirotor on ROS 2 (px4_msgs /fmu topics) until a signal"

_EPILOG = """\
Prints one line when ready:
  skyseal sim: running on ROS 2 domain 0 (100 Hz, COM_OF_LOSS_T 1.0 s, ...)
then one line per change of arming, mode (nav_state) or failsafe, e.g.
  skyseal sim: t=3.21 armed OFFBOARD (14) pos=(0.0, 0.0, -0.4)
(--json-status: one JSON object per line instead). Exits 0 on SIGINT/SIGTERM.
DDS stays on this host: loopback UDP and shared memory only (docs/gateway.md).

With --mavlink URL the vehicle speaks MAVLink 2 instead, and refuses to start
without --mavlink-key-file FILE (or an explicit --insecure).

examples:
  skyseal sim --domain-id 7
  skyseal sim --mavlink udpin:127.0.0.1:14580 --mavlink-key-file uav1-mavlink.key
  skyseal sim --domain-id 7 --offboard-loss-timeout 0.5 --failsafe-hold 2 --json-status
  ros2 run px4_ros_com offboard_control        # (with ROS_DOMAIN_ID=7) flies it
"""


def _positive(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive number: {text!r}")
    return value


def _non_negative(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value) or value < 0:
        raise argparse.ArgumentTypeError(f"must be zero or a positive number: {text!r}")
    return value


def _domain(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if not 0 <= value <= 232:
        raise argparse.ArgumentTypeError("a ROS 2 domain id is 0..232")
    return value


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT/SIGTERM while inside; the old handlers come back after."""
    event = threading.Event()

    def handler(signum: int, frame: FrameType | None) -> None:
        event.set()

    previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield event
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


def _status_line(state: VehicleState, *, as_json: bool) -> str:
    x, y, z = state.position
    if as_json:
        return json.dumps(
            {
                "t": round(state.time_s, 3),
                "armed": state.armed,
                "nav_state": int(state.nav_state),
                "mode": state.nav_state.name,
                "user_intention": int(state.nav_state_user_intention),
                "failsafe": state.failsafe,
                "landed": state.landed,
                "position": [round(x, 3), round(y, 3), round(z, 3)],
            },
            sort_keys=True,
        )
    armed = "armed" if state.armed else "disarmed"
    failsafe = " FAILSAFE" if state.failsafe else ""
    return (
        f"skyseal sim: t={state.time_s:.2f} {armed} {state.nav_state.name} "
        f"({int(state.nav_state)}){failsafe} pos=({x:.1f}, {y:.1f}, {z:.1f})"
    )


def _cmd_sim(args: argparse.Namespace) -> int:
    from skyseal.flight import OffboardLossAction, VehicleParams  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.flight._ros_vehicle import Px4Topics, SimVehicle  # noqa: PLC0415 - rclpy

    try:
        params = VehicleParams(
            offboard_loss_timeout=args.offboard_loss_timeout,
            failsafe_hold_time=args.failsafe_hold,
            offboard_loss_action=OffboardLossAction(args.loss_action),
        )
    except ValueError as exc:
        raise CliError(str(exc)) from None
    topics = Px4Topics().namespaced(args.namespace) if args.namespace else Px4Topics()
    domain = args.domain_id if args.domain_id is not None else _env_domain()
    # DDS stays on this host (DESIGN: ROS 2 / DDS never goes on the air): SimVehicle.open
    # applies the skyseal Fast DDS profile before its participant exists.
    out_lock = threading.Lock()

    def out(line: str) -> None:
        with out_lock:
            print(line, flush=True)

    on_change: Callable[[VehicleState], None] = lambda s: out(  # noqa: E731
        _status_line(s, as_json=args.json_status)
    )
    if args.mavlink:
        return _run_mavlink(args, params, out, on_change)
    if args.insecure or args.mavlink_key_file or args.record:
        raise CliError("--insecure, --mavlink-key-file and --record are for --mavlink URL")
    with _stop_on_signals() as stop:
        try:
            vehicle = SimVehicle.open(
                domain_id=domain, params=params, rate_hz=args.rate, topics=topics,
                on_change=on_change,
            )
        except (RuntimeError, ValueError, SkysealError) as exc:  # rclpy's init failures,
            raise CliError(f"cannot start the ROS 2 vehicle: {exc}") from None  # DDS unconfined
        with vehicle:
            out(
                f"skyseal sim: running on ROS 2 domain {domain} ({args.rate:g} Hz, "
                f"COM_OF_LOSS_T {params.offboard_loss_timeout:g} s, failsafe hold "
                f"{params.failsafe_hold_time:g} s then {params.offboard_loss_action.value}; "
                f"in {topics.trajectory_setpoint}, out {topics.vehicle_status})"
            )
            while not stop.wait(0.2):
                pass
    out("skyseal sim: stopped")
    return 0


def _mavlink_key(path: str | None) -> bytes | None:
    """A MAVLink 2 signing key file (0600): 32 raw bytes or 64 hex digits."""
    from skyseal.keyring import KeystoreError  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.keyring._files import read_private  # noqa: PLC0415 - the keystore's checks

    if path is None:
        return None
    try:
        data = read_private(Path(path), what="MAVLink signing key")
    except KeystoreError as exc:
        raise CliError(str(exc)) from None
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    if len(data) == 32:
        return data
    raise CliError(f"{path}: a MAVLink signing key is 32 bytes or 64 hex digits")


def _run_mavlink(args: argparse.Namespace, params: object,
                 out: Callable[[str], None], on_change: Callable[[VehicleState], None]) -> int:
    """The same vehicle behind its MAVLink face instead of ROS 2."""
    from skyseal.flight import MavlinkError, MavlinkVehicle, Multirotor, VehicleParams  # noqa: PLC0415 - lazy: keep start-up light
    from skyseal.flight._record import FlightRecorder  # noqa: PLC0415 - lazy: keep start-up light

    assert isinstance(params, VehicleParams)
    key = _mavlink_key(args.mavlink_key_file)
    if key is None and not args.insecure:
        raise CliError("refusing to run the MAVLink face unsigned: pass --mavlink-key-file FILE "
                       "(make one with `skyseal keys mavlink-key NAME --out FILE`), or "
                       "--insecure to accept any sender")
    if key is None:
        print(f"skyseal sim: warning: MAVLink signing is off (--insecure): any sender that "
              f"reaches {args.mavlink} can arm and fly the vehicle", file=sys.stderr, flush=True)
    with _stop_on_signals() as stop:
        try:
            recorder = FlightRecorder(Path(args.record)) if args.record else None
            face = MavlinkVehicle(Multirotor(params), args.mavlink, signing_key=key,
                                  recorder=recorder)
        except (MavlinkError, OSError, ValueError) as exc:
            raise CliError(f"cannot start the MAVLink face: {exc}") from None
        with face:
            out(f"skyseal sim: running MAVLink face on {args.mavlink} (system 1, signing "
                f"{'required' if key else 'OFF (--insecure)'}; COM_OF_LOSS_T "
                f"{params.offboard_loss_timeout:g} s)")
            last = None
            while not stop.wait(0.1):
                st = face.state()
                now = (st.armed, st.nav_state, st.failsafe)
                if now != last:
                    last = now
                    on_change(st)
    out("skyseal sim: stopped")
    return 0


def _env_domain() -> int:
    text = os.environ.get("ROS_DOMAIN_ID", "").strip()
    if not text:
        return 0
    try:
        return _domain(text)
    except argparse.ArgumentTypeError as exc:
        raise CliError(f"ROS_DOMAIN_ID: {exc}") from None


def _arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--domain-id", type=_domain, default=None, metavar="N",
                   help="ROS 2 domain id (default: $ROS_DOMAIN_ID, else 0)")
    p.add_argument("--rate", type=_positive, default=100.0, metavar="HZ",
                   help="simulation and vehicle_odometry rate (default 100)")
    p.add_argument("--offboard-loss-timeout", type=_positive, default=1.0, metavar="S",
                   help="COM_OF_LOSS_T: offboard signal age that triggers the failsafe "
                        "(default 1.0)")
    p.add_argument("--failsafe-hold", type=_non_negative, default=5.0, metavar="S",
                   help="hold time before the failsafe action (default 5.0)")
    p.add_argument("--loss-action", choices=("land", "hold", "return"), default="land",
                   help="offboard-loss action after the hold (default land)")
    p.add_argument("--namespace", default="", metavar="NS",
                   help="topic namespace, e.g. px4_1 for /px4_1/fmu/... (default none)")
    p.add_argument("--json-status", action="store_true",
                   help="status lines as JSON objects")
    p.add_argument("--mavlink", metavar="URL",
                   help="fly the vehicle's MAVLink face instead of ROS 2, e.g. "
                        "udpin:127.0.0.1:14580")
    p.add_argument("--record", metavar="FILE",
                   help="with --mavlink: write the flight record to FILE (JSON lines: each "
                        "accepted setpoint's time_boot_ms and arrival time, the vehicle's "
                        "state 20 times a second; docs/mavlink.md)")
    signing = p.add_mutually_exclusive_group()
    signing.add_argument("--mavlink-key-file", metavar="FILE",
                         help="MAVLink 2 signing key (0600; 32 bytes or 64 hex digits, e.g. from "
                              "`skyseal keys mavlink-key NAME --out FILE`): unsigned or badly "
                              "signed frames are refused. Required with --mavlink unless "
                              "--insecure")
    signing.add_argument("--insecure", action="store_true",
                         help="run the MAVLink face without signing: any sender on the link "
                              "can arm and fly the vehicle (tests only; prints a warning)")
    p.set_defaults(func=_cmd_sim)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add the ``sim`` command to the ``skyseal`` parser."""
    p = sub.add_parser("sim", help=_HELP, description=_HELP[:1].upper() + _HELP[1:] + ".",
                       epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m skyseal.cli._sim``: the ``sim`` command alone, same exit statuses."""
    p = argparse.ArgumentParser(prog="skyseal sim", description=_HELP[:1].upper() + _HELP[1:]
                                + ".", epilog=_EPILOG,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    _arguments(p)
    args = p.parse_args(argv)
    try:
        return int(args.func(args))
    except (SkysealError, OSError) as exc:
        print(f"skyseal: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover - run as a process in tests
    raise SystemExit(main())
