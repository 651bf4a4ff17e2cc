"""A frequency sweep of a shelled cell in the DEP cage (depsim from Python).

1. The Clausius-Mossotti spectrum of a cell (a cytoplasm in a 5 nm membrane, radius 0.1 mm,
   in a low-conductivity buffer) from ``depsim.cm``: its first crossover f_c, below which the
   cell is repelled by strong fields (nDEP) and above which it is drawn to them (pDEP).
2. Short runs in the cage of ``depsim run``'s default (16x8x16 cells, 30 V RMS) at f_c / 2,
   f_c and 4 f_c.
3. A figure of where the cell goes at each frequency: ``frequency_sweep.png`` (and the
   numbers in ``frequency_sweep.json``).

Each run is the AC problem itself: the buffer's conductivity, the cell's cytoplasm and
membrane, the electrodes at the run's frequency; every step re-solves the complex potential
with the cell where it is and moves it by the time-averaged Maxwell stress.

Run: ``python examples/frequency_sweep.py [--out DIR]`` (about 25 s on 2 cores).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import depsim

CELL = dict(permittivity=60.0, conductivity=0.5, radius=1e-4, shells=[(5e-9, 8.7, 1e-8)])
BUFFER = dict(medium_permittivity=78.0, medium_conductivity=0.01)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("."), help="folder of the figure and json")
    ap.add_argument("--progress", action="store_true", help="progress bars")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)

    spectrum = depsim.cm(**CELL, **BUFFER, fmin=1e2, fmax=1e9, points=400)
    fc = float(spectrum.crossovers[0])
    print(f"crossover of the cell: f_c = {fc:.4e} Hz (K -> {spectrum.dc:+.3f} at DC)")

    base = depsim.Scenario.default("run")
    base.title = "frequency sweep: a shelled cell in the DEP cage"
    base.fluid.permittivity = BUFFER["medium_permittivity"]
    for e in base.electrodes:
        e.voltage = float(np.sign(e.voltage)) * 30.0
    start = np.array(base.particles[0].center)
    centre = np.array(base.domain.size) / 2

    runs = []
    for f in (fc / 2, fc, 4 * fc):
        re_k = float(depsim.cm(**CELL, **BUFFER, fmin=f, fmax=2 * f, points=2).k[0].real)
        # The conducting buffer only at f > 0 (at DC a conducting liquid is refused), so the
        # frequency, the conductivities and the cell go in together.
        d = base.to_dict()
        d["field"]["frequency"] = f
        d["fluid"]["conductivity"] = BUFFER["medium_conductivity"]
        d["particles"][0].update(
            radius=CELL["radius"],
            permittivity=CELL["permittivity"],
            conductivity=CELL["conductivity"],
            shells=[
                dict(thickness=t, permittivity=e, conductivity=s) for t, e, s in CELL["shells"]
            ],
        )
        sc = depsim.Scenario.from_dict(d)
        sim = depsim.Simulation(sc)
        sim.run(progress=args.progress)
        ds = sim.trajectories()
        xyz = ds["position"].sel(particle=0).values
        end = xyz[-1]
        runs.append(
            dict(
                frequency_hz=f,
                re_k=re_k,
                start_m=start.tolist(),
                end_m=end.tolist(),
                moved_m=float(np.linalg.norm(end - start)),
                start_to_centre_m=float(np.linalg.norm(start - centre)),
                end_to_centre_m=float(np.linalg.norm(end - centre)),
                fate=sim.fates()[0],
                path_xz_m=xyz[:, [0, 2]].tolist(),
            )
        )
        r = runs[-1]
        print(
            f"f = {f:.4e} Hz: Re K = {re_k:+.3f}, moved {r['moved_m'] * 1e3:.4f} mm, "
            f"centre distance {r['start_to_centre_m'] * 1e3:.3f} -> {r['end_to_centre_m'] * 1e3:.3f} mm; "
            f"{r['fate']}"
        )

    figure(base, spectrum, fc, runs, args.out / "frequency_sweep.png")
    with open(args.out / "frequency_sweep.json", "w", encoding="utf-8") as fh:
        json.dump({"crossover_hz": fc, "runs": runs}, fh, indent=1)
    print(f"wrote {args.out / 'frequency_sweep.png'} and frequency_sweep.json")


def figure(sc: depsim.Scenario, spectrum: depsim.CmSpectrum, fc: float, runs: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.5))
    a.semilogx(spectrum.f, spectrum.k.real, label="Re K")
    a.semilogx(spectrum.f, spectrum.k.imag, "--", label="Im K")
    a.axhline(0, color="k", lw=0.5)
    a.axvline(fc, color="grey", lw=0.8)
    colours = ["tab:blue", "tab:green", "tab:red"]
    for r, c in zip(runs, colours):
        a.plot(r["frequency_hz"], r["re_k"], "o", color=c)
    a.set(xlabel="frequency f [Hz]", ylabel="K", title=f"shelled cell: f_c = {fc:.3g} Hz")
    a.legend()
    lx, _, lz = sc.domain.size
    for e in sc.electrodes:
        d = e.to_dict()
        if e.wall in ("x-", "x+"):
            x = 0.0 if e.wall == "x-" else lx
            b.plot([x * 1e3] * 2, np.array(d["z"]) * 1e3, lw=6, color="goldenrod")
        else:
            z = 0.0 if e.wall == "z-" else lz
            b.plot(np.array(d["x"]) * 1e3, [z * 1e3] * 2, lw=6, color="slategrey")
    for r, c in zip(runs, colours):
        p = np.array(r["path_xz_m"]) * 1e3
        b.plot(p[:, 0], p[:, 1], color=c, label=f"f = {r['frequency_hz']:.3g} Hz, Re K = {r['re_k']:+.2f}")
        b.add_patch(plt.Circle(p[-1], sc.particles[0].radius * 1e3, fill=False, color=c))
    b.plot(*(np.array(runs[0]["start_m"])[[0, 2]] * 1e3), "k+", ms=10, label="start")
    b.set(xlim=(0, lx * 1e3), ylim=(0, lz * 1e3), aspect="equal", xlabel="x [mm]", ylabel="z [mm]",
          title=f"where the cell goes in {sc.time.end * 1e3:g} ms (y = {sc.domain.size[1] * 5e2:g} mm)")
    b.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
