"""The containerised deployment test (scripts/container_test.sh), when a container engine is usable."""

from __future__ import annotations

import os
import shutil
import subprocess

import pytest

from .support import ROOT


def _engine() -> str | None:
    if os.environ.get("CONTAINER_ENGINE"):
        return os.environ["CONTAINER_ENGINE"]
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "info"], capture_output=True, timeout=30).returncode == 0:
        return docker
    return None


@pytest.mark.container
def test_container_deployment() -> None:
    engine = _engine()
    if engine is None:
        pytest.skip("no container engine: set CONTAINER_ENGINE (.ci/run sets it up on CI) or run docker")
    r = subprocess.run(["bash", str(ROOT / "scripts" / "container_test.sh")], cwd=ROOT,
                       env={**os.environ, "CONTAINER_ENGINE": engine}, capture_output=True, text=True,
                       timeout=1800)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
