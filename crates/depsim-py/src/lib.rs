//! `depsim._depsim`: the Python extension module of depsim, a thin layer over the library
//! (`depsim::simulation::Simulation`, `depsim::field_study`, `depsim::dielectric::Spectrum`,
//! the scenario checks). The pure-Python package `depsim` (python/depsim) builds the public
//! API on it: typed classes, xarray and pandas results, progress bars.
//!
//! Scenarios cross the boundary as dicts of the scenario file's form (sections, keys and
//! values as in a TOML file): a dict is converted value by value into a TOML table and
//! checked by `Scenario::from_table`, the path a TOML file takes, so a refused value gives
//! the command line's key path and message (raised as `depsim.ScenarioError`).

use depsim::checkpoint::Checkpoint;
use depsim::dielectric::{Medium, ShelledSphere, Spectrum};
use depsim::scenario::{Scenario, ScenarioError, Shell};
use depsim::simulation::{SetupError, Simulation, StepError};
use numpy::ndarray::{Array1, Array2, Array3};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyArray3};
use pyo3::call::PyCallArgs;
use pyo3::exceptions::{PyRuntimeError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyDict, PyFloat, PyInt, PyList, PyString, PyTuple};
use toml::{Table, Value};

/// The exception class `name` of the pure-Python module `depsim._errors`, called with `args`.
fn python_error<'py>(py: Python<'py>, name: &str, args: impl PyCallArgs<'py>) -> PyErr {
    let made = py
        .import("depsim._errors")
        .and_then(|m| m.getattr(name))
        .and_then(|class| class.call1(args));
    match made {
        Ok(e) => PyErr::from_value(e),
        Err(e) => e,
    }
}

/// `depsim.ScenarioError(message, path, line)`.
fn scenario_error(py: Python<'_>, e: &ScenarioError) -> PyErr {
    python_error(
        py,
        "ScenarioError",
        (e.message.clone(), e.path.clone(), e.line),
    )
}

/// A Python value of a scenario dict as a TOML value; `path` names it in errors.
fn to_toml(v: &Bound<'_, PyAny>, path: &str) -> PyResult<Value> {
    if v.is_instance_of::<PyBool>() {
        return Ok(Value::Boolean(v.extract()?));
    }
    if v.is_instance_of::<PyInt>() {
        return v.extract::<i64>().map(Value::Integer).map_err(|_| {
            PyValueError::new_err(format!("{path} = {v}: an integer beyond 64 bits"))
        });
    }
    if v.is_instance_of::<PyFloat>() {
        return Ok(Value::Float(v.extract()?));
    }
    if let Ok(s) = v.cast::<PyString>() {
        return Ok(Value::String(s.to_str()?.to_string()));
    }
    if let Ok(d) = v.cast::<PyDict>() {
        return to_table(d, path).map(Value::Table);
    }
    if v.is_instance_of::<PyList>() || v.is_instance_of::<PyTuple>() {
        let mut out = Vec::new();
        for (i, x) in v.try_iter()?.enumerate() {
            out.push(to_toml(&x?, &format!("{path}[{i}]"))?);
        }
        return Ok(Value::Array(out));
    }
    Err(PyTypeError::new_err(format!(
        "{path}: a {} is not a scenario value (allowed: bool, int, float, str, list, dict)",
        v.get_type().name()?
    )))
}

/// A scenario dict (string keys) as a TOML table.
fn to_table(d: &Bound<'_, PyDict>, path: &str) -> PyResult<Table> {
    let mut t = Table::new();
    for (k, v) in d.iter() {
        let key: String = k
            .extract()
            .map_err(|_| PyTypeError::new_err(format!("{path}: the key {k} is not a string")))?;
        let p = if path.is_empty() {
            key.clone()
        } else {
            format!("{path}.{key}")
        };
        t.insert(key, to_toml(&v, &p)?);
    }
    Ok(t)
}

/// A TOML value as a Python value.
fn from_toml<'py>(py: Python<'py>, v: &Value) -> PyResult<Bound<'py, PyAny>> {
    Ok(match v {
        Value::String(s) => s.into_pyobject(py)?.into_any(),
        Value::Integer(i) => i.into_pyobject(py)?.into_any(),
        Value::Float(f) => f.into_pyobject(py)?.into_any(),
        Value::Boolean(b) => b.into_pyobject(py)?.to_owned().into_any(),
        Value::Datetime(d) => d.to_string().into_pyobject(py)?.into_any(),
        Value::Array(a) => {
            let l = PyList::empty(py);
            for x in a {
                l.append(from_toml(py, x)?)?;
            }
            l.into_any()
        }
        Value::Table(t) => from_table(py, t)?.into_any(),
    })
}

fn from_table<'py>(py: Python<'py>, t: &Table) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    for (k, v) in t {
        d.set_item(k, from_toml(py, v)?)?;
    }
    Ok(d)
}

/// The checked scenario of a scenario dict.
fn scenario_of(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<Scenario> {
    Scenario::from_table(to_table(d, "")?).map_err(|e| scenario_error(py, &e))
}

/// The scenario as a dict with every value explicit (its file form).
fn dict_of<'py>(py: Python<'py>, sc: &Scenario) -> PyResult<Bound<'py, PyDict>> {
    let t: Table = toml::from_str(&sc.to_toml())
        .map_err(|e| PyRuntimeError::new_err(format!("the scenario's own TOML: {e}")))?;
    from_table(py, &t)
}

/// Parses and checks a scenario given as TOML text; returns its dict with every value
/// explicit. Raises `depsim.ScenarioError` (key path and message) on a refused value.
#[pyfunction]
fn scenario_from_toml<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyDict>> {
    let sc = Scenario::from_toml_str(text).map_err(|e| scenario_error(py, &e))?;
    dict_of(py, &sc)
}

/// Checks a scenario dict; returns it with every value explicit.
#[pyfunction]
fn scenario_check<'py>(py: Python<'py>, d: &Bound<'py, PyDict>) -> PyResult<Bound<'py, PyDict>> {
    let sc = scenario_of(py, d)?;
    dict_of(py, &sc)
}

/// The TOML text of a scenario dict (every value explicit).
#[pyfunction]
fn scenario_to_toml(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<String> {
    Ok(scenario_of(py, d)?.to_toml())
}

/// What the scenario allows but probably does not mean, and the run limits' warnings.
#[pyfunction]
fn scenario_warnings(py: Python<'_>, d: &Bound<'_, PyDict>) -> PyResult<Vec<String>> {
    let sc = scenario_of(py, d)?;
    let mut w = sc.warnings();
    if let Ok(more) = depsim::limits::check_run(&sc) {
        w.extend(more);
    }
    Ok(w)
}

/// The scenario text stored in a run's checkpoint file, as the checked dict.
#[pyfunction]
fn checkpoint_scenario<'py>(py: Python<'py>, path: &str) -> PyResult<Bound<'py, PyDict>> {
    let c = Checkpoint::read(std::path::Path::new(path))
        .map_err(|e| PyValueError::new_err(format!("{path}: {e}")))?;
    let sc =
        Scenario::from_toml_str(&c.header.scenario_toml).map_err(|e| scenario_error(py, &e))?;
    let d = dict_of(py, &sc)?;
    // The force model a run used is the checkpoint's (`--force` may have changed it).
    if let Ok(Some(solver)) = d.get_item("solver") {
        solver.set_item("force", c.header.force.clone())?;
    }
    Ok(d)
}

/// Columns of one particle in a trajectory record: x, y, z, u, v, w, wx, wy, wz, fx, fy, fz
/// (the columns of `depsim run`'s trajectories.csv after t and id).
const COLUMNS: usize = 12;

/// A coupled simulation of a scenario (`depsim::simulation::Simulation`) with the record of
/// every step's particle state.
#[pyclass(module = "depsim._depsim", name = "Simulation")]
struct PySimulation {
    sim: Simulation,
    /// The scenario's TOML text (every value explicit).
    toml: String,
    times: Vec<f64>,
    /// Every particle the run can hold: the scenario's and every `[[injections]]` entry's,
    /// by id (the scenario's first, then the entered ones in the order they enter).
    n_total: usize,
    /// Per record, per particle id, the `COLUMNS` values (NaN while it is not in the box).
    rows: Vec<f64>,
    /// The step that failed: the state is that of a step half done, so no further step is
    /// taken (as `depsim run` writes no checkpoint after a failed step).
    failed: Option<usize>,
}

impl PySimulation {
    fn record(&mut self) {
        let (bodies, applied) = (self.sim.particles(), self.sim.applied());
        self.times.push(self.sim.time());
        let start = self.rows.len();
        self.rows.resize(start + self.n_total * COLUMNS, f64::NAN);
        for (i, (b, &id)) in bodies.iter().zip(self.sim.particle_ids()).enumerate() {
            // The initial record has no applied force yet (as trajectories.csv).
            let f = applied.get(i).map(|w| w.0).unwrap_or([0.0; 3]);
            let row = &mut self.rows[start + id * COLUMNS..start + (id + 1) * COLUMNS];
            for (k, v) in [b.center, b.velocity, b.omega, f]
                .into_iter()
                .flatten()
                .enumerate()
            {
                row[k] = v;
            }
        }
    }

    fn step_error(py: Python<'_>, step: usize, e: StepError) -> PyErr {
        python_error(
            py,
            "SimulationError",
            (step, e.phase, e.iterations, e.residual, e.message),
        )
    }

    /// One step with the GIL released; recorded.
    fn one_step(&mut self, py: Python<'_>) -> PyResult<()> {
        if let Some(step) = self.failed {
            return Err(PyRuntimeError::new_err(format!(
                "step {step} failed, leaving the state half updated: this simulation takes no \
                 further step (its record and state stay readable)"
            )));
        }
        let sim = &mut self.sim;
        let step = sim.steps() + 1;
        py.detach(|| sim.step()).map_err(|e| {
            self.failed = Some(step);
            Self::step_error(py, step, e)
        })?;
        self.record();
        Ok(())
    }

    /// `f(i)` of each particle in the box (`i` its place in `Simulation::particles`) as
    /// the row of its id, NaN rows for the others: (n_total, 3).
    fn vectors<'py>(
        &self,
        py: Python<'py>,
        f: impl Fn(usize) -> [f64; 3],
    ) -> Bound<'py, PyArray2<f64>> {
        let mut v = vec![f64::NAN; 3 * self.n_total];
        for (i, &id) in self.sim.particle_ids().iter().enumerate() {
            v[3 * id..3 * id + 3].copy_from_slice(&f(i));
        }
        Array2::from_shape_vec((self.n_total, 3), v)
            .expect("n x 3")
            .into_pyarray(py)
    }
}

#[pymethods]
impl PySimulation {
    /// Sets up the solvers of a scenario dict (checked first). Raises `depsim.ScenarioError`
    /// for a refused value and `depsim.SetupError` for a scenario the simulation cannot run.
    #[new]
    fn new(py: Python<'_>, scenario: &Bound<'_, PyDict>) -> PyResult<Self> {
        let sc = scenario_of(py, scenario)?;
        let n_total = sc.particles.len() + sc.injections.iter().map(|j| j.count).sum::<usize>();
        let toml = sc.to_toml();
        let sim = py.detach(|| Simulation::new(&sc)).map_err(|e| {
            let kind = match e {
                SetupError::Input(_) => "input",
                SetupError::Failed(_) => "failed",
            };
            python_error(py, "SetupError", (e.to_string(), kind))
        })?;
        let mut s = PySimulation {
            sim,
            toml,
            times: Vec::new(),
            n_total,
            rows: Vec::new(),
            failed: None,
        };
        s.record();
        Ok(s)
    }

    /// Takes `n` steps, the GIL released during each; between steps pending signals are
    /// handled (Ctrl-C raises KeyboardInterrupt there, the state that of the last whole
    /// step) and `callback(steps, time)` is called, when given.
    #[pyo3(signature = (n, callback=None))]
    fn advance(
        &mut self,
        py: Python<'_>,
        n: usize,
        callback: Option<Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        for _ in 0..n {
            py.check_signals()?;
            self.one_step(py)?;
            if let Some(cb) = &callback {
                cb.call1((self.sim.steps(), self.sim.time()))?;
            }
        }
        py.check_signals()
    }

    /// The simulated time (s).
    #[getter]
    fn time(&self) -> f64 {
        self.sim.time()
    }

    /// Steps taken.
    #[getter]
    fn steps(&self) -> usize {
        self.sim.steps()
    }

    /// The scenario's TOML text (every value explicit).
    #[getter]
    fn scenario_toml(&self) -> String {
        self.toml.clone()
    }

    /// Particle centres (N, 3), m.
    fn positions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.vectors(py, |i| self.sim.particles()[i].center)
    }

    /// Particle velocities (N, 3), m/s.
    fn velocities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.vectors(py, |i| self.sim.particles()[i].velocity)
    }

    /// Particle angular velocities (N, 3), rad/s.
    fn angular_velocities<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.vectors(py, |i| self.sim.particles()[i].omega)
    }

    /// The force applied in the last step (electric + external) (N, 3), N; zeros before
    /// the first step.
    fn forces<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let a = self.sim.applied();
        self.vectors(py, |i| a.get(i).map(|w| w.0).unwrap_or([0.0; 3]))
    }

    /// The torque applied in the last step (electric + external) (N, 3), N m.
    fn torques<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        let a = self.sim.applied();
        self.vectors(py, |i| a.get(i).map(|w| w.1).unwrap_or([0.0; 3]))
    }

    /// Particle radii by id (N,), m; NaN for an injected particle that has not entered yet.
    fn radii<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let known = self.sim.scenario().particles.len() + self.sim.entered().len();
        let r: Vec<f64> = (0..self.n_total)
            .map(|id| {
                if id < known {
                    self.sim.particle_spec(id).radius
                } else {
                    f64::NAN
                }
            })
            .collect();
        Array1::from(r).into_pyarray(py)
    }

    /// Whether each particle (by id, (N,)) is in the box: false before an injected one enters
    /// and after one leaves through the outlet.
    fn present<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        let mut v = vec![false; self.n_total];
        for &id in self.sim.particle_ids() {
            v[id] = true;
        }
        Array1::from(v).into_pyarray(py)
    }

    /// The record: times (T,) in s and the particle columns (T, N, 12) by id, NaN while a
    /// particle is not in the box.
    fn record_arrays<'py>(
        &self,
        py: Python<'py>,
    ) -> (Bound<'py, PyArray1<f64>>, Bound<'py, PyArray3<f64>>) {
        let (t, n) = (self.times.len(), self.n_total);
        let rows = Array3::from_shape_vec((t, n, COLUMNS), self.rows.clone()).expect("T x N x 12");
        (
            Array1::from(self.times.clone()).into_pyarray(py),
            rows.into_pyarray(py),
        )
    }

    /// Where each particle ends (or is, while the run goes on), in the words of summary.json,
    /// by id; "not entered yet" for an injected particle still to come.
    fn fates(&self) -> Vec<String> {
        let mut f: Vec<String> = self.sim.fates().iter().map(|f| f.to_string()).collect();
        f.resize(self.n_total, "not entered yet".into());
        f
    }

    /// Timings per phase, iteration counts, the MST's resolution, the closest approach, as
    /// JSON text (summary.json's fields of the same names).
    fn statistics_json(&self) -> String {
        serde_json::to_string(self.sim.statistics()).expect("statistics serialise")
    }

    /// Test hook: the next potential solve gets one iteration and no tolerance, so it fails
    /// (MST only; `depsim run --fail-at-step`). Returns whether it was armed.
    fn _fail_next_potential_solve(&mut self) -> bool {
        self.sim.fail_next_potential_solve()
    }

    /// Writes the velocity and pressure (.vtu for ParaView), as `depsim run`'s snapshots.
    fn write_vtu(&self, path: &str) -> PyResult<()> {
        self.sim
            .flow()
            .write_vtu(std::path::Path::new(path))
            .map_err(|e| pyo3::exceptions::PyOSError::new_err(format!("{path}: {e}")))
    }
}

/// `depsim field`'s computation: the potential with the particles at their initial
/// positions, the field at `probes` (each (x, y, z) in m) and the forces. Returns JSON text:
/// `probes` (as field.json's), `particles` (the forces of field.json's particles, with
/// `nearest` and `warnings`), `solve` (iterations, residual, dofs, method, mst_method).
#[pyfunction]
fn field_json(
    py: Python<'_>,
    scenario: &Bound<'_, PyDict>,
    probes: Vec<[f64; 3]>,
) -> PyResult<String> {
    let sc = scenario_of(py, scenario)?;
    for (i, &p) in probes.iter().enumerate() {
        depsim::field_study::check_probe(p, sc.domain.size)
            .map_err(|m| PyValueError::new_err(format!("probes[{i}]: {m}")))?;
    }
    let study = py
        .detach(|| depsim::field_study::solve(&sc))
        .map_err(|e| match e {
            depsim::field_study::StudyError::Input(m) => {
                python_error(py, "SetupError", (m, "input"))
            }
            depsim::field_study::StudyError::Failed(m) => {
                python_error(py, "SetupError", (m, "failed"))
            }
        })?;
    let values: Vec<_> = probes
        .iter()
        .map(|&p| study.field.at(p).expect("probe inside the box"))
        .collect();
    let particles: Vec<serde_json::Value> = study
        .forces
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let mut v = serde_json::to_value(f).expect("forces serialise");
            let (what, gap) = depsim::field_study::nearest_obstacle(&sc, i);
            if let Some(o) = v.as_object_mut() {
                o.insert(
                    "nearest".into(),
                    serde_json::json!({"what": what, "gap": gap}),
                );
                o.insert("warnings".into(), serde_json::json!(study.caveats[i]));
            }
            v
        })
        .collect();
    let json = serde_json::json!({
        "probes": values,
        "particles": particles,
        "solve": {
            "dofs": study.solver.dofs(),
            "iterations": study.info.iterations,
            "residual": study.info.residual,
            "method": study.solver.method(),
            "mst_method": study.mst_used,
        },
    });
    Ok(json.to_string())
}

/// The Clausius-Mossotti spectrum (`depsim cm`): of particle `particle` of a scenario dict,
/// or of the sphere given by `core` (permittivity, conductivity), `radius` and `shells`
/// ((thickness, permittivity, conductivity), outermost first); the medium is the scenario's
/// fluid or `medium` (permittivity, conductivity). Returns JSON text as cm.json's.
#[pyfunction]
#[pyo3(signature = (scenario, particle, core, radius, shells, medium, fmin, fmax, points))]
#[allow(clippy::too_many_arguments)]
fn cm_json(
    py: Python<'_>,
    scenario: Option<&Bound<'_, PyDict>>,
    particle: usize,
    core: Option<(f64, f64)>,
    radius: Option<f64>,
    shells: Vec<(f64, f64, f64)>,
    medium: Option<(f64, f64)>,
    fmin: f64,
    fmax: f64,
    points: usize,
) -> PyResult<String> {
    let sc = scenario.map(|d| scenario_of(py, d)).transpose()?;
    let sphere = match (core, &sc) {
        (Some((permittivity, conductivity)), _) => ShelledSphere {
            radius: radius.unwrap_or(1.0),
            core: Medium::new(permittivity, conductivity),
            shells: shells
                .iter()
                .map(|&(thickness, permittivity, conductivity)| Shell {
                    thickness,
                    permittivity,
                    conductivity,
                })
                .collect(),
        },
        (None, Some(sc)) => {
            let p = sc.particles.get(particle).ok_or_else(|| {
                PyValueError::new_err(format!(
                    "particle {particle}: the scenario has {} particle(s)",
                    sc.particles.len()
                ))
            })?;
            ShelledSphere::of_particle(p)
        }
        (None, None) => {
            return Err(PyValueError::new_err(
                "give a scenario (and particle) or the particle's permittivity",
            ))
        }
    };
    let medium = match (medium, &sc) {
        (Some((e, s)), _) => Medium::new(e, s),
        (None, Some(sc)) => Medium::of_fluid(&sc.fluid),
        (None, None) => Medium::new(1.0, 0.0),
    };
    let s = Spectrum::compute(&sphere, medium, fmin, fmax, points, "")
        .map_err(PyValueError::new_err)?;
    Ok(serde_json::json!({
        "particle": {
            "radius": sphere.radius,
            "permittivity": sphere.core.permittivity,
            "conductivity": sphere.core.conductivity,
            "shells": sphere.shells,
        },
        "medium": medium,
        "limits": {"dc": s.dc, "high_frequency": s.high},
        "crossovers_hz": s.crossovers,
        "closed_form_crossover_hz": s.closed_form,
        "f": s.freqs,
        "re_k": s.k.iter().map(|k| k.re).collect::<Vec<_>>(),
        "im_k": s.k.iter().map(|k| k.im).collect::<Vec<_>>(),
    })
    .to_string())
}

/// The embedded default scenarios: `depsim field`'s (the DEP cage of the paper's figure 8)
/// and `depsim run`'s (the cage on a coarse mesh with one particle).
#[pyfunction]
fn default_scenario_toml(which: &str) -> PyResult<&'static str> {
    match which {
        "field" => Ok(depsim::scenario::DEFAULT_FIELD_SCENARIO),
        "run" => Ok(depsim::scenario::DEFAULT_RUN_SCENARIO),
        other => Err(PyValueError::new_err(format!(
            "default scenario \"{other}\": allowed: \"field\", \"run\""
        ))),
    }
}

/// The extension module `depsim._depsim`.
#[pymodule]
fn _depsim(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<PySimulation>()?;
    m.add_function(wrap_pyfunction!(scenario_from_toml, m)?)?;
    m.add_function(wrap_pyfunction!(scenario_check, m)?)?;
    m.add_function(wrap_pyfunction!(scenario_to_toml, m)?)?;
    m.add_function(wrap_pyfunction!(scenario_warnings, m)?)?;
    m.add_function(wrap_pyfunction!(checkpoint_scenario, m)?)?;
    m.add_function(wrap_pyfunction!(field_json, m)?)?;
    m.add_function(wrap_pyfunction!(cm_json, m)?)?;
    m.add_function(wrap_pyfunction!(default_scenario_toml, m)?)?;
    Ok(())
}
