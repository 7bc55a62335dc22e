"""skyseal/errors.py draws every exception class of the package under its parent."""

from __future__ import annotations

import ast
from pathlib import Path

import skyseal
import skyseal.errors

PACKAGE = Path(skyseal.__file__).parent
BUILTIN = {"Exception", "ValueError", "RuntimeError", "TypeError", "KeyError", "OSError"}
TREE_CHARS = "│├└─ "


def classes(root: Path) -> dict[str, tuple[str, list[str]]]:
    """Every exception class in the source: name -> (module path, base names)."""
    out: dict[str, tuple[str, list[str]]] = {}
    for path in sorted(root.rglob("*.py")):
        module = ".".join(path.relative_to(root.parent).with_suffix("").parts)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ClassDef):
                bases = [b.id if isinstance(b, ast.Name) else ast.unparse(b).rsplit(".")[-1]
                         for b in node.bases]
                out.setdefault(node.name, (module, bases))
    names = set(BUILTIN) | {"SkysealError"}
    changed = True
    while changed:  # keep the classes that derive from an exception, transitively
        changed = False
        for name, (_, bases) in out.items():
            if name not in names and any(b in names for b in bases):
                names.add(name)
                changed = True
    return {n: v for n, v in out.items() if n in names and n not in BUILTIN}


def drawing(doc: str) -> dict[str, tuple[str, str]]:
    """The tree of a docstring: class -> (its drawn parent, its drawn module group)."""
    lines = doc.split("::", 1)[1].split("\n\n", 2)[1].splitlines()
    stack: list[tuple[int, str]] = []
    out: dict[str, tuple[str, str]] = {}
    for line in lines:
        depth = len(line) - len(line.lstrip(TREE_CHARS))
        name = line.lstrip(TREE_CHARS).split(" ", 1)[0]
        if not name or name.startswith(("(", "``")):
            continue  # a note continued on the next line
        while stack and stack[-1][0] >= depth:
            stack.pop()
        parent = next((n for _, n in reversed(stack) if "." not in n), "")
        group = next((n for _, n in reversed(stack) if "." in n), "")
        if "." not in name:
            out[name] = (parent, group)
        stack.append((depth, name))
    return out


def problems(doc: str, found: dict[str, tuple[str, list[str]]]) -> list[str]:
    drawn = drawing(doc)
    out = []
    for name, (module, bases) in sorted(found.items()):
        parents = [b for b in bases if b not in BUILTIN]
        if not parents:
            if name not in doc:
                out.append(f"{name} ({module}): internal, but not named in the docstring")
            continue
        if name not in drawn:
            out.append(f"{name} ({module}) is not drawn")
            continue
        parent, group = drawn[name]
        if parent != parents[0]:
            out.append(f"{name} is drawn under {parent!r}, derives from {parents[0]!r}")
        package = group.removesuffix(".errors")
        if name != "SkysealError" and not (module == package or module.startswith(package + ".")):
            out.append(f"{name} is drawn in {group!r}, defined in {module}")
    out.extend(f"{name} is drawn but not defined" for name in drawn if name not in found)
    return out


def test_every_exception_class_is_drawn_under_its_parent() -> None:
    doc = skyseal.errors.__doc__
    assert doc is not None
    assert problems(doc, classes(PACKAGE)) == []


def test_the_check_can_fail() -> None:
    doc = skyseal.errors.__doc__
    assert doc is not None
    found = classes(PACKAGE)
    assert {"GatewayConfigError", "MavlinkError", "DdsConfinementError"} <= set(found)
    missing = doc.replace("└── NoAckError", "└── NoAck")
    assert any("NoAckError" in p for p in problems(missing, found))
    moved = doc.replace("│       ├── MavlinkConfigError", "│   ├── MavlinkConfigError")
    assert any("MavlinkConfigError is drawn under" in p for p in problems(moved, found))
    found["ExtraError"] = ("skyseal.flight._new", ["MavlinkError"])
    assert any("ExtraError" in p for p in problems(doc, found))
