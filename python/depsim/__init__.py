"""depsim: dielectric particles in the non-uniform electric field of a microfluidic device
(dielectrophoresis), from Python.

The numerics are the Rust library's (the extension module ``depsim._depsim``); this package
gives them a Python face:

- :class:`Scenario` (``from_toml``, ``from_dict``, ``to_toml``, attribute access; every edit
  checked, refusals raise :class:`ScenarioError` with the command line's key path);
- :class:`Simulation` (``step``, ``run(until=..., progress=True)``, ``particles``, ``time``,
  ``trajectories()`` as an ``xarray.Dataset``, ``to_pandas()``, ``write_vtu``);
- :func:`field` (``depsim field``: the field at points, the force on every particle),
  :func:`cm` (``depsim cm``: the Clausius-Mossotti spectrum), :func:`load_run` (a
  ``depsim run`` folder as the same Dataset as ``Simulation.trajectories``).

All quantities are SI: m, s, V, N, Hz.
"""

from ._depsim import __version__
from ._errors import ScenarioError, SetupError, SimulationError
from .results import CmSpectrum, FieldResult, cm, field, load_run, to_pandas
from .scenario import Scenario
from .simulation import ParticleState, Simulation

__all__ = [
    "CmSpectrum",
    "FieldResult",
    "ParticleState",
    "ScenarioError",
    "SetupError",
    "Simulation",
    "Scenario",
    "SimulationError",
    "__version__",
    "cm",
    "field",
    "load_run",
    "to_pandas",
]
