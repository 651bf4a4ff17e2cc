"""The README's Python example runs as written."""

from __future__ import annotations

import re

from conftest import ROOT


def test_readme_python_example_runs() -> None:
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Python") :]
    code = re.search(r"```python\n(.*?)```", section, re.S)
    assert code is not None
    assert len(code.group(1).strip().splitlines()) <= 11
    namespace: dict = {}
    exec(compile(code.group(1), "README.md", "exec"), namespace)
    sim = namespace["sim"]
    assert sim.steps == 25
    assert namespace["ds"].sizes == {"time": 26, "particle": 1, "component": 3}
