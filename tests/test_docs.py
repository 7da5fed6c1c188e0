"""The documents cannot go stale: every command and output block of README.md and docs/tour.md is run here, and the
numbers they print are compared with what the code prints now.

How a block is read (a block not meant to run carries ``<!-- docs-test: skip (why) -->`` on the line before its
fence; the test counts them, so that skipping stays rare):

- ``python``: the statements run in order, one namespace per document (a later block goes on from an earlier
  one).  A statement that is an expression with a comment on its last line is checked against that comment.
- ``console`` (or a bare fence): ``$ command`` lines, each followed by the output it prints (compared line by line:
  every stated line must appear, in order, among the printed ones).
- ``sh``: commands (``\\`` continues a line); a ``# -> ...`` comment after a command (continued by ``#`` lines)
  states part of its JSON answer.

What is compared (the stated tolerance): a stated number agrees with the printed one to the digits it states (within
half a unit of its last digit: ``0.0026`` stands for 0.00258), or within ``max(1e-6, 1e-3 |printed|)``; everything
else exactly.  In a ``# ->`` answer, every ``"key": value`` pair must appear in the printed JSON, the values of
one key in the order stated (a value ending in ``...`` is elided, not compared); in a python comment, the numbers
and quoted strings must appear in the value's ``repr`` in order.  Commands run in a scratch directory holding the
repository's ``examples/``, with the venv's ``bin`` first on PATH and this checkout first on PYTHONPATH; the
service they talk to (``127.0.0.1:8000`` in the text) is a server this test starts on a free port; ``$ID`` is the
``id`` of the previous answer that had one (the controller the reader just created).
"""

from __future__ import annotations

import ast
import json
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
from typing import Any

import httpx
import pytest

from tests.service.support import free_port, start_uvicorn

ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/tour.md")
SKIP = re.compile(r"<!--\s*docs-test:\s*skip\b")
REL, ABS = 1e-3, 1e-6
NUMBER = re.compile(r"(?<![\w.])-?\d+(?:\.\d+)?(?:e[-+]?\d+)?(?![\w.])")


@dataclass(frozen=True)
class Block:
    doc: str
    line: int  # of the opening fence, 1-based
    lang: str
    text: str
    skipped: bool


def blocks(doc: str) -> list[Block]:
    lines = (ROOT / doc).read_text().splitlines()
    out, i = [], 0
    while i < len(lines):
        if lines[i].startswith("```"):
            lang = lines[i][3:].strip()
            j = i + 1
            while not lines[j].startswith("```"):
                j += 1
            skipped = i > 0 and bool(SKIP.search(lines[i - 1]))
            out.append(Block(doc, i + 1, lang, "\n".join(lines[i + 1:j]), skipped))
            i = j
        i += 1
    return out


# ------------------------------------------------------------------ comparison
def close(stated: str, printed: float) -> bool:
    """``stated`` (as written) agrees with ``printed``: to the digits it states (half a unit of its last digit),
    or within the tolerance ``max(ABS, REL |printed|)``."""
    mantissa, _, exponent = stated.lower().partition("e")
    decimals = len(mantissa.partition(".")[2])
    unit = 0.5 * 10.0 ** (int(exponent or 0) - decimals)
    return abs(float(stated) - printed) <= max(ABS, REL * abs(printed), unit * (1 + 1e-9))


@dataclass(frozen=True)
class Num:
    text: str


def tokens(line: str) -> list[str | Num]:
    """A line as words and numbers (numbers compared with the tolerance, words exactly)."""
    out: list[str | Num] = []
    for word in line.split():
        parts = NUMBER.split(word)
        nums = NUMBER.findall(word)
        for k, part in enumerate(parts):
            if part:
                out.append(part)
            if k < len(nums):
                out.append(Num(nums[k]))
    return out


def same_line(stated: str, printed: str) -> bool:
    a, b = tokens(stated), tokens(printed)
    return len(a) == len(b) and all(
        close(x.text, float(y.text)) if isinstance(x, Num) and isinstance(y, Num) else x == y
        for x, y in zip(a, b, strict=True))


def check_output(stated: list[str], printed: list[str], where: str) -> None:
    """Every stated line appears among the printed ones, in order."""
    k = 0
    for line in stated:
        while k < len(printed) and not same_line(line, printed[k]):
            k += 1
        assert k < len(printed), f"{where}: stated line not printed (in order):\n  {line}\nprinted:\n" + \
            "\n".join(printed)
        k += 1


PAIR = re.compile(r'"(\w+)":\s*("(?:[^"\\]|\\.)*"|-?\d+(?:\.\d+)?(?:e[-+]?\d+)?|true|false|null)')


def flat_pairs(doc: Any) -> list[tuple[str, Any]]:
    """(key, scalar) of a JSON document in document order."""
    out: list[tuple[str, Any]] = []

    def walk(x: Any) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                if isinstance(v, dict | list):
                    walk(v)
                else:
                    out.append((k, v))
        elif isinstance(x, list):
            for v in x:
                walk(v)
    walk(doc)
    return out


def check_answer(stated: str, answer: Any, where: str) -> None:
    """Every stated ``"key": value`` is in the answer; pairs with one key in the order stated (the task's ``G``
    before ``M_0``'s)."""
    printed = flat_pairs(answer)
    after: dict[str, int] = {}
    for key, raw in PAIR.findall(stated):
        value = json.loads(raw)
        if isinstance(value, str) and value.endswith("..."):
            continue

        k = after.get(key, 0)
        while k < len(printed) and not _pair_matches(key, raw, value, printed[k]):
            k += 1
        assert k < len(printed), f"{where}: stated \"{key}\": {raw} not in the answer: {answer}"
        after[key] = k + 1


def _pair_matches(key: str, raw: str, value: Any, pair: tuple[str, Any]) -> bool:
    if pair[0] != key:
        return False
    if isinstance(value, int | float) and not isinstance(value, bool) and isinstance(pair[1], int | float):
        return close(raw, float(pair[1]))
    return bool(pair[1] == value)


def check_repr(comment: str, value: Any, where: str) -> None:
    """The numbers and quoted strings of a comment appear in ``repr(value)`` in order."""
    if not re.match(r"\s*([\[{('\"]|-?\d|True|False|None)", comment):
        return  # a comment that says what a line does, not what it prints
    text = repr(value)
    stated = [(m.group(0), m.start()) for m in re.finditer(r"'[^']*'|\"[^\"]*\"|" + NUMBER.pattern, comment)]
    found = [m.group(0) for m in re.finditer(r"'[^']*'|\"[^\"]*\"|" + NUMBER.pattern, text)]
    k = 0
    for s, _ in stated:
        while k < len(found) and not _same_atom(s, found[k]):
            k += 1
        assert k < len(found), f"{where}: {s} of the comment not in {text[:400]}"
        k += 1


def _same_atom(stated: str, printed: str) -> bool:
    if stated[0] in "'\"":
        return printed[0] in "'\"" and stated[1:-1] == printed[1:-1]
    return printed[0] not in "'\"" and close(stated, float(printed))


# ------------------------------------------------------------------ running
@pytest.fixture(scope="module")
def service(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    port = free_port()
    proc = start_uvicorn(port, tmp_path_factory.mktemp("docs-service"))
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            try:
                if httpx.get(base + "/readyz", timeout=5).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        else:
            raise AssertionError("the service did not become ready")
        yield f"127.0.0.1:{port}"
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(30)


class Shell:
    """Runs a document's commands as a reader would, in a scratch directory (see the module docstring)."""

    def __init__(self, tmp: Path, service: str) -> None:
        self.cwd = tmp
        shutil.copytree(ROOT / "examples", tmp / "examples")
        bindir = str(Path(sys.executable).parent)
        os.symlink(bindir, tmp / ".venv-bin")
        (tmp / ".venv").mkdir()
        os.symlink(bindir, tmp / ".venv" / "bin")
        self.env = {**os.environ, "PATH": bindir + os.pathsep + os.environ.get("PATH", ""),
                    "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
                    "COLUMNS": "200"}
        self.service = service
        self.last_id = ""

    def run(self, command: str, where: str) -> str:
        command = command.replace("127.0.0.1:8000", self.service).replace("$ID", self.last_id)
        proc = subprocess.run(["bash", "-o", "pipefail", "-c", command], cwd=self.cwd, env=self.env,
                              capture_output=True, text=True, timeout=900, check=False)
        # ``| head`` closes the pipe early: the writer's exit status is then not the command's failure
        ok = proc.returncode == 0 or ("| head" in command and proc.returncode in (1, 141))
        assert ok, f"{where}: `{command}` exited {proc.returncode}:\n{proc.stderr[-2000:]}"
        return proc.stdout


def sh_commands(text: str) -> list[tuple[str, str]]:
    """(command, stated answer) of an ``sh`` block."""
    out: list[tuple[str, str]] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        cmd = line
        while cmd.endswith("\\"):
            cmd = cmd[:-1] + " " + lines[i].strip()
            i += 1
        cmd = re.sub(r"\s+#[^'\"]*$", "", cmd)  # a trailing comment
        stated = ""
        if i < len(lines) and lines[i].lstrip().startswith("#  ->"):
            parts = [lines[i].split("->", 1)[1]]
            i += 1
            while i < len(lines) and lines[i].lstrip().startswith("#") and "->" not in lines[i]:
                parts.append(lines[i].lstrip()[1:])
                i += 1
            stated = " ".join(parts)
        out.append((cmd, stated))
    return out


def console_commands(text: str) -> list[tuple[str, list[str]]]:
    """(command, stated output lines) of a console block."""
    out: list[tuple[str, list[str]]] = []
    for line in text.splitlines():
        if line.startswith("$ "):
            out.append((re.sub(r"\s+#[^'\"]*$", "", line[2:]).strip(), []))
        elif out and line.strip():
            out[-1][1].append(line)
    return out


def run_python(block: Block, namespace: dict[str, Any]) -> None:
    tree = ast.parse(block.text)
    lines = block.text.splitlines()
    for stmt in tree.body:
        where = f"{block.doc}:{block.line + stmt.lineno}"
        code = compile(ast.Module([stmt], []) if not isinstance(stmt, ast.Expr) else ast.Expression(stmt.value),
                       where, "exec" if not isinstance(stmt, ast.Expr) else "eval")
        if not isinstance(stmt, ast.Expr):
            exec(code, namespace)  # noqa: S102 - the document's own example
            continue
        value = eval(code, namespace)  # noqa: S307
        last = lines[(stmt.end_lineno or stmt.lineno) - 1]
        comment = last.split("#", 1)[1] if "#" in last[stmt.end_col_offset or 0:] else ""
        check_repr(comment, value, where)


def run_doc(doc: str, tmp: Path, service: str) -> tuple[int, int]:
    """Run every block of ``doc``; (blocks run, blocks skipped)."""
    shell = Shell(tmp, service)
    namespace: dict[str, Any] = {}
    ran = skipped = 0
    for b in blocks(doc):
        where = f"{doc}:{b.line}"
        if b.skipped:
            skipped += 1
            continue
        ran += 1
        if b.lang == "python":
            cwd = os.getcwd()
            os.chdir(tmp)
            try:
                run_python(b, namespace)
            finally:
                os.chdir(cwd)
        elif b.lang == "sh":
            for cmd, stated in sh_commands(b.text):
                out = shell.run(cmd, where)
                answer = json.loads(out) if out.strip().startswith(("{", "[")) else None
                if isinstance(answer, dict):
                    problem = isinstance(answer.get("status"), int) and answer["status"] >= 400
                    assert not problem or '"errors"' in stated, f"{where}: `{cmd}` answered a problem: {answer}"
                    shell.last_id = str(answer.get("id") or shell.last_id)
                if stated:
                    assert answer is not None, f"{where}: `{cmd}` printed no JSON: {out[:400]}"
                    check_answer(stated, answer, where)
        elif b.lang in ("", "console"):
            for cmd, stated in console_commands(b.text):
                check_output(stated, shell.run(cmd, where).splitlines(), f"{where}: {cmd}")
        else:
            raise AssertionError(f"{where}: a ```{b.lang} block: run it here or mark it <!-- docs-test: skip -->")
    return ran, skipped


@pytest.mark.slow
@pytest.mark.parametrize("doc", DOCS)
def test_every_block_runs_and_prints_what_it_says(doc: str, tmp_path: Path, service: str) -> None:
    ran, skipped = run_doc(doc, tmp_path, service)
    assert ran >= 3 and skipped <= 1, (ran, skipped)  # skipping stays the exception (README: the installs)


# ------------------------------------------------------------------ the checker itself
def test_the_comparison_catches_a_stale_number() -> None:
    assert same_line("  4    64.780074    17.862157", "  4    64.780074    17.862157")
    assert same_line("T = 4: 23 vertices, error 6.42e-03", "T = 4: 23 vertices, error 6.4231e-03")
    assert not same_line("T = 4: 23 vertices", "T = 4: 24 vertices")
    assert not same_line("G = 64.78", "G = 64.90")
    check_answer('"G": 64.780, "mode": "f2", "id": "31cd..."', {"id": "ab12", "objectives": {"G": 64.7801},
                                                                 "option": {"mode": "f2"}}, "x")
    with pytest.raises(AssertionError):
        check_answer('"G": 64.9', {"G": 64.78}, "x")
    check_answer('"K": 1, "G": 2', {"G": 2, "K": 1}, "x")  # the order of different keys is free
    with pytest.raises(AssertionError):  # one key's values in the order stated: "m0" G after the objectives' G
        check_answer('"G": 2, "G": 1', {"objectives": {"G": 1}, "m0": {"G": 2}}, "x")
    check_repr(" {'G': 64.780, 'I': 17.862}", {"G": 64.78007, "I": 17.86216}, "x")
    with pytest.raises(AssertionError):
        check_repr(" 'N', 'f2', 4", ("N", "f1", 4), "x")
    check_repr(" Monte-Carlo G, I, K with 95% intervals", None, "x")  # a comment that describes is not checked
    assert [c for c, _ in console_commands("$ attnplan solve   # the paper\nmodel x\n")] == ["attnplan solve"]
