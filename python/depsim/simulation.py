"""The coupled simulation driven from Python: step, run with a progress bar, the particle
state as NumPy arrays, the trajectories as an xarray Dataset or a pandas DataFrame."""

from __future__ import annotations

import json
import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _depsim
from .scenario import Scenario, as_scenario

if TYPE_CHECKING:
    import pandas
    import xarray

__all__ = ["ParticleState", "Simulation"]

@dataclass(frozen=True)
class ParticleState:
    """The particles after the last step, one row per particle id (the scenario's in its
    order, then those a through-flow's ``[[injections]]`` bring, in the order they enter), SI
    units. The rows of a particle not in the box (one still to enter, one that left through
    the outlet) are NaN; ``present`` says which are in it."""

    positions: np.ndarray
    """Centres, (N, 3), m."""
    velocities: np.ndarray
    """Velocities, (N, 3), m/s."""
    angular_velocities: np.ndarray
    """Angular velocities, (N, 3), rad/s."""
    forces: np.ndarray
    """The force applied in the last step (electric + external), (N, 3), N (zero before the
    first step)."""
    torques: np.ndarray
    """The torque applied in the last step (electric + external), (N, 3), N m."""
    radii: np.ndarray
    """Radii, (N,), m (NaN for an injected particle still to enter)."""
    present: np.ndarray
    """Whether each particle is in the box, (N,) booleans."""


class Simulation:
    """A coupled simulation of a scenario: the flow, the rigid particles and the electric
    force on each (the library's ``Simulation``; ``depsim run`` loops over the same steps, so
    a run stepped from here is ``depsim run``'s bit for bit).

    ``scenario`` is a :class:`Scenario`, a dict of the file's keys or the path of a TOML file;
    ``force`` (``"mst"``, ``"pd"`` or ``"none"``), when given, replaces ``solver.force`` as
    ``depsim run --force`` does. Each step runs with the GIL released; Ctrl-C (a
    KeyboardInterrupt) stops at the end of the step in progress and leaves the simulation at
    that step, ready to step on.
    """

    def __init__(
        self,
        scenario: Scenario | Mapping[str, Any] | str | os.PathLike[str],
        force: str | None = None,
    ) -> None:
        sc = as_scenario(scenario).copy()
        if force is not None:
            sc.solver.force = force
        for w in sc.warnings():
            warnings.warn(w, stacklevel=2)
        self._scenario = sc
        self._sim = _depsim.Simulation(sc._data)

    @property
    def scenario(self) -> Scenario:
        """A copy of the scenario being simulated (with ``force`` applied)."""
        return self._scenario.copy()

    @property
    def time(self) -> float:
        """The simulated time, s."""
        return self._sim.time

    @property
    def steps(self) -> int:
        """The steps taken."""
        return self._sim.steps

    @property
    def dt(self) -> float:
        """The time step, s."""
        return float(self._scenario.time.dt)

    @property
    def particles(self) -> ParticleState:
        """The particles' state after the last step (copies, SI units)."""
        s = self._sim
        return ParticleState(
            positions=s.positions(),
            velocities=s.velocities(),
            angular_velocities=s.angular_velocities(),
            forces=s.forces(),
            torques=s.torques(),
            radii=s.radii(),
            present=s.present(),
        )

    def step(self, n: int = 1) -> None:
        """Takes ``n`` time steps (raises :class:`depsim.SimulationError` if one fails)."""
        self._sim.advance(int(n))

    def steps_until(self, until: float) -> int:
        """The steps from now to the time ``until`` (s), to the nearest step."""
        return max(0, round(until / self.dt) - self.steps)

    def run(
        self,
        until: float | None = None,
        *,
        steps: int | None = None,
        progress: bool = False,
    ) -> Simulation:
        """Steps to the time ``until`` (s; default the scenario's ``time.end``) or ``steps``
        steps more; ``progress=True`` shows a tqdm bar (a widget in Jupyter). Ctrl-C stops
        after the step in progress (KeyboardInterrupt) with the state of that step. Returns
        the simulation."""
        if steps is not None and until is not None:
            raise ValueError("give until (s) or steps, not both")
        if steps is None:
            end = float(self._scenario.time.end) if until is None else float(until)
            steps = self.steps_until(end)
        if steps < 0:
            raise ValueError(f"steps = {steps}: must be >= 0")
        if not progress:
            self._sim.advance(steps)
            return self
        from tqdm.auto import tqdm

        with tqdm(total=steps, unit="step", desc="depsim") as bar:

            def tick(step: int, time: float) -> None:
                bar.set_postfix_str(f"t = {time:.4e} s", refresh=False)
                bar.update(1)

            self._sim.advance(steps, tick)
        return self

    def fates(self) -> list[str]:
        """Where each particle ended (or is), by id: an electrode edge, a wall, the centre, at
        rest elsewhere, still moving, left through the outlet (summary.json's words); "not
        entered yet" for an injected particle still to come."""
        return self._sim.fates()

    def statistics(self) -> dict[str, Any]:
        """Seconds per phase, iteration counts, the MST's resolution, the closest approach
        (summary.json's ``phases``, ``iterations``, ``mst_resolution`` numbers)."""
        return json.loads(self._sim.statistics_json())

    def write_vtu(self, path: str | os.PathLike[str]) -> None:
        """Writes the velocity [m/s] and pressure [Pa] at the mesh nodes as a .vtu file for
        ParaView (what ``depsim run`` writes as flow_NNNNNN.vtu)."""
        self._sim.write_vtu(os.fspath(path))

    def record(self) -> tuple[np.ndarray, np.ndarray]:
        """The state after every step: times (T,) in s and (T, N, 12) with the columns
        x, y, z, u, v, w, wx, wy, wz, fx, fy, fz (trajectories.csv's, SI units), by particle
        id; NaN while a particle is not in the box."""
        return self._sim.record_arrays()

    def trajectories(self) -> xarray.Dataset:
        """The trajectories as an ``xarray.Dataset``: ``position`` (m), ``velocity`` (m/s),
        ``angular_velocity`` (rad/s) and ``force`` (N, the applied electric + external force)
        over the dims ``time`` (s), ``particle`` and ``component`` (x, y, z); the scenario's
        TOML in ``attrs["scenario"]``."""
        from .results import trajectory_dataset

        t, rows = self.record()
        return trajectory_dataset(
            t, rows, self._scenario, source="depsim.Simulation", radii=self._sim.radii()
        )

    def to_pandas(self) -> pandas.DataFrame:
        """The trajectories as trajectories.csv's table: one row per time and particle in the
        box (MultiIndex ``time``, ``particle``), columns x, y, z, u, v, w, wx, wy, wz, fx, fy,
        fz."""
        from .results import to_pandas

        return to_pandas(self.trajectories())

    def __repr__(self) -> str:
        return (
            f"<depsim.Simulation {self._scenario.title!r}: step {self.steps}, "
            f"t = {self.time:.4e} s, {int(self.particles.present.sum())} particles in the box>"
        )
