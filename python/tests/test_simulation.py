"""A run stepped from Python is `depsim run`'s bit for bit; the GIL is released while
stepping; Ctrl-C leaves a simulation that steps on as if it had not been interrupted."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

import depsim
from conftest import cli


def test_short_run_is_depsim_run_bit_for_bit(depsim_bin, tmp_path, short_run) -> None:
    path = tmp_path / "short.toml"
    path.write_text(short_run.to_toml())
    out = tmp_path / "run"
    p = cli(depsim_bin, "run", str(path), "--out", str(out), "--quiet")
    assert p.returncode == 0, p.stderr

    sim = depsim.Simulation(short_run)
    sim.run(progress=True)
    assert sim.steps == 8
    # The final state: summary.json's numbers are the shortest decimal that reads back to
    # the same double, so equality is bit equality.
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed"
    state = sim.particles
    for i, want in enumerate(summary["particles"]):
        assert state.positions[i].tolist() == want["center"]
        assert state.velocities[i].tolist() == want["velocity"]
        assert state.angular_velocities[i].tolist() == want["omega"]
    assert sim.fates() == [q["fate"] for q in summary["particles"]]
    # Every step: trajectories.csv has ten digits; the record, rounded as the csv rounds,
    # is the csv.
    csv = np.loadtxt(out / "trajectories.csv", delimiter=",", skiprows=1, ndmin=2)
    df = sim.to_pandas()
    ours = np.column_stack([df.index.get_level_values("time"), df.index.get_level_values("particle"), df.to_numpy()])
    assert ours.shape == csv.shape == (9, 14)
    rounded = np.vectorize(lambda v: float(f"{v:.9e}"))(ours)
    assert np.array_equal(rounded, csv)
    # The run folder reads into the same Dataset.
    ds = sim.trajectories()
    run = depsim.load_run(out)
    assert run.attrs["scenario"] == ds.attrs["scenario"]
    assert run.attrs["status"] == "completed"
    for name in ("position", "velocity", "angular_velocity", "force"):
        assert run[name].dims == ("time", "particle", "component")
        assert run[name].attrs["units"] == ds[name].attrs["units"]
        np.testing.assert_allclose(run[name].values, ds[name].values, rtol=1e-9, atol=0)
    assert np.any(ds["force"].values[1:] != 0.0)
    # The flow snapshot as depsim run writes it at step 8.
    sim.write_vtu(tmp_path / "flow.vtu")
    assert (tmp_path / "flow.vtu").read_bytes() == (out / "flow_000008.vtu").read_bytes()


def test_gil_is_released_while_stepping(short_run) -> None:
    sim = depsim.Simulation(short_run)
    ticks: list[float] = []
    stop = threading.Event()

    def count() -> None:
        while not stop.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    t = threading.Thread(target=count)
    t.start()
    try:
        t0 = time.perf_counter()
        sim.step(2)
        t1 = time.perf_counter()
    finally:
        stop.set()
        t.join()
    inside = [x for x in ticks if t0 + 0.01 < x < t1 - 0.01]
    # A thread that only ran between steps would tick a few times; released, it ticks
    # about every millisecond of the steps.
    assert t1 - t0 > 0.05
    assert len(inside) > 0.3 * (t1 - t0 - 0.02) / 0.001


def test_ctrl_c_stops_at_a_step_boundary_and_the_simulation_steps_on(short_run) -> None:
    sc = short_run.copy()
    sc.time.end = 40 * sc.time.dt
    sim = depsim.Simulation(sc)
    sim.step()  # the first step is the slowest (cold solves)
    # Python's own SIGINT handler, as in a terminal or a notebook: a process started in the
    # background of a non-interactive shell inherits SIGINT ignored, and Python then keeps it so.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    timer = threading.Timer(0.5, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            sim.run()
    finally:
        timer.join()
        signal.signal(signal.SIGINT, previous)
    k = sim.steps
    assert 1 < k < 40
    assert sim.time == pytest.approx(k * sc.time.dt, rel=1e-12)
    t, rows = sim.record()
    assert len(t) == k + 1
    sim.step(2)
    # The same steps without the interrupt.
    ref = depsim.Simulation(sc)
    ref.step(k + 2)
    assert np.array_equal(sim.particles.positions, ref.particles.positions)
    assert np.array_equal(sim.particles.velocities, ref.particles.velocities)
    assert np.array_equal(sim.record()[1], ref.record()[1])


def test_a_failed_step_raises_with_its_phase_and_no_step_follows(short_run) -> None:
    sim = depsim.Simulation(short_run)
    sim.step()
    assert sim._sim._fail_next_potential_solve()
    with pytest.raises(depsim.SimulationError) as err:
        sim.step()
    assert err.value.step == 2
    assert err.value.phase == "potential"
    assert err.value.iterations == 1
    assert len(sim.record()[0]) == 2, "the record ends at the last whole step"
    with pytest.raises(RuntimeError, match="step 2 failed"):
        sim.step()
