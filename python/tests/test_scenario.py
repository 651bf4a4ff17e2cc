"""Scenarios: reading, editing, writing; refusals carry the command line's key path and
message."""

from __future__ import annotations

import re

import pytest

import depsim
from conftest import ROOT, cli


def test_from_toml_to_toml_round_trip() -> None:
    sc = depsim.Scenario.from_toml(ROOT / "scenarios" / "cage.toml")
    back = depsim.Scenario.from_toml_str(sc.to_toml())
    assert back == sc
    assert depsim.Scenario.from_dict(sc.to_dict()) == sc
    assert sc.domain.cells == (32, 16, 32)
    assert sc.electrodes[0].wall == "x-"


def test_edit_a_copy() -> None:
    sc = depsim.Scenario.default("field")
    sc2 = sc.copy()
    sc2.field.frequency = 1e6
    sc2.particles[0].center = (4e-4, 2.5e-4, 4e-4)
    assert sc2.field.frequency == 1e6
    assert sc2.particles[0].center == (4e-4, 2.5e-4, 4e-4)
    assert sc.field.frequency == 0.0
    assert sc.particles[0].center != sc2.particles[0].center
    assert "frequency = 1000000.0" in sc2.to_toml()


@pytest.mark.parametrize(
    ("key", "value", "line", "file_line"),
    [
        ("field.frequency", -5.0, r"^frequency = .*$", "frequency = -5.0"),
        ("particles[0].radius", -1e-4, r"^radius = .*$", "radius = -1e-4"),
        ("fluid.viscosty", 1e-3, r"^viscosity = .*$", "viscosity = 1e-3\nviscosty = 1e-3"),
    ],
)
def test_refused_value_names_the_key_as_the_cli(
    depsim_bin, tmp_path, key, value, line, file_line
) -> None:
    sc = depsim.Scenario.default("field")
    before = sc.to_toml()
    section, name = key.rsplit(".", 1)
    target = sc.particles[0] if section == "particles[0]" else getattr(sc, section)
    with pytest.raises(depsim.ScenarioError) as err:
        setattr(target, name, value)
    assert err.value.path == key
    assert str(err.value).startswith(key)
    assert sc.to_toml() == before, "a refused edit leaves the scenario as it was"
    # The same value in a file: the command line says the same line after the file's name.
    text, n = re.subn(line, file_line, before, count=1, flags=re.M)
    assert n == 1
    path = tmp_path / "bad.toml"
    path.write_text(text)
    p = cli(depsim_bin, "field", str(path), "--out", str(tmp_path / "out"))
    assert p.returncode == 2
    assert p.stderr.strip().endswith(": " + err.value.message), p.stderr
    with pytest.raises(depsim.ScenarioError) as from_file:
        depsim.Scenario.from_toml(path)
    assert from_file.value.message == err.value.message
    assert from_file.value.path == key


def test_from_dict_refuses_with_the_key_path() -> None:
    d = depsim.Scenario.default("run").to_dict()
    d["domain"]["cells"] = [16, 8, "many"]
    with pytest.raises(depsim.ScenarioError) as err:
        depsim.Scenario.from_dict(d)
    assert err.value.path.startswith("domain.cells")


def test_force_override_is_checked() -> None:
    with pytest.raises(depsim.ScenarioError) as err:
        depsim.Simulation(depsim.Scenario.default("run"), force="dipole")
    assert err.value.path == "solver.force"


def test_lists_of_sections_grow_and_shrink_checked() -> None:
    sc = depsim.Scenario.default("run")
    assert len(sc.walls) == 0 and len(sc.particles[0].shells) == 0
    sc.particles[0].shells.append({"thickness": 1e-6, "permittivity": 5.0})
    assert sc.particles[0].shells[0].conductivity == 0.0  # the file's default
    with pytest.raises(depsim.ScenarioError) as err:
        sc.particles[0].shells.append({"thickness": 2e-4, "permittivity": 5.0})
    assert err.value.path == "particles[0].shells[1].thickness"
    assert len(sc.particles[0].shells) == 1
    del sc.particles[0].shells[0]
    sc.walls.append({"wall": "z+", "velocity": [1e-3, 0.0, 0.0]})
    back = depsim.Scenario.from_toml_str(sc.to_toml())
    assert back == sc and back.walls[0].wall == "z+" and len(back.particles[0].shells) == 0
