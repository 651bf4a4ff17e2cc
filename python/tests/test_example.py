"""examples/frequency_sweep.py runs as written and its cell does what its Re K says."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from conftest import ROOT


def test_frequency_sweep_example(tmp_path) -> None:
    p = subprocess.run(
        [sys.executable, os.fspath(ROOT / "examples" / "frequency_sweep.py"), "--out", os.fspath(tmp_path)],
        capture_output=True, text=True, timeout=900, check=False,
    )
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "frequency_sweep.png").stat().st_size > 10_000
    out = json.loads((tmp_path / "frequency_sweep.json").read_text())
    low, cross, high = out["runs"]
    assert 1e3 < out["crossover_hz"] < 2e3
    assert low["re_k"] < 0 < high["re_k"]
    assert abs(cross["re_k"]) < 1e-6
    # nDEP: towards the field minimum at the centre of the cage; at the crossover the cell
    # feels no DEP force and stays; pDEP: to the nearest electrode edge.
    assert low["end_to_centre_m"] < 0.5 * low["start_to_centre_m"]
    # (up to the Maxwell stress's discretisation error at 1.6 cells per radius: a few per cent)
    assert cross["moved_m"] < 0.1 * low["moved_m"]
    assert "electrodes[0] lower z edge" in high["fate"]
