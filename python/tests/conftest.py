"""Shared fixtures: the `depsim` binary (built by `cargo build --release` before pytest; a
test that needs it fails without it) and small scenarios."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

import depsim

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def depsim_bin() -> Path:
    """The command line the Python results are compared with: DEPSIM_BIN, or release/depsim
    in CARGO_TARGET_DIR (where `cargo build --release` puts it) or in the repository's target/."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    if not target.is_absolute():
        target = ROOT / target
    path = Path(os.environ.get("DEPSIM_BIN", target / "release" / "depsim"))
    assert path.is_file(), (
        f"{path} is missing: build it with `cargo build --release` (./test does) before pytest"
    )
    return path


def cli(binary: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """Runs `depsim ARGS` and returns the finished process (output as text)."""
    return subprocess.run(
        [os.fspath(binary), *args], capture_output=True, text=True, timeout=600, check=False
    )


def cli_json(binary: Path, *args: str) -> dict:
    p = cli(binary, *args)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


@pytest.fixture()
def short_run() -> depsim.Scenario:
    """`depsim run`'s default (the DEP cage, one pDEP particle, 16x8x16 cells) cut to 8
    steps of 0.2 ms."""
    sc = depsim.Scenario.default("run")
    sc.time.end = 8 * sc.time.dt
    sc.output.every = 4
    return sc
