#!/usr/bin/env python3
# A snapshot of a `depsim run` (flow_NNNNNN.vtu of a serial run, or flow_NNNNNN.pvtu and its
# pieces of a run on ranks) against a reference run's: the velocity and the pressure at every
# node (matched by position), relative to their maxima, within BOUND (0: bit-identical);
# both summaries completed with the same steps.
# Usage: compare_flow.py REFERENCE_DIR RUN_DIR STEP BOUND (.ci/mpi-test).
import base64, re, struct, sys, os, json
def arrays(path):
    s = open(path).read()
    out = {}
    for m in re.finditer(r'<DataArray type="Float64"( Name="([^"]*)")? format="binary" NumberOfComponents="(\d)">([^<]*)</DataArray>', s):
        name = m.group(2) or "points"
        raw = base64.b64decode(m.group(4).strip())
        n = struct.unpack('<Q', raw[:8])[0] // 8
        vals = struct.unpack('<%dd' % n, raw[8:8 + 8 * n])
        k = int(m.group(3))
        out[name] = [vals[i:i + k] for i in range(0, n, k)]
    return out
def field(files):
    f = {}
    for p in files:
        a = arrays(p)
        for x, u, pr in zip(a["points"], a["velocity [m/s]"], a["pressure [Pa]"]):
            f[tuple(round(c * 1e9) for c in x)] = (u, pr[0])
    return f
def snapshot(d, step):
    vtu = os.path.join(d, "flow_%06d.vtu" % step)
    if os.path.exists(vtu):
        return field([vtu])
    pieces = re.findall(r'Source="([^"]*)"', open(os.path.join(d, "flow_%06d.pvtu" % step)).read())
    return field([os.path.join(d, p) for p in pieces])
serial_dir, mpi_dir, step, bound = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
s = snapshot(serial_dir, step)
m = snapshot(mpi_dir, step)
assert s.keys() == m.keys(), "the pieces do not cover the serial nodes"
umax = max(max(abs(c) for c in v[0]) for v in s.values())
pmax = max(abs(v[1]) for v in s.values())
du = max(max(abs(a - b) for a, b in zip(s[k][0], m[k][0])) for k in s) / umax
dp = max(abs(s[k][1] - m[k][1]) for k in s) / pmax
js, jm = json.load(open(os.path.join(serial_dir, "summary.json"))), json.load(open(os.path.join(mpi_dir, "summary.json")))
flux = (f"; outlet flux {jm['inflow']['outlet_flux']:.9e}, serial {js['inflow']['outlet_flux']:.9e}"
        if js.get("inflow") else "")
print(f"{jm.get('mpi_ranks', 'serial:')} ranks, step {step}: {len(s)} nodes, max |u - u_serial| / max |u| = {du:.3e}, "
      f"max |p - p_serial| / max |p| = {dp:.3e} (bound {bound:.0e}){flux}")
assert du <= bound and dp <= bound, "differs from the serial depsim run"
assert jm["status"] == "completed" and jm["steps"] == js["steps"]
