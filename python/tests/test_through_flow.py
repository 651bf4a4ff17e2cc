"""A through-flow stepped from Python is `depsim run`'s: particles that leave through the
outlet and enter through `[[injections]]` keep their ids, NaN rows while not in the box."""

from __future__ import annotations

import json

import numpy as np

import depsim
from conftest import ROOT, cli

# The tiny channel of the command line's through-flow test (the first particle leaves
# through x+ within a few steps, the second stays in the channel) with an injection that
# brings a third at t = 2 ms (its later entries wait for room).
INJECTION = """[[injections]]
time = 0.002
period = 0.004
count = 3
[injections.particle]
center = [0.04e-3, 0.1e-3, 0.08e-3]
radius = 0.015e-3
permittivity = 2.0
population = "stream"
[time]"""


def test_a_through_flow_is_depsim_run_row_for_row(depsim_bin, tmp_path) -> None:
    channel = (ROOT / "crates/depsim-cli/tests/data/tiny_channel.toml").read_text()
    path = tmp_path / "channel.toml"
    path.write_text(channel.replace("[time]", INJECTION))
    out = tmp_path / "run"
    p = cli(depsim_bin, "run", str(path), "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())

    sim = depsim.Simulation(path)
    sim.run()
    assert sim.steps == 12
    # Five ids: the two of the scenario, the three of the injection; one entered.
    fates = sim.fates()
    assert len(fates) == 5
    assert fates[0].startswith("left through x+ at t = ")
    assert fates[:3] == [q["fate"] for q in summary["particles"]]
    assert fates[3:] == ["not entered yet"] * 2
    state = sim.particles
    assert state.present.tolist() == [False, True, True, False, False]
    assert np.all(np.isnan(state.positions[[0, 3, 4]]))
    for i in (1, 2):
        assert state.positions[i].tolist() == summary["particles"][i]["center"]
    np.testing.assert_array_equal(state.radii[:3], [0.02e-3, 0.02e-3, 0.015e-3])
    assert np.all(np.isnan(state.radii[3:]))
    # Every step: the rows of the particles in the box, rounded as the csv rounds, are the
    # csv (particle 0's stop before it left, particle 2's start when it entered).
    csv = np.loadtxt(out / "trajectories.csv", delimiter=",", skiprows=1, ndmin=2)
    df = sim.to_pandas()
    ours = np.column_stack(
        [df.index.get_level_values("time"), df.index.get_level_values("particle"), df.to_numpy()]
    )
    assert ours.shape == csv.shape
    rounded = np.vectorize(lambda v: float(f"{v:.9e}"))(ours)
    assert np.array_equal(rounded, csv)
    ids_at_end = set(csv[csv[:, 0] == csv[-1, 0], 1].astype(int).tolist())
    assert ids_at_end == {1, 2}
    # The run folder reads into the same Dataset, NaN where the particle is not in the box.
    ds = sim.trajectories()
    run = depsim.load_run(out)
    assert run.sizes == ds.sizes
    for name in ("position", "velocity", "angular_velocity", "force"):
        np.testing.assert_allclose(run[name].values, ds[name].values, rtol=1e-9, atol=0)
    assert np.isnan(ds["position"].values[-1, 0]).all()
    assert np.isnan(ds["position"].values[0, 2]).all()
