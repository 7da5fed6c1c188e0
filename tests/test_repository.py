"""The repository stands alone: its contract, style guide, licence and lock file are inside it, nothing reads
the shared folder beside the clone, every "SPEC §N" reference points at a section of docs/SPEC.md, and the
image's lock keeps matplotlib out."""

from __future__ import annotations

import re
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".py", ".md", ".toml", ".txt", ".json", ".sh", ".cfg", ".yml", ".yaml", ""}


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout
        files = [ROOT / line for line in out.splitlines() if line]
    except (OSError, subprocess.CalledProcessError):  # not a git checkout (e.g. an sdist): walk the tree
        skip = {".git", ".venv", ".venv-lock", "__pycache__", ".pytest_cache", ".mypy_cache", ".ruff_cache",
                ".hypothesis", "build", "dist", "out", "var"}
        files = [p for p in ROOT.rglob("*") if p.is_file() and not skip.intersection(p.relative_to(ROOT).parts)]
    return [p for p in files if p.is_file() and p.suffix in TEXT_SUFFIXES and p.stat().st_size < 2_000_000]


def runtime_requirements() -> list[str]:
    with open(ROOT / "pyproject.toml", "rb") as fh:
        project = tomllib.load(fh)["project"]
    return list(project["dependencies"])


def requirement_name(req: str) -> str:
    return re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0].strip().lower().replace("_", "-")


def test_own_contract_style_and_licence() -> None:
    spec = (ROOT / "docs" / "SPEC.md").read_text(encoding="utf-8")
    for n in range(1, 8):
        assert re.search(rf"^## {n}\. ", spec, flags=re.M), f"docs/SPEC.md has no section {n}"
    assert (ROOT / "docs" / "STYLE.md").is_file()
    licence = (ROOT / "LICENSE").read_text(encoding="utf-8")
    assert licence.startswith("MIT License") and "2026 attnplan developers" in licence
    with open(ROOT / "pyproject.toml", "rb") as fh:
        assert tomllib.load(fh)["project"]["license"] == "MIT"


def test_every_spec_reference_names_an_existing_section() -> None:
    sections = set(re.findall(r"^## (\d+)\. ", (ROOT / "docs" / "SPEC.md").read_text(encoding="utf-8"), flags=re.M))
    refs = 0
    for path in tracked_files():
        for n in re.findall(r"SPEC §(\d+)", path.read_text(encoding="utf-8", errors="replace")):
            refs += 1
            assert n in sections, f"{path.relative_to(ROOT)} refers to SPEC §{n}, which docs/SPEC.md does not have"
    assert refs >= 50  # the code leans on the contract; a sweep that finds nothing has looked in the wrong place


def test_nothing_reads_outside_the_repository() -> None:
    """Only .ci/run may use the shared folder beside the clone (CI lays it there for the container engine)."""
    outside = re.escape("..") + "/" + "shared"  # spelt in pieces: this guard must not match itself
    pattern = re.compile(outside + r"|parent\s*/\s*[\"']shared[\"']|[\"']shared[\"']\s*/\s*[\"']oracles")
    offenders = [str(p.relative_to(ROOT)) for p in tracked_files()
                 if p.relative_to(ROOT).as_posix() not in (".ci/run", "tests/test_repository.py")
                 and pattern.search(p.read_text(encoding="utf-8", errors="replace"))]
    assert offenders == [], f"files that reach outside the repository: {offenders}"


def test_lock_pins_every_runtime_dependency_with_hashes_and_no_matplotlib() -> None:
    lock = (ROOT / "requirements" / "runtime.txt").read_text(encoding="utf-8")
    pins = dict(re.findall(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)", lock, flags=re.M))
    names = {k.lower().replace("_", "-") for k in pins}
    for req in runtime_requirements():
        assert requirement_name(req) in names, f"{req} is not pinned in requirements/runtime.txt (run scripts/lock)"
    assert "matplotlib" not in names, "matplotlib belongs in the 'plot' extra, not in the service image"
    blocks = re.split(r"\n(?=[A-Za-z0-9])", lock.split("\n", 2)[-1])
    for block in blocks:
        if "==" in block:
            assert "--hash=sha256:" in block, f"no hash for {block.splitlines()[0]}"


def test_matplotlib_is_the_plot_extra() -> None:
    with open(ROOT / "pyproject.toml", "rb") as fh:
        project = tomllib.load(fh)["project"]
    assert not any(requirement_name(r) == "matplotlib" for r in project["dependencies"])
    assert any(requirement_name(r) == "matplotlib" for r in project["optional-dependencies"]["plot"])
    setup = (ROOT / "scripts" / "setup").read_text(encoding="utf-8")
    assert 'extras="[plot]"' in setup and 'extras="[dev,plot]"' in setup


def test_dockerfile_installs_from_the_lock() -> None:
    docker = (ROOT / "Dockerfile").read_text(encoding="utf-8")
    assert re.search(r"pip install --require-hashes -r requirements/runtime\.txt", docker)
    assert re.search(r"pip install --no-deps\b[^\n]* \.", docker)
    assert "tomllib" not in docker, "the image must not resolve dependency ranges from pyproject.toml"


@pytest.mark.parametrize("script", [".ci/run", "scripts/lock", "scripts/setup", "scripts/test"])
def test_scripts_parse(script: str) -> None:
    subprocess.run(["bash", "-n", str(ROOT / script)], check=True)


def test_ci_says_why_the_container_test_is_skipped(tmp_path: Path) -> None:
    """Run the container branch of .ci/run with the test step replaced, in a copy with no shared folder beside it."""
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert ci.splitlines()[3:5] == ['cd "$(dirname "$0")/.."', "bash scripts/test"], "scripts/test must run first"
    clone = tmp_path / "clone"
    (clone / ".ci").mkdir(parents=True)
    (clone / "scripts").mkdir()
    (clone / ".ci" / "run").write_text(ci, encoding="utf-8")
    (clone / "scripts" / "test").write_text("echo tests-ran\n", encoding="utf-8")
    (clone / "scripts" / "container_test.sh").write_text("echo container-ran\n", encoding="utf-8")
    env = {"PATH": "/usr/bin:/bin"}
    r = subprocess.run(["bash", str(clone / ".ci" / "run")], capture_output=True, text=True, env=env, check=True)
    assert r.stdout.splitlines()[0] == "tests-ran" and "container-ran" not in r.stdout
    assert "container test SKIPPED" in r.stdout and "setup-podman.sh is not there" in r.stdout
    r = subprocess.run(["bash", str(clone / ".ci" / "run")], capture_output=True, text=True, check=True,
                       env={**env, "CONTAINER_ENGINE": "docker"})
    assert "container-ran" in r.stdout
