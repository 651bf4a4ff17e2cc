"""depsim.field and depsim.cm give the command line's numbers to the last digit."""

from __future__ import annotations

import numpy as np

import depsim
from conftest import ROOT, cli_json

PROBES = [(5e-4, 2.5e-4, 5e-4), (2.6e-4, 2.5e-4, 2.4e-4), (1e-4, 1e-4, 9e-4)]


def test_field_probes_and_forces_equal_the_cli_json(depsim_bin, tmp_path) -> None:
    # The cage of the paper's figure 8 on 16x8x16 cells with two particles: the MST on
    # refined patches and the point dipole with its pair term.
    sc = depsim.Scenario.from_toml(ROOT / "scenarios" / "cage.toml")
    sc.domain.cells = (16, 8, 16)
    sc.particles.append(
        {"center": [6.5e-4, 2.5e-4, 6.0e-4], "radius": 5e-5, "permittivity": 1.5}
    )
    path = tmp_path / "two.toml"
    path.write_text(sc.to_toml())
    args = ["field", str(path), "--json", "--out", str(tmp_path / "out")]
    for p in PROBES:
        args += ["--probe", ",".join(repr(x) for x in p)]
    ref = cli_json(depsim_bin, *args)

    r = depsim.field(sc, PROBES)
    for i, want in enumerate(ref["probes"]):
        assert r.points[i].tolist() == want["point"]
        assert r.phi[i] == want["phi"]
        assert r.E[i].tolist() == want["E"]
        assert r.abs_E[i] == want["abs_e"]
        assert r.grad_E2[i].tolist() == want["grad_e2"]
    assert len(ref["particles"]) == 2
    for i, want in enumerate(ref["particles"]):
        for key in ("force_mst", "torque_mst", "force_pd", "force_pd_dep", "force_pd_pair", "torque_pd"):
            assert getattr(r, key)[i].tolist() == want[key], key
        assert r.warnings[i] == want["warnings"]
        assert r.particles[i]["nearest"] == want["nearest"]
    assert np.any(r.force_pd_pair != 0.0)
    assert r.solve["iterations"] == ref["solve"]["iterations"]


def test_cm_of_a_shelled_cell_equals_the_cli_json(depsim_bin, tmp_path) -> None:
    # A cell: cytoplasm in a 5 nm membrane, in a low-conductivity buffer.
    args = dict(permittivity=60.0, conductivity=0.5, radius=5e-6, shells=[(5e-9, 8.7, 1e-8)],
                medium_permittivity=78.0, medium_conductivity=0.01, fmin=1e3, fmax=1e9, points=50)
    ref = cli_json(
        depsim_bin, "cm", "--permittivity", "60", "--conductivity", "0.5", "--radius", "5e-6",
        "--shell", "5e-9,8.7,1e-8", "--medium-permittivity", "78", "--medium-conductivity",
        "0.01", "--fmin", "1e3", "--fmax", "1e9", "--points", "50", "--json",
        "--out", str(tmp_path / "cm"),
    )
    s = depsim.cm(**args)
    assert s.f.tolist() == ref["f"]
    assert s.k.real.tolist() == ref["re_k"]
    assert s.k.imag.tolist() == ref["im_k"]
    assert s.crossovers.tolist() == ref["crossovers_hz"]
    assert len(s.crossovers) == 2
    assert s.dc == ref["limits"]["dc"]
    assert s.high_frequency == ref["limits"]["high_frequency"]


def test_cm_of_a_scenario_particle_has_the_closed_form_crossover() -> None:
    # A homogeneous sphere: Re K = 0 where (eps_p - eps_c) / (sigma_p - sigma_c) ...
    # here the closed form f_c = (1 / 2 pi eps0) sqrt((s_c - s_p)(s_p + 2 s_c) / ((e_p - e_c)(e_p + 2 e_c))).
    sc = depsim.Scenario.default("field")
    sc.fluid.permittivity = 78.0
    sc.fluid.conductivity = 1e-3
    sc.particles[0].permittivity = 2.5
    sc.particles[0].conductivity = 1e-2
    s = depsim.cm(sc, fmin=1e3, fmax=1e9)
    eps0 = 8.8541878128e-12
    ep, ec, sp, scond = 2.5, 78.0, 1e-2, 1e-3
    fc = np.sqrt((scond - sp) * (sp + 2 * scond) / ((ep - ec) * (ep + 2 * ec))) / (2 * np.pi * eps0)
    assert len(s.crossovers) == 1
    assert abs(s.crossovers[0] / fc - 1) < 1e-6
    assert abs(s.closed_form_crossover / fc - 1) < 1e-9
