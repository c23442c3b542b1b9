"""The shell blocks of README.md and docs/ that a user would run, run as written.

A block is marked by the line ``<!-- runs -->`` right before its ```` ```sh ```` fence (an
HTML comment: GitHub shows nothing), or ``<!-- runs, prints: TEXT -->`` when succeeding is
not enough and its output must show TEXT. Blocks that need hardware, root, the network or
minutes stay unmarked. For each file, the harness:

* runs its marked blocks in order, in one fresh temporary folder, with this installation's
  ``idcmmd`` first on ``PATH``; each stretch of a block runs under ``bash -e -o pipefail``,
  so every command must succeed;
* rewrites each default port written in a block (``7447``, Zenoh's) to a free loopback
  port chosen for that file, everywhere in the block, heredoc contents included. The docs
  show the defaults; rewriting them is the one change made to what is written, and it keeps
  a run off any daemon the developer has on the defaults. A block whose Zenoh command
  relies on the default endpoint without writing it could not be moved, so it is refused;
* starts a long-running command (``idcmmd run``, ``idcmmd router``; the lines a user
  types into a terminal of its own) in the background, waits for its ready line, goes
  on with the next line, and stops it with SIGTERM after the file's last block, when it
  must exit with status 0.

Any other long-running command in a marked block is an error of the doc: give it
``--seconds`` or ``--count`` there.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from daemon_helpers import free_port

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
MARKER = re.compile(r"^<!-- runs(?:, prints: (?P<prints>.+?))? -->$")
DEFAULT_PORTS = ("7447",)
#: The background commands, and the text each prints once it serves.
SERVICES = {"run": "publishing idcmm/", "router": "zenoh router"}
#: Commands that open Zenoh, so must name an endpoint the harness can move.
ZENOH_COMMANDS = ("run", "router", "watch", "capture", "igtl", "ros2", "frame", "probe")
#: Seconds a segment, and a service's start, may take.
SEGMENT_TIMEOUT_S = 120
READY_TIMEOUT_S = 30


@dataclass(frozen=True)
class Block:
    doc: Path
    line: int  # of the opening fence, 1-based
    text: str
    prints: str | None = None

    def where(self) -> str:
        return f"{self.doc.relative_to(ROOT)}:{self.line}"


def marked_blocks(doc: Path) -> list[Block]:
    """The file's marked ```sh blocks; a marker before anything else is an error."""
    lines = doc.read_text(encoding="utf-8").splitlines()
    blocks = []
    for i, line in enumerate(lines):
        m = MARKER.match(line.strip())
        if m is None:
            bad = line.strip().startswith("<!-- runs")
            assert not bad, f"{doc.relative_to(ROOT)}:{i + 1}: a marker not in the form above"
            continue
        fence = lines[i + 1] if i + 1 < len(lines) else ""
        assert fence.strip() == "```sh", (
            f"{doc.relative_to(ROOT)}:{i + 1}: the marker must stand right before a ```sh fence"
        )
        end = next(j for j in range(i + 2, len(lines)) if lines[j].strip() == "```")
        text = "\n".join(lines[i + 2 : end]) + "\n"
        blocks.append(Block(doc, i + 2, text, m.group("prints")))
    return blocks


def logical_lines(text: str) -> Iterator[tuple[str, bool]]:
    """(text, may_be_a_service) per shell line: continuations joined, and a heredoc kept
    with the line that opens it (never taken for a command)."""
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        chunk = [lines[i]]
        while chunk[-1].endswith("\\") and i + 1 < len(lines):
            i += 1
            chunk.append(lines[i])
        m = re.search(r"<<-?\s*'?(\w+)'?", chunk[-1])
        if m:
            while i + 1 < len(lines):
                i += 1
                chunk.append(lines[i])
                if lines[i].strip() == m.group(1):
                    break
        yield "\n".join(chunk), m is None
        i += 1


def _words(line: str) -> list[str]:
    """An ``idcmmd`` command line's words (comments dropped); [] for any other line."""
    return shlex.split(line, comments=True) if line.lstrip().startswith("idcmmd ") else []


class Folder:
    """One doc's run: its folder, its ports, the services it started."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.ports = {p: str(free_port()) for p in DEFAULT_PORTS}
        self.env = {
            **os.environ,
            "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
        }
        self.env.pop("NOTIFY_SOCKET", None)
        self.services: list[tuple[str, subprocess.Popen, Path]] = []
        self.output = ""  # of the current block's scripts

    def moved(self, block: Block) -> str:
        text = block.text
        for default, port in self.ports.items():
            text = re.sub(rf"(?<!\d){default}(?!\d)", port, text)
        return text

    def script(self, text: str, block: Block) -> None:
        if not text.strip():
            return
        r = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", text], cwd=self.path,
                           env=self.env, capture_output=True, text=True,
                           timeout=SEGMENT_TIMEOUT_S)  # fmt: skip
        assert r.returncode == 0, (
            f"{block.where()}: exit {r.returncode} from\n{text}\n"
            f"--- stdout\n{r.stdout[-3000:]}\n--- stderr\n{r.stderr[-3000:]}"
        )
        self.output += r.stdout + r.stderr

    def start(self, line: str, block: Block) -> None:
        name = _words(line)[1]
        log = self.path / f".service-{len(self.services)}.log"
        with log.open("w") as out:
            proc = subprocess.Popen(["bash", "-c", f"exec {line}"], cwd=self.path, env=self.env,
                                    stdout=out, stderr=subprocess.STDOUT)  # fmt: skip
        self.services.append((line, proc, log))
        deadline = time.monotonic() + READY_TIMEOUT_S
        while SERVICES[name] not in log.read_text():
            assert proc.poll() is None, f"{block.where()}: `{line}` exited:\n{log.read_text()}"
            assert time.monotonic() < deadline, f"{block.where()}: `{line}` never became ready"
            time.sleep(0.1)

    def stop_all(self) -> list[str]:
        """SIGTERM each service, last first; what went wrong, if anything."""
        problems = []
        for line, proc, log in reversed(self.services):
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            try:
                rc = proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
                rc = proc.wait()
            if rc != 0:
                problems.append(f"`{line}` exited {rc} after SIGTERM:\n{log.read_text()[-2000:]}")
        self.services.clear()
        return problems

    def run(self, block: Block) -> None:
        self.output = ""
        pending: list[str] = []
        for line, may_serve in logical_lines(self.moved(block)):
            words = _words(line) if may_serve else []
            if words[:1] == ["idcmmd"] and len(words) > 1 and words[1] in SERVICES:
                self.script("\n".join(pending), block)
                pending = []
                self.start(line, block)
            else:
                pending.append(line)
        self.script("\n".join(pending), block)
        if block.prints is not None:
            assert block.prints in self.output, (
                f"{block.where()}: no {block.prints!r} in the output:\n{self.output[-3000:]}"
            )


def _check_movable(block: Block) -> None:
    """A Zenoh command in a marked block must write the endpoint it uses (see the top)."""
    for line, may_serve in logical_lines(block.text):
        words = _words(line) if may_serve else []
        if words[:1] == ["idcmmd"] and len(words) > 1 and words[1] in ZENOH_COMMANDS:
            assert any(p in line for p in DEFAULT_PORTS) or "--zenoh-config" in line, (
                f"{block.where()}: `{line}` uses Zenoh's default endpoint without writing it; "
                "write the endpoint so the test can move it to a free port"
            )


MARKED = {doc: marked_blocks(doc) for doc in DOCS}
RUNNABLE = [doc for doc, blocks in MARKED.items() if blocks]


def test_the_docs_mark_what_a_user_runs():
    """The blocks below exist (a marker that went missing would run nothing)."""
    names = {doc.relative_to(ROOT).as_posix() for doc in RUNNABLE}
    assert {"README.md", "docs/verification.md", "docs/reliability-and-security.md"} <= names


def test_logical_lines_keep_heredocs_and_continuations():
    text = "a \\\n  b\ncat > f <<'EOF'\nidcmmd run x\nEOF\nidcmmd run --emulate  # t1\n"
    assert list(logical_lines(text)) == [
        ("a \\\n  b", True),
        ("cat > f <<'EOF'\nidcmmd run x\nEOF", False),
        ("idcmmd run --emulate  # t1", True),
    ]


@pytest.mark.parametrize("doc", RUNNABLE, ids=lambda d: d.relative_to(ROOT).as_posix())
def test_marked_blocks_run_as_written(doc: Path, tmp_path: Path):
    folder = Folder(tmp_path)
    problems: list[str] = []
    try:
        for block in MARKED[doc]:
            _check_movable(block)
            folder.run(block)
    finally:
        problems = folder.stop_all()
    assert not problems, "\n".join(problems)
