"""Every command block of README.md and docs/*.md that is meant to run, runs.

The convention (README.md, "Contributing"):

- A fenced block whose info string is ``sh`` is run. Any other block (no info
  string, ``text``, ``python``, ``toml`` ...) is not: output, file layouts,
  diagrams, code excerpts (examples/ is run by tests/test_examples.py).
- A ``sh`` block that cannot run in a test has ``<!-- not run: REASON -->`` on
  the line just above its fence; the reason is required.
- The ``sh`` blocks of one file run in order, each as its own ``bash`` script
  (``set -euo pipefail``, job control on so a server gets SIGINT as on a
  terminal), in one fresh temporary directory per file holding a copy of
  ``examples/``. ``HOME`` is that directory (the default keystore is its
  ``.local/share/skyseal``), ``skyseal`` on ``PATH`` and ``$S`` are the venv's,
  ``SKYSEAL_PASSPHRASE`` is set (the docs say the commands may take it from
  there), ``127.0.0.1:7447`` becomes a free port and ``/etc/skyseal`` a
  directory inside the temporary one.
- A line ending in ``&`` (before an optional comment) is a server: its output
  goes to a log, and the block goes on once the log has a line with the word
  ``listening``, ``ready`` or ``running`` (what ``skyseal router``, ``keyservice``,
  ``echo`` and ``gateway`` print when they are up); one that exits first
  fails the block. After the block each server must still be running; it is
  sent SIGINT by its pid, then SIGKILL if it has not stopped.
- Each block must exit 0. Beyond that the checks are a few stable facts per
  file (:data:`FACTS`: a payload that arrived, a file that exists), not the
  commands' wording, which changes.

Files that others are editing and whose blocks do not run yet are listed in
:data:`NOT_YET` with what fails; they are not run here.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from skyseal.lab import free_port

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
NOT_RUN = re.compile(r"^<!--\s*not run:\s*(?P<reason>.*?)\s*-->$")
READY_S = 60.0
STOP_S = 10.0
BLOCK_S = 90.0
PASSPHRASE = "doc-commands test passphrase"

NOT_YET: dict[str, str] = {}
"""Files of other areas whose sh blocks do not run yet, and why (not run here)."""


@dataclass(frozen=True)
class Fact:
    """Something a file's blocks leave behind: text in a server's log or the blocks'
    output, or a file (relative to the run directory) that exists and contains ``text``."""

    text: str
    where: str = "servers"  # "servers", "output" or a path


FACTS: dict[str, tuple[Fact, ...]] = {
    "README.md": (
        Fact("land now"),                   # the command reached uav1's echo
        Fact("87 %"),                       # the telemetry reached gcs1's echo
        Fact("ENCRYPTED PRIVATE KEY", "fleet/authority/authority.key"),
        Fact("", "fleet/authority/policy.bin"),
    ),
    "docs/zenoh-hardening.md": (
        Fact("zenoh/gcs1.pem: OK", "output"),            # a link certificate is a TLS client's
        Fact("unsuitable certificate purpose", "output"),  # an envelope certificate is not
        Fact("", "zenoh/router.json5"),
        Fact("", "zenoh-quic/router.json5"),
    ),
    "docs/gateway.md": (
        Fact("<profiles", "etc/skyseal/fastdds-localhost.xml"),
    ),
}


@dataclass(frozen=True)
class Block:
    path: Path
    line: int  # of the opening fence, 1-based
    text: str
    not_run: str | None  # the reason, for a block that is not run

    @property
    def where(self) -> str:
        name = self.path.relative_to(ROOT) if self.path.is_relative_to(ROOT) else self.path
        return f"{name}:{self.line}"


def blocks(path: Path) -> list[Block]:
    """The ``sh`` blocks of a Markdown file, with their not-run reasons."""
    out: list[Block] = []
    lines = path.read_text(encoding="utf-8").splitlines()
    i = 0
    while i < len(lines):
        fence = lines[i]
        if not fence.startswith("```"):
            i += 1
            continue
        info = fence[3:].strip()
        end = next(j for j in range(i + 1, len(lines)) if lines[j].startswith("```"))
        if info == "sh":
            above = lines[i - 1].strip() if i > 0 else ""
            m = NOT_RUN.match(above)
            out.append(Block(path, i + 1, "\n".join(lines[i + 1:end]) + "\n",
                             None if m is None else m["reason"]))
        i = end + 1
    return out


def _code_and_comment(line: str) -> tuple[str, str]:
    """Split a shell line at its comment (a ``#`` that starts a word outside quotes)."""
    quote = ""
    for k, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = ""
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (k == 0 or line[k - 1] in " \t"):
            return line[:k], line[k:]
    return line, ""


HEREDOC = re.compile(r"<<-?\s*(['\"]?)(?P<word>\w+)\1")


def script(block: Block, *, port: int) -> str:
    """The block as run: substitutions made, each server started by :func:`doc_ready`."""
    text = block.text.replace("127.0.0.1:7447", f"127.0.0.1:{port}")
    text = text.replace("/etc/skyseal", "$PWD/etc/skyseal")
    out: list[str] = []
    pending = ""
    heredoc: str | None = None
    servers = 0
    for line in text.splitlines():
        if heredoc is not None:
            out.append(line)
            if line == heredoc:
                heredoc = None
            continue
        if line.endswith("\\"):
            pending += line + "\n"
            continue
        logical, pending = pending + line, ""
        code, _ = _code_and_comment(logical)
        if (m := HEREDOC.search(code)) is not None:
            heredoc = m["word"]
        code = code.rstrip()
        if code.endswith("&") and not code.endswith("&&"):
            log = f'"$DOC_SERVERS/{servers}.log"'
            out.append(f"{code[:-1].rstrip()} > {log} 2>&1 &")
            out.append(f"doc_ready $! {log}")
            servers += 1
        else:
            out.append(logical)
    return PRELUDE + "\n".join(out) + "\n"


PRELUDE = f"""\
set -euo pipefail
set -m
doc_ready() {{  # PID LOG: wait until the server says it is up; fail if it exits first
  echo "$1 $2" >> "$DOC_SERVERS/pids"
  local deadline=$((SECONDS + {int(READY_S)}))
  until grep -qwiE 'listening|ready|running' "$2" 2>/dev/null; do
    if ! kill -0 "$1" 2>/dev/null; then
      echo "doc test: a server exited before it was ready:" >&2; cat "$2" >&2; return 1
    fi
    if (( SECONDS >= deadline )); then
      echo "doc test: a server was not ready in {int(READY_S)} s:" >&2; cat "$2" >&2; return 1
    fi
    sleep 0.05
  done
}}
"""


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text(encoding="ascii")
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _wait_gone(pid: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while _alive(pid):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)
    return True


@dataclass
class Servers:
    """The servers a run started: pid and log, from ``$DOC_SERVERS/pids``."""

    directory: Path

    def entries(self) -> list[tuple[int, Path]]:
        pids = self.directory / "pids"
        if not pids.exists():
            return []
        out = []
        for line in pids.read_text(encoding="utf-8").splitlines():
            pid, log = line.split(" ", 1)
            out.append((int(pid), Path(log)))
        return out

    def logs(self) -> str:
        return "".join(log.read_text(encoding="utf-8", errors="replace")
                       for _, log in self.entries() if log.exists())

    def stop(self) -> list[str]:
        """SIGINT each by pid, then SIGKILL; the ones that had already exited, with their log."""
        died = []
        for pid, log in self.entries():
            if not _alive(pid):
                died.append(f"pid {pid} exited before the end of its block: "
                            f"{log.read_text(encoding='utf-8', errors='replace')}")
                continue
            os.kill(pid, signal.SIGINT)
            if not _wait_gone(pid, STOP_S):
                os.kill(pid, signal.SIGKILL)
                _wait_gone(pid, STOP_S)
        return died


def environment(home: Path, servers: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SKYSEAL_")}
    venv_bin = Path(sys.executable).parent
    env.update(HOME=str(home), PATH=f"{venv_bin}{os.pathsep}{env.get('PATH', '')}",
               S=str(venv_bin / "skyseal"), SKYSEAL_PASSPHRASE=PASSPHRASE,
               PYTHONUNBUFFERED="1", DOC_SERVERS=str(servers))
    return env


@dataclass
class Run:
    directory: Path
    output: str
    servers: Servers


@contextlib.contextmanager
def run_blocks(runnable: list[Block], directory: Path) -> Iterator[Run]:
    """Run ``runnable`` in order in ``directory``; the run, with its servers still up.

    The servers are stopped on leaving; one that had exited early is then a failure.
    """
    (directory / "etc/skyseal").mkdir(parents=True)
    shutil.copytree(ROOT / "examples", directory / "examples")
    servers = Servers(directory / ".doc-servers")
    servers.directory.mkdir()
    env = environment(directory, servers.directory)
    port = free_port()
    output = []
    try:
        for block in runnable:
            r = subprocess.run(["bash", "-c", script(block, port=port)], cwd=directory, env=env,
                               stdin=subprocess.DEVNULL, capture_output=True, text=True,
                               timeout=BLOCK_S, check=False)
            output.append(r.stdout + r.stderr)
            assert r.returncode == 0, (f"{block.where}: exit {r.returncode}\n{r.stdout}\n"
                                       f"{r.stderr}\nservers:\n{servers.logs()}")
        yield Run(directory, "".join(output), servers)
    except BaseException:
        servers.stop()
        raise
    died = servers.stop()
    assert not died, died


def _wait_for_text(get: object, text: str, timeout: float = READY_S) -> bool:
    assert callable(get)
    deadline = time.monotonic() + timeout
    while text not in get():
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def relative(path: Path) -> str:
    return str(path.relative_to(ROOT))


RUN_FILES = [p for p in DOCS if relative(p) not in NOT_YET
             and any(b.not_run is None for b in blocks(p))]


@pytest.mark.parametrize("path", RUN_FILES, ids=relative)
def test_the_blocks_of_each_file_run(path: Path, tmp_path: Path) -> None:
    runnable = [b for b in blocks(path) if b.not_run is None]
    facts = FACTS.get(relative(path), ())
    with run_blocks(runnable, tmp_path) as run:
        for fact in facts:
            if fact.where == "servers":
                assert _wait_for_text(run.servers.logs, fact.text), \
                    f"{fact.text!r} not in the servers' output:\n{run.servers.logs()}"
            elif fact.where == "output":
                assert fact.text in run.output, run.output
            else:
                target = run.directory / fact.where
                assert target.is_file(), f"{fact.where} missing after the blocks"
                assert fact.text in target.read_text(encoding="utf-8", errors="replace")


def test_the_walk_through_and_the_hardening_quick_start_are_run() -> None:
    """The user's first commands are among those run, with the facts checked."""
    assert {"README.md", "docs/zenoh-hardening.md", "docs/gateway.md"} <= {
        relative(p) for p in RUN_FILES}
    assert set(FACTS) <= {relative(p) for p in RUN_FILES}
    (walk,) = [b for b in blocks(ROOT / "README.md") if "$S keys init-authority" in b.text]
    assert walk.not_run is None
    assert "$S pub" in walk.text
    assert "$S router" in walk.text


def test_every_not_run_marker_has_a_reason_and_a_block() -> None:
    for path in DOCS:
        lines = path.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            if line.strip().startswith("<!-- not run"):
                where = f"{relative(path)}:{i + 1}"
                m = NOT_RUN.match(line.strip())
                assert m is not None, f"{where}: {line}"
                assert m["reason"], f"{where}: no reason"
                assert lines[i + 1:i + 2] == ["```sh"], \
                    f"{where}: a not-run marker must sit just above a sh block"


def test_not_yet_lists_only_files_with_sh_blocks() -> None:
    for name, why in NOT_YET.items():
        assert why
        assert any(b.not_run is None for b in blocks(ROOT / name)), \
            f"{name} has no runnable sh block left: remove it from NOT_YET"


# --- the harness can fail -------------------------------------------------------------


def fake_doc(tmp_path: Path, body: str) -> list[Block]:
    doc = tmp_path / "doc.md"
    doc.write_text(f"# t\n\n```sh\n{body}```\n", encoding="utf-8")
    return blocks(doc)


def test_a_failing_command_fails_its_block(tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="exit 1"), \
            run_blocks(fake_doc(tmp_path, "true\nfalse\ntrue\n"), tmp_path / "run"):
        pass


def test_a_server_that_exits_before_it_is_ready_fails(tmp_path: Path) -> None:
    with pytest.raises(AssertionError, match="exited before it was ready"), \
            run_blocks(fake_doc(tmp_path, "sh -c 'echo oops; exit 3' &\n"), tmp_path / "run"):
        pass


def test_a_server_is_waited_for_then_stopped_by_its_pid(tmp_path: Path) -> None:
    body = ("sh -c 'echo listening; exec sleep 600' &   # a comment & more\n"
            "cat > note.txt <<'EOF'\nnot a server &\nEOF\n")
    with run_blocks(fake_doc(tmp_path, body), tmp_path / "run") as run:
        ((pid, _),) = run.servers.entries()
        assert _alive(pid)
        assert (run.directory / "note.txt").read_text(encoding="utf-8") == "not a server &\n"
    assert not _alive(pid)


def test_a_server_that_dies_during_its_block_fails(tmp_path: Path) -> None:
    body = "sh -c 'echo ready; exec sleep 0.2' &\nwait $!\n"  # gone before the block ends
    with pytest.raises(AssertionError, match="exited before the end of its block"), \
            run_blocks(fake_doc(tmp_path, body), tmp_path / "run"):
        pass
