"""Results as NumPy, xarray and pandas: trajectories (of a :class:`Simulation` or of a
``depsim run`` folder), the field and forces of ``depsim field``, the spectrum of
``depsim cm``."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field as _field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from . import _depsim
from .scenario import Scenario, as_scenario

if TYPE_CHECKING:
    import pandas
    import xarray

__all__ = ["CmSpectrum", "FieldResult", "cm", "field", "load_run", "to_pandas", "trajectory_dataset"]

# The particle columns of a record, in trajectories.csv's order after t and id.
COLUMNS = ("x", "y", "z", "u", "v", "w", "wx", "wy", "wz", "fx", "fy", "fz")
_VARIABLES = (
    ("position", slice(0, 3), "m", "particle centre"),
    ("velocity", slice(3, 6), "m/s", "particle velocity"),
    ("angular_velocity", slice(6, 9), "rad/s", "particle angular velocity"),
    ("force", slice(9, 12), "N", "applied force (electric + external) of the step"),
)


def trajectory_dataset(
    t: np.ndarray,
    rows: np.ndarray,
    scenario: Scenario,
    source: str,
    radii: Sequence[float] | np.ndarray | None = None,
) -> xarray.Dataset:
    """The Dataset of a record: times (T,) s and (T, N, 12) columns (trajectories.csv's) by
    particle id, NaN while a particle is not in the box; ``radii`` by id (default: the
    scenario's particles', NaN for the ids after them)."""
    import xarray as xr

    n = rows.shape[1]
    data = {
        name: (
            ("time", "particle", "component"),
            np.ascontiguousarray(rows[:, :, cols]),
            {"units": units, "long_name": long},
        )
        for name, cols, units, long in _VARIABLES
    }
    if radii is None:
        given = [p.radius for p in scenario.particles][:n]
        radii = given + [float("nan")] * (n - len(given))
    return xr.Dataset(
        data,
        coords={
            "time": ("time", np.asarray(t, dtype=float), {"units": "s", "long_name": "time"}),
            "particle": ("particle", np.arange(n)),
            "component": ("component", ["x", "y", "z"]),
            "radius": ("particle", np.asarray(radii, dtype=float), {"units": "m"}),
        },
        attrs={
            "title": scenario.title,
            "force_model": scenario.solver.force,
            "dt": float(scenario.time.dt),
            "scenario": scenario.to_toml(),
            "source": source,
        },
    )


def to_pandas(ds: xarray.Dataset) -> pandas.DataFrame:
    """A trajectory Dataset as trajectories.csv's table: MultiIndex (time, particle), one row
    per time and particle in the box (the NaN rows of the others left out), columns x, y, z,
    u, v, w, wx, wy, wz, fx, fy, fz (SI units)."""
    import pandas as pd

    t = ds["time"].values
    n = ds.sizes["particle"]
    cols = np.concatenate([ds[name].values for name, *_ in _VARIABLES], axis=2)
    index = pd.MultiIndex.from_arrays(
        [np.repeat(t, n), np.tile(np.arange(n), len(t))], names=["time", "particle"]
    )
    df = pd.DataFrame(cols.reshape(len(t) * n, len(COLUMNS)), index=index, columns=list(COLUMNS))
    return df.dropna(how="all")


def load_run(path: str | os.PathLike[str]) -> xarray.Dataset:
    """Reads a ``depsim run`` folder (its trajectories.csv, and the scenario from its
    checkpoint.bin) into the Dataset of :meth:`Simulation.trajectories`. The csv holds ten
    significant digits; ``attrs["status"]`` is summary.json's status where there is one. A
    through-flow's particles have NaN rows while not in the box, and an injected particle's
    ``radius`` is NaN (the csv does not say which template it entered from)."""
    d = Path(path)
    csv = d / "trajectories.csv"
    if not csv.is_file():
        raise FileNotFoundError(f"{d}: no trajectories.csv (not a depsim run folder?)")
    with open(csv, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    if header != ["t", "id", *COLUMNS]:
        raise ValueError(f"{csv}: unexpected header {','.join(header)}")
    table = np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)
    ck = d / "checkpoint.bin"
    if not ck.is_file():
        raise FileNotFoundError(f"{d}: no checkpoint.bin, which holds the run's scenario")
    data = _depsim.checkpoint_scenario(os.fspath(ck))
    sc = Scenario(data)
    # Every particle the run can hold, by id (as Simulation's record): the scenario's and
    # every injection's entries.
    n = len(data.get("particles", [])) + sum(j["count"] for j in data.get("injections", []))
    ids = table[:, 1].astype(int)
    # One row per time and particle in the box (a through-flow's particles enter and leave):
    # the record by id, NaN where a particle has no row.
    t, at = np.unique(table[:, 0], return_inverse=True)
    rows = np.full((len(t), n, len(COLUMNS)), np.nan)
    if (
        len(table) == 0
        or np.any(ids < 0)
        or np.any(ids >= n)
        or len(set(zip(at.tolist(), ids.tolist()))) != len(table)
    ):
        raise ValueError(f"{csv}: rows are not at most one per particle of the run per time")
    rows[at, ids] = table[:, 2:]
    ds = trajectory_dataset(t, rows, sc, source=os.fspath(d))
    summary = d / "summary.json"
    if summary.is_file():
        with open(summary, encoding="utf-8") as f:
            ds.attrs["status"] = json.load(f).get("status", "")
    return ds


@dataclass(frozen=True)
class FieldResult:
    """The field at the probe points and the forces on the particles (``depsim field``),
    SI units; AC fields are RMS phasors (``phi_im``, ``E_im`` their imaginary parts)."""

    points: np.ndarray
    """Probe points, (P, 3), m."""
    phi: np.ndarray
    """Potential, (P,), V."""
    E: np.ndarray
    """Electric field, (P, 3), V/m."""
    abs_E: np.ndarray
    """|E| (sqrt(E . E*) for AC), (P,), V/m."""
    grad_E2: np.ndarray
    """grad |E|^2, (P, 3), V^2/m^3."""
    phi_im: np.ndarray | None
    """Imaginary part of the potential (AC), (P,), V."""
    E_im: np.ndarray | None
    """Imaginary part of E (AC), (P, 3), V/m."""
    force_mst: np.ndarray
    """Maxwell-stress force with the particles present, (N, 3), N."""
    torque_mst: np.ndarray
    """Maxwell-stress torque, (N, 3), N m."""
    force_pd: np.ndarray
    """Point-dipole force (DEP + pair), (N, 3), N."""
    force_pd_dep: np.ndarray
    """Point-dipole DEP part, (N, 3), N."""
    force_pd_pair: np.ndarray
    """Point-dipole pair part, (N, 3), N."""
    torque_pd: np.ndarray
    """Point-dipole torque, (N, 3), N m."""
    warnings: list[list[str]]
    """Per particle, where its MST force is outside the validated range."""
    particles: list[dict[str, Any]] = _field(repr=False)
    """Per particle everything field.json says of it (shell, clearance, PD validity, nearest)."""
    solve: dict[str, Any] = _field(repr=False)
    """The solve: dofs, iterations, residual, method, mst_method."""


def field(
    scenario: Scenario | Mapping[str, Any] | str | os.PathLike[str],
    probes: Sequence[Sequence[float]] | np.ndarray = (),
) -> FieldResult:
    """Solves the potential of ``scenario`` with its particles at their initial positions
    (what ``depsim field`` does) and returns the field at ``probes`` ((P, 3) points in m,
    inside the box) and the force on every particle, exactly the numbers of field.json."""
    sc = as_scenario(scenario)
    pts = np.asarray(probes, dtype=float).reshape(-1, 3)
    out = json.loads(_depsim.field_json(sc._data, pts.tolist()))
    pr, parts = out["probes"], out["particles"]

    def arr(items: list[dict[str, Any]], key: str, shape: tuple[int, ...]) -> np.ndarray:
        return np.array([x[key] for x in items], dtype=float).reshape(shape)

    p, n = len(pr), len(parts)
    complex_field = bool(pr) and "phi_im" in pr[0]
    return FieldResult(
        points=arr(pr, "point", (p, 3)),
        phi=arr(pr, "phi", (p,)),
        E=arr(pr, "E", (p, 3)),
        abs_E=arr(pr, "abs_e", (p,)),
        grad_E2=arr(pr, "grad_e2", (p, 3)),
        phi_im=arr(pr, "phi_im", (p,)) if complex_field else None,
        E_im=arr(pr, "E_im", (p, 3)) if complex_field else None,
        force_mst=arr(parts, "force_mst", (n, 3)),
        torque_mst=arr(parts, "torque_mst", (n, 3)),
        force_pd=arr(parts, "force_pd", (n, 3)),
        force_pd_dep=arr(parts, "force_pd_dep", (n, 3)),
        force_pd_pair=arr(parts, "force_pd_pair", (n, 3)),
        torque_pd=arr(parts, "torque_pd", (n, 3)),
        warnings=[x["warnings"] for x in parts],
        particles=parts,
        solve=out["solve"],
    )


@dataclass(frozen=True)
class CmSpectrum:
    """The Clausius-Mossotti factor K(f) of a sphere in a liquid (``depsim cm``)."""

    f: np.ndarray
    """Frequencies, log-spaced, Hz."""
    k: np.ndarray
    """K(f), complex; Re K is the paper's beta (> 0 pDEP, < 0 nDEP)."""
    dc: float
    """Re K at f -> 0."""
    high_frequency: float
    """K at f -> infinity."""
    crossovers: np.ndarray
    """The frequencies in the range where Re K changes sign, Hz."""
    closed_form_crossover: float | None
    """The closed-form crossover of a homogeneous sphere (None with shells or outside)."""
    particle: dict[str, Any] = _field(repr=False)
    """The sphere: radius (m), core permittivity and conductivity (S/m), shells."""
    medium: dict[str, Any] = _field(repr=False)
    """The liquid: permittivity, conductivity (S/m)."""

    def to_xarray(self) -> xarray.Dataset:
        """Re K and Im K over the dim ``f`` (Hz), the limits and crossovers in attrs."""
        import xarray as xr

        return xr.Dataset(
            {"re_k": ("f", self.k.real), "im_k": ("f", self.k.imag)},
            coords={"f": ("f", self.f, {"units": "Hz"})},
            attrs={
                "dc": self.dc,
                "high_frequency": self.high_frequency,
                "crossovers_hz": self.crossovers,
            },
        )


def cm(
    scenario: Scenario | Mapping[str, Any] | str | os.PathLike[str] | None = None,
    particle: int = 0,
    *,
    permittivity: float | None = None,
    conductivity: float = 0.0,
    radius: float | None = None,
    shells: Sequence[tuple[float, float, float] | tuple[float, float]] = (),
    medium_permittivity: float | None = None,
    medium_conductivity: float | None = None,
    fmin: float = 1e2,
    fmax: float = 1e10,
    points: int = 400,
) -> CmSpectrum:
    """The Clausius-Mossotti spectrum K(f) of a particle, with the options of ``depsim cm``:
    particle ``particle`` of ``scenario`` in its liquid, or the sphere given by
    ``permittivity`` (relative), ``conductivity`` (S/m), ``radius`` (m) and ``shells``
    ((thickness m, permittivity, conductivity S/m), outermost first); the liquid's
    ``medium_permittivity`` and ``medium_conductivity`` replace the scenario's (default
    without a scenario: 1 and 0). ``points`` frequencies log-spaced from ``fmin`` to
    ``fmax`` (Hz)."""
    if permittivity is None and (radius is not None or shells):
        raise ValueError("radius and shells describe a given particle and need permittivity")
    if shells and radius is None:
        raise ValueError("shells need radius (m): their effect depends on thickness / radius")
    data = None if scenario is None else as_scenario(scenario)._data
    if data is None and permittivity is None:
        raise ValueError("give a scenario (and particle) or the particle's permittivity")
    medium = None
    if medium_permittivity is not None or medium_conductivity is not None or permittivity is not None:
        fl = data["fluid"] if data is not None else {"permittivity": 1.0, "conductivity": 0.0}
        medium = (
            float(fl["permittivity"] if medium_permittivity is None else medium_permittivity),
            float(fl["conductivity"] if medium_conductivity is None else medium_conductivity),
        )
    core = None if permittivity is None else (float(permittivity), float(conductivity))
    sh = [(float(s[0]), float(s[1]), float(s[2]) if len(s) > 2 else 0.0) for s in shells]
    out = json.loads(
        _depsim.cm_json(
            data if core is None else None,
            int(particle),
            core,
            None if radius is None else float(radius),
            sh,
            medium,
            float(fmin),
            float(fmax),
            int(points),
        )
    )
    return CmSpectrum(
        f=np.array(out["f"], dtype=float),
        k=np.array(out["re_k"], dtype=float) + 1j * np.array(out["im_k"], dtype=float),
        dc=out["limits"]["dc"],
        high_frequency=out["limits"]["high_frequency"],
        crossovers=np.array(out["crossovers_hz"], dtype=float),
        closed_form_crossover=out["closed_form_crossover_hz"],
        particle=out["particle"],
        medium=out["medium"],
    )
