"""ROS 2 message types by name: import, type hash, content type, CDR, plain data.

Envelopes carry ROS payloads as the ROS 2 serialized message (CDR) and bind
the content type ``ros2:<pkg>/msg/<Type>;<type hash>``, so a receiver refuses
a message of another type — or of another *definition* of the same type name,
since the RIHS01 type hash changes with any field. ``rosidl_runtime_py`` is
not available as a wheel, so the YAML/dict conversion for the command line is
done here, strictly: unknown fields, wrong array sizes and wrong value types
are errors, never silently coerced (Jazzy's generated classes do not check
assignments unless asked to).
"""

from __future__ import annotations

import importlib
import json
import numbers
import os
import re
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from skyseal.bridge_ros2.errors import MessageError

__all__ = ["MessageError", "MessageType", "from_data", "message_type", "to_data"]

_TYPE_NAME = re.compile(r"^([a-z][a-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)$")
_INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1), "uint8": (0, 2**8 - 1), "byte": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1), "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1), "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1), "uint64": (0, 2**64 - 1), "char": (0, 255),
}
_FLOATS = {"float", "double", "float32", "float64"}
_ARRAY = re.compile(r"^(.+?)\[(\d*)\]$")
_BOUNDED_SEQ = re.compile(r"^sequence<(.+?)(?:, (\d+))?>$")


@dataclass(frozen=True, slots=True)
class MessageType:
    """One ROS 2 message type, resolved in this process.

    Attributes:
        name: ``pkg/msg/Type``.
        cls: the generated Python class.
        type_hash: ``RIHS01_<hex>`` from the package's type description, or ``""``.
    """

    name: str
    cls: Any
    type_hash: str

    @property
    def content_type(self) -> str:
        """The envelope content type binding name and definition."""
        return f"ros2:{self.name};{self.type_hash}" if self.type_hash else f"ros2:{self.name}"

    def serialize(self, msg: Any) -> bytes:
        """CDR bytes of ``msg``."""
        from rclpy.serialization import serialize_message  # noqa: PLC0415 - heavy import

        if not isinstance(msg, self.cls):
            raise MessageError(f"expected a {self.name}, got {type(msg).__name__}")
        return bytes(serialize_message(msg))

    def deserialize(self, data: bytes) -> Any:
        """A message from CDR bytes (that came from a verified envelope).

        Raises:
            MessageError: the bytes are not a serialized message of this type.
        """
        from rclpy.serialization import deserialize_message  # noqa: PLC0415

        try:
            return deserialize_message(bytes(data), self.cls)
        except Exception as exc:
            raise MessageError(f"not a serialized {self.name}") from exc


def _type_hash(pkg: str, typ: str, module_file: str | None) -> str:
    """The RIHS01 hash from ``share/<pkg>/msg/<Type>.json`` of the package's prefix."""
    prefixes = []
    if module_file:  # <prefix>/lib/pythonX.Y/site-packages/<pkg>/msg/__init__.py
        prefixes.append(Path(module_file).resolve().parents[5])
    prefixes.append(Path(sys.prefix))
    prefixes += [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    for prefix in prefixes:
        desc = prefix / "share" / pkg / "msg" / f"{typ}.json"
        try:
            doc = json.loads(desc.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        for entry in doc.get("type_hashes", []):
            if entry.get("type_name") == f"{pkg}/msg/{typ}":
                return str(entry.get("hash_string", ""))
    return ""


@lru_cache(maxsize=128)
def message_type(name: str) -> MessageType:
    """Resolve ``pkg/msg/Type`` (``px4_msgs/msg/TrajectorySetpoint``).

    Raises:
        MessageError: malformed name, package not installed or no such message.
    """
    m = _TYPE_NAME.match(name)
    if not m:
        raise MessageError(f"message type {name!r} is not of the form pkg/msg/Type")
    pkg, typ = m.groups()
    try:
        module = importlib.import_module(f"{pkg}.msg")
    except ImportError as exc:
        raise MessageError(f"ROS package {pkg!r} is not installed (no module {pkg}.msg)") from exc
    cls = getattr(module, typ, None)
    if cls is None or not hasattr(cls, "get_fields_and_field_types"):
        raise MessageError(f"package {pkg!r} has no message {typ!r}")
    return MessageType(name=name, cls=cls,
                       type_hash=_type_hash(pkg, typ, getattr(module, "__file__", None)))


def _scalar(ftype: str, value: object, where: str) -> object:
    if ftype in _FLOATS:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise MessageError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if ftype in _INT_RANGES:
        if isinstance(value, bool) or not isinstance(value, int):
            raise MessageError(f"{where}: expected an integer, got {value!r}")
        lo, hi = _INT_RANGES[ftype]
        if not lo <= value <= hi:
            raise MessageError(f"{where}: {value} is out of range for {ftype}")
        return value
    if ftype == "boolean":
        if not isinstance(value, bool):
            raise MessageError(f"{where}: expected true or false, got {value!r}")
        return value
    if ftype in ("string", "wstring") or ftype.startswith(("string<", "wstring<")):
        if not isinstance(value, str):
            raise MessageError(f"{where}: expected a string, got {value!r}")
        return value
    # a nested message type "pkg/Type"
    if "/" in ftype:
        pkg, typ = ftype.split("/", 1)
        nested = message_type(f"{pkg}/msg/{typ}")
        if not isinstance(value, Mapping):
            raise MessageError(f"{where}: expected a mapping for {ftype}")
        return _fill(nested.cls(), value, where)
    raise MessageError(f"{where}: field type {ftype} is not supported")


def _fill(msg: Any, data: Mapping[str, object], where: str) -> Any:
    fields: dict[str, str] = msg.get_fields_and_field_types()
    for key, value in data.items():
        path = f"{where}.{key}" if where else str(key)
        ftype = fields.get(str(key))
        if ftype is None:
            raise MessageError(f"{path}: no such field (fields: {', '.join(fields)})")
        arr = _ARRAY.match(ftype) or _BOUNDED_SEQ.match(ftype)
        if arr:
            inner, size = arr.group(1), arr.group(2)
            if not isinstance(value, list | tuple):
                raise MessageError(f"{path}: expected a list")
            if _ARRAY.match(ftype) and size and len(value) != int(size):
                raise MessageError(f"{path}: expected {size} items, got {len(value)}")
            if _BOUNDED_SEQ.match(ftype) and size and len(value) > int(size):
                raise MessageError(f"{path}: at most {size} items")
            setattr(msg, str(key), [_scalar(inner, v, f"{path}[{i}]")
                                    for i, v in enumerate(value)])
        else:
            setattr(msg, str(key), _scalar(ftype, value, path))
    return msg


def from_data(mtype: MessageType, data: Mapping[str, object] | None) -> Any:
    """A message of ``mtype`` with the fields in ``data`` set (others default).

    YAML's ``.nan`` is NaN; PX4 uses NaN for uncontrolled fields.

    Raises:
        MessageError: unknown field, wrong type, wrong array size, out of range.
    """
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise MessageError(f"{mtype.name}: expected a mapping of fields")
    return _fill(mtype.cls(), data, "")


def to_data(msg: Any) -> dict[str, object]:
    """Plain data (dict/list/number/str) of a message, for printing."""
    out: dict[str, object] = {}
    for name in msg.get_fields_and_field_types():
        out[name] = _plain(getattr(msg, name))
    return out


def _plain(value: object) -> object:
    if hasattr(value, "get_fields_and_field_types"):
        return to_data(value)
    if isinstance(value, str | bytes | bool):
        return value
    if isinstance(value, numbers.Integral):  # also numpy integer scalars
        return int(value)
    if isinstance(value, numbers.Real):  # also numpy float32 (array items)
        return float(value)
    if isinstance(value, Iterable):  # lists, array.array, numpy arrays
        return [_plain(v) for v in value]
    return str(value)
