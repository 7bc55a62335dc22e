"""What ``skyseal pub`` sends and ``skyseal echo`` prints, as ``ros2 topic pub/echo`` do.

- Type names: ``pkg/msg/Type`` or the short ``pkg/Type``.
- Pub data: DATA on the command line, ``-`` for stdin, or ``--file PATH``; text is
  sent as the bytes given (not re-encoded), YAML fields with ``--type``.
- Echo output: one block-style YAML document per message, each followed by a
  ``---`` line (as ``ros2 topic echo`` prints them); the envelope's metadata in
  a ``#`` comment line before it, or as fields with ``--verbose``.
"""

from __future__ import annotations

import math
import os
import re
import sys
from pathlib import Path
from typing import Any

import yaml

from skyseal.cli import CliError

__all__ = ["EchoFormat", "message_type", "pub_payload", "read_data", "ros_type_name",
           "split_data", "type_name"]

_SHORT = re.compile(r"^([a-z][a-z0-9_]*)/([A-Z][A-Za-z0-9]*)$")
_TYPE = re.compile(r"^[a-z][a-z0-9_]*/msg/[A-Z][A-Za-z0-9]*$")
_ROS = "ros2:"
TEXT = "text/plain"
BINARY = "application/octet-stream"


def type_name(text: str) -> str:
    """``pkg/Type`` as ``pkg/msg/Type`` (``ros2 topic`` accepts both); others unchanged."""
    m = _SHORT.match(text)
    return f"{m.group(1)}/msg/{m.group(2)}" if m else text


def split_data(args: list[str], type_option: str | None) -> tuple[str | None, str | None]:
    """``(type, DATA)`` from pub's positionals after KEYEXPR, as ``ros2 topic pub`` takes
    ``TOPIC TYPE VALUES``: two are TYPE and DATA; one is TYPE when it is a type name
    (``pkg/msg/Type`` or ``pkg/Type``) and ``--type`` is not given, else DATA.

    Raises:
        CliError: a TYPE positional as well as ``--type``.
    """
    if len(args) == 2:
        if type_option is not None:
            raise CliError(f"the type is given twice: {args[0]!r} and --type {type_option}")
        return args[0], args[1]
    if len(args) == 1 and type_option is None and _TYPE.match(type_name(args[0])):
        return args[0], None
    return type_option, args[0] if args else None


def ros_type_name(content_type: str) -> str | None:
    """The ``pkg/msg/Type`` an envelope's content type names (``ros2:NAME;HASH``), or ``None``."""
    if not content_type.startswith(_ROS):
        return None
    return content_type[len(_ROS):].split(";", 1)[0] or None


def message_type(name: str) -> Any:
    """The ROS 2 message type ``name`` (short form allowed).

    Raises:
        CliError: malformed name, or the package or message is not installed here.
    """
    from skyseal.bridge_ros2 import MessageError  # noqa: PLC0415 - rclpy is a heavy import
    from skyseal.bridge_ros2 import message_type as resolve  # noqa: PLC0415 - lazy: keep start-up light

    try:
        return resolve(type_name(name))
    except MessageError as exc:
        raise CliError(f"--type: {exc}") from None


def read_data(data: str | None, file: Path | None) -> bytes | None:
    """The bytes to publish: DATA as given on the command line, ``-`` for stdin, or a file.

    A command-line argument is taken as the bytes the shell passed (``os.fsencode``),
    so data that is not UTF-8 is sent as it is instead of failing to encode.

    Raises:
        CliError: both DATA and ``--file``, or the file cannot be read.
    """
    if data is not None and file is not None:
        raise CliError("give DATA or --file PATH, not both")
    if file is not None:
        try:
            return file.read_bytes()
        except OSError as exc:
            raise CliError(f"--file: {file}: {exc.strerror or exc}") from None
    if data == "-":
        return sys.stdin.buffer.read()
    return None if data is None else os.fsencode(data)


def pub_payload(raw: bytes | None, mtype: Any) -> tuple[bytes, str]:
    """``(payload, content type)`` of what ``pub`` sends.

    Without a type: the bytes as they are, ``text/plain`` when they are UTF-8,
    else ``application/octet-stream``. With one: ``raw`` is the message's fields
    in YAML (none: every field at its default, like ``ros2 topic pub``'s ``{}``).

    Raises:
        CliError: no data without a type; data that is not UTF-8 YAML, or fields the
            type does not have.
    """
    if mtype is None:
        if raw is None:
            raise CliError("give DATA (text), - to read it from stdin, or --file PATH")
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError:
            return raw, BINARY
        return raw, TEXT
    from skyseal.bridge_ros2 import MessageError, from_data  # noqa: PLC0415 - lazy: keep start-up light

    try:
        text = (raw or b"").decode("utf-8")
    except UnicodeDecodeError:
        raise CliError(f"the {mtype.name} fields are not UTF-8 text") from None
    try:
        fields = yaml.safe_load(text) if text.strip() else {}
        msg = from_data(mtype, fields)
    except yaml.YAMLError as exc:
        raise CliError(f"DATA is not YAML: {' '.join(str(exc).split())}") from None
    except MessageError as exc:
        raise CliError(str(exc)) from None
    return mtype.serialize(msg), mtype.content_type


def _pick(data: object, path: str, where: str) -> object:
    """``data``'s field at the dotted ``path`` (list items by index, ``position.2``)."""
    value = data
    for part in path.split("."):
        if isinstance(value, dict) and part in value:
            value = value[part]
        elif isinstance(value, list) and part.isdigit() and int(part) < len(value):
            value = value[int(part)]
        else:
            fields = ", ".join(value) if isinstance(value, dict) else "none"
            raise CliError(f"--field {path}: {where} has no field {part!r} (fields: {fields})")
    return value


def _document(value: object) -> str:
    """Block-style YAML of ``value``, without the end-of-document marker of a scalar."""
    text: str = yaml.safe_dump(value, sort_keys=False, default_flow_style=False,
                          allow_unicode=True, width=math.inf)
    return text.removesuffix("...\n")


def _note(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class EchoFormat:
    """Turns verified messages into YAML documents, resolving ROS types once per content type.

    Args:
        mtype: the type ``--type`` named, or ``None``: then a message whose content
            type names a ROS type installed here (same definition hash) is decoded
            as that type; anything else is printed as ``data:`` (text or ``!!binary``).
        field: ``--field``: print only this dotted field of each message.
        verbose: the metadata as fields (``keyexpr``, ``sender``, ...) around the
            message (``message:``) instead of a comment line.

    Why a content type is shown as bytes is said once per type, on stderr.
    """

    def __init__(self, mtype: Any = None, *, field: str | None = None,
                 verbose: bool = False) -> None:
        self._types: dict[str, Any] = {} if mtype is None else {mtype.content_type: mtype}
        self._fixed = mtype is not None
        self._field = field
        self._verbose = verbose

    def check_field(self) -> None:
        """With a fixed type, refuse at once a ``--field`` it does not have.

        Raises:
            CliError: no such field.
        """
        if self._field is None or not self._fixed:
            return
        from skyseal.bridge_ros2 import to_data  # noqa: PLC0415 - lazy: keep start-up light

        (mtype,) = self._types.values()
        _pick(to_data(mtype.cls()), self._field, mtype.name)

    def _type_of(self, content_type: str) -> Any:
        if content_type in self._types or self._fixed:
            return self._types.get(content_type)
        name = ros_type_name(content_type)
        mtype = None
        if name is not None:
            try:
                mtype = message_type(name)
            except CliError as exc:
                _note(f"skyseal echo: {content_type}: {str(exc).removeprefix('--type: ')}; "
                           "shown as bytes")
            else:
                if mtype.content_type != content_type:
                    _note(f"skyseal echo: {content_type}: another definition of {name} "
                               f"than this host's ({mtype.content_type}); shown as bytes")
                    mtype = None
        self._types[content_type] = mtype
        return mtype

    def data(self, payload: bytes, content_type: str) -> object:
        """The message as plain data: its fields, or ``{"data": text or bytes}``."""
        mtype = self._type_of(content_type)
        if mtype is not None:
            from skyseal.bridge_ros2 import MessageError, to_data  # noqa: PLC0415 - lazy: keep start-up light

            try:
                return to_data(mtype.deserialize(payload))
            except MessageError:
                _note(f"skyseal echo: {len(payload)} bytes that are not a {mtype.name}; "
                           "shown as bytes")
        if content_type != BINARY:
            try:
                return {"data": payload.decode("utf-8")}
            except UnicodeDecodeError:
                pass
        return {"data": payload}

    def render(self, m: Any) -> str:
        """One message as YAML text: a comment line (or ``--verbose`` fields), the
        document, and the ``---`` line that ends it.

        Raises:
            CliError: ``--field`` names a field the message does not have.
        """
        data = self.data(m.payload, m.content_type)
        if self._field is not None:
            data = _pick(data, self._field, m.content_type or "the message")
        if self._verbose:
            doc = {"keyexpr": m.keyexpr, "sender": m.sender, "role": m.role, "seq": m.seq,
                   "suite": m.suite, "content_type": m.content_type,
                   "timestamp_us": m.timestamp_us, "message": data}
            return f"{_document(doc)}---\n"
        head = (f"# {m.keyexpr} from {m.sender} ({m.role}) seq {m.seq} suite {m.suite}"
                f"{' ' + m.content_type if m.content_type else ''}\n")
        return f"{head}{_document(data)}---\n"
