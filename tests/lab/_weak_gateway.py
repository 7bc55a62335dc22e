"""``skyseal`` with one receive defence removed, for the attack runner's removed-defence test.

Run as ``python tests/lab/_weak_gateway.py no-receiver-mac gateway --config ...``: the
real gateway process, except that its receiver no longer compares the receiver-specific
MAC of a stream-authenticated DATA envelope (docs/envelope-v1.md §3.3), in the full
procedure and on an established stream's fast path alike. Nothing else changes: the
GCM tag, the KEY envelope's bindings and every other check still run. Only a test
starts it (tests/lab/test_attack_runner.py), to see the runner report the forgeries
that this defence alone stops.
"""

from __future__ import annotations

import hmac
import sys
import types

WEAKENINGS = ("no-receiver-mac",)


def _no_receiver_mac() -> None:
    from skyseal.crypto import _stream  # noqa: PLC0415 - patched before the gateway starts

    # the module's only compare_digest calls are the two receiver-MAC checks
    _stream.hmac = types.SimpleNamespace(  # type: ignore[assignment]  # a test double of hmac
        digest=hmac.digest, compare_digest=lambda _a, _b: True)


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in WEAKENINGS:
        print(f"usage: _weak_gateway.py {{{','.join(WEAKENINGS)}}} SKYSEAL-ARGS...",
              file=sys.stderr)
        return 2
    _no_receiver_mac()
    from skyseal.cli import main as skyseal_main  # noqa: PLC0415 - after the patch

    return skyseal_main(argv[1:])


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
