//! Scenario files: TOML in SI units (docs/MODEL.md section 4.2), read into typed structs
//! and validated completely before any work is done.
//!
//! The file's schema is [`file::ScenarioFile`] (serde, unknown keys refused, every default in
//! one place); `check` gives each key its rule (type, range, unit) and turns every refusal,
//! serde's or its own, into one line that names the full key path, the value as written and
//! what is allowed:
//!
//! ```text
//! scenario.toml: particles[1].radius = -0.001: must be a finite number > 0 (m)
//! ```
//!
//! Checks, in order: TOML syntax (with the line number), unknown keys (with the closest known
//! key) and types, the ranges of every value, then the cross-checks that need the whole
//! scenario: electrodes that touch with different potentials, particles that leave the box,
//! overlap each other or are too small for the mesh, walls listed twice.

mod check;
pub mod file;

use crate::linalg::vec3::dist;
use serde::Serialize;
use std::fmt;
use std::path::Path;
use toml::Table;

/// Largest box edge accepted (m): depsim models microfluidic devices.
/// The smallest box side [m]: 10 nm.
const MIN_SIZE: f64 = 1e-8;
/// Gaps of at most this fraction of the radius are a touch (the decimal input rounded):
/// a sphere touching a wall or another sphere leaves the flow no room between them.
const TOUCH: f64 = 1e-9;
const MAX_SIZE: f64 = 1.0;
/// Largest number of cells along one axis.
const MAX_CELLS_AXIS: i64 = 512;
/// Largest total number of cells. A P2 mesh has about 8 nodes per cell, each carrying three
/// velocity components and a potential, plus the Stokes, potential and DLM systems: beyond this
/// the run no longer fits in a workstation's memory.
const MAX_CELLS_TOTAL: usize = 4_000_000;
/// Largest scenario file accepted (bytes): the largest shipped one is a few kB; a bigger file
/// is not a scenario (or a device like /dev/zero that never ends).
pub const MAX_SCENARIO_BYTES: u64 = 16 << 20;

/// A scenario file's text: a regular file of at most [`MAX_SCENARIO_BYTES`], read no further
/// than that even if it grows meanwhile; a FIFO, a device or a folder is refused before
/// anything is read (a FIFO would block).
fn read_bounded(path: &Path) -> Result<String, String> {
    use std::io::Read;
    let meta =
        std::fs::metadata(path).map_err(|e| format!("cannot read the scenario file: {e}"))?;
    if !meta.is_file() {
        let what = if meta.is_dir() {
            "a folder"
        } else {
            "not a regular file (a pipe, a socket or a device)"
        };
        return Err(format!(
            "cannot read the scenario file: it is {what}; give a TOML file"
        ));
    }
    let too_big = || {
        format!(
            "the scenario file is larger than {} MiB; a scenario is a TOML file of a few kB",
            MAX_SCENARIO_BYTES >> 20
        )
    };
    if meta.len() > MAX_SCENARIO_BYTES {
        return Err(too_big());
    }
    let mut bytes = Vec::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX_SCENARIO_BYTES + 1).read_to_end(&mut bytes))
        .map_err(|e| format!("cannot read the scenario file: {e}"))?;
    if bytes.len() as u64 > MAX_SCENARIO_BYTES {
        return Err(too_big());
    }
    String::from_utf8(bytes)
        .map_err(|e| format!("cannot read the scenario file: not UTF-8 text ({e})"))
}

/// Largest electrode voltage magnitude accepted (V).
const MAX_VOLTAGE: f64 = 1.0e6;

// ---------------------------------------------------------------------------------------------
// Types
// ---------------------------------------------------------------------------------------------

/// One of the six walls of the box `[0,Lx] x [0,Ly] x [0,Lz]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum Wall {
    /// The wall `x = 0`.
    #[serde(rename = "x-")]
    XMinus,
    /// The wall `x = Lx`.
    #[serde(rename = "x+")]
    XPlus,
    /// The wall `y = 0`.
    #[serde(rename = "y-")]
    YMinus,
    /// The wall `y = Ly`.
    #[serde(rename = "y+")]
    YPlus,
    /// The wall `z = 0`.
    #[serde(rename = "z-")]
    ZMinus,
    /// The wall `z = Lz`.
    #[serde(rename = "z+")]
    ZPlus,
}

impl Wall {
    /// All walls, in the order x-, x+, y-, y+, z-, z+.
    pub const ALL: [Wall; 6] = [
        Wall::XMinus,
        Wall::XPlus,
        Wall::YMinus,
        Wall::YPlus,
        Wall::ZMinus,
        Wall::ZPlus,
    ];

    /// The axis normal to the wall: 0, 1, 2 for x, y, z.
    pub fn axis(self) -> usize {
        match self {
            Wall::XMinus | Wall::XPlus => 0,
            Wall::YMinus | Wall::YPlus => 1,
            Wall::ZMinus | Wall::ZPlus => 2,
        }
    }

    /// True for the walls at the upper end of their axis (x+, y+, z+).
    pub fn is_upper(self) -> bool {
        matches!(self, Wall::XPlus | Wall::YPlus | Wall::ZPlus)
    }

    /// The name used in scenario files: "x-", "x+", ...
    pub fn name(self) -> &'static str {
        match self {
            Wall::XMinus => "x-",
            Wall::XPlus => "x+",
            Wall::YMinus => "y-",
            Wall::YPlus => "y+",
            Wall::ZMinus => "z-",
            Wall::ZPlus => "z+",
        }
    }

    /// The two axes lying in the wall, in increasing order.
    pub fn tangential_axes(self) -> [usize; 2] {
        match self.axis() {
            0 => [1, 2],
            1 => [0, 2],
            _ => [0, 1],
        }
    }

    /// Parses "x-", "x+", ..., "z+"; anything else is `None`.
    pub fn parse(s: &str) -> Option<Wall> {
        Wall::ALL.into_iter().find(|w| w.name() == s)
    }

    /// The wall across the box from this one (x- and x+, ...).
    pub fn opposite(self) -> Wall {
        match self {
            Wall::XMinus => Wall::XPlus,
            Wall::XPlus => Wall::XMinus,
            Wall::YMinus => Wall::YPlus,
            Wall::YPlus => Wall::YMinus,
            Wall::ZMinus => Wall::ZPlus,
            Wall::ZPlus => Wall::ZMinus,
        }
    }
}

impl fmt::Display for Wall {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// The box and its mesh.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Domain {
    /// Lx, Ly, Lz (m).
    pub size: [f64; 3],
    /// nx, ny, nz hexahedral cells.
    pub cells: [usize; 3],
    /// Mesh grading towards electrode edges: the cells at an edge are this many times smaller
    /// than uniform, growing geometrically away from it (1 = uniform grid lines).
    pub grading: f64,
}

/// The suspending liquid.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Fluid {
    /// kg/m^3.
    pub density: f64,
    /// Pa s.
    pub viscosity: f64,
    /// Relative permittivity eps_c.
    pub permittivity: f64,
    /// S/m.
    pub conductivity: f64,
}

/// The applied field.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FieldConfig {
    /// Hz; 0 = DC.
    pub frequency: f64,
    /// Move every electrode edge that lies inside a wall inwards by 0.09 of the cell width
    /// in the discrete problem, which cancels the leading (first-order) error that the edge
    /// singularity spreads over the whole field (see docs/VALIDATION.md). Default true.
    pub edge_correction: bool,
}

/// A rectangular electrode on a wall, at a fixed (RMS) potential.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Electrode {
    /// The wall the electrode lies on.
    pub wall: Wall,
    /// `extent[axis] = [lo, hi]` (m). Along the wall normal `lo == hi ==` the wall coordinate
    /// (0 or `size[axis]`); a tangential axis omitted in the file is the whole wall along it.
    pub extent: [[f64; 2]; 3],
    /// V (RMS when AC).
    pub voltage: f64,
    /// Degrees.
    pub phase_deg: f64,
}

/// A rigid dielectric sphere.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Particle {
    /// m.
    pub center: [f64; 3],
    /// m.
    pub radius: f64,
    /// kg/m^3.
    pub density: f64,
    /// Relative permittivity eps_p (of the core when the particle has shells).
    pub permittivity: f64,
    /// S/m (of the core when the particle has shells).
    pub conductivity: f64,
    /// Concentric shells, **outermost first** (a cell's membrane is `shells[0]`); empty for a
    /// homogeneous sphere. Their thicknesses sum to less than `radius`; the core's radius is
    /// the rest. `dielectric::ShelledSphere` reduces them to one equivalent sphere.
    pub shells: Vec<Shell>,
    /// N.
    pub external_force: [f64; 3],
    /// N m.
    pub external_torque: [f64; 3],
    /// The population the particle belongs to (`[[particles]] population`; "" when not
    /// given): a label for reports by population, e.g. "live cells", "beads".
    pub population: String,
}

/// A concentric dielectric shell of a particle (`[[particles.shells]]`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Shell {
    /// m (> 0 in a scenario file).
    pub thickness: f64,
    /// Relative permittivity.
    pub permittivity: f64,
    /// S/m.
    pub conductivity: f64,
}

/// A wall that slides with a prescribed velocity (the others are at rest).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WallMotion {
    /// The wall that slides.
    pub wall: Wall,
    /// m/s; the normal component is 0 (the box is closed and the mesh does not move).
    pub velocity: [f64; 3],
}

/// A through-flow channel (`[inflow]`): the fully developed duct profile
/// ([`crate::duct::DuctProfile`]) with a prescribed mean velocity enters through `wall`; the
/// opposite wall is the outlet (traction-free, "do nothing").
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Inflow {
    /// The inlet wall.
    pub wall: Wall,
    /// The mean velocity over the inlet (m/s, > 0, into the box).
    pub mean_velocity: f64,
}

impl Inflow {
    /// The outlet: the wall opposite the inlet.
    pub fn outlet(&self) -> Wall {
        self.wall.opposite()
    }

    /// The inlet's section widths along its two tangential axes (m).
    pub fn section(&self, size: [f64; 3]) -> [f64; 2] {
        self.wall.tangential_axes().map(|k| size[k])
    }

    /// The fully developed profile of the box's section at this mean velocity.
    pub fn profile(&self, size: [f64; 3]) -> crate::duct::DuctProfile {
        crate::duct::DuctProfile::new(self.section(size), self.mean_velocity)
    }

    /// The velocity the inlet prescribes at `x` (m/s, along the inward normal; 0 off the
    /// section's edges).
    pub fn velocity_at(&self, profile: &crate::duct::DuctProfile, x: [f64; 3]) -> [f64; 3] {
        let [t0, t1] = self.wall.tangential_axes();
        let w = profile.velocity([x[t0], x[t1]]);
        let mut v = [0.0; 3];
        v[self.wall.axis()] = if self.wall.is_upper() { -w } else { w };
        v
    }
}

/// Particles that enter a through-flow channel during the run (`[[injections]]`): copies of
/// `particle` (its centre the entry position) at `time`, `time + period`, ... (`count` in
/// all). One that would overlap a particle present at its time waits until it fits.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Injection {
    /// The template: position (near the inlet, inside the box), radius, material, label.
    pub particle: Particle,
    /// The first entry (s, >= 0).
    pub time: f64,
    /// Between entries (s; 0 with a single entry).
    pub period: f64,
    /// How many enter.
    pub count: usize,
}

impl Injection {
    /// When entry `k` (0-based) is due (s).
    pub fn due(&self, k: usize) -> f64 {
        self.time + k as f64 * self.period
    }
}

/// Time stepping.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TimeConfig {
    /// s.
    pub dt: f64,
    /// s.
    pub end: f64,
}

impl TimeConfig {
    /// The steps a run takes: `end / dt` to the nearest whole number, at least one.
    pub fn n_steps(&self) -> usize {
        (self.end / self.dt).round().max(1.0) as usize
    }
}

/// Which electric force acts on the particles.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ForceModel {
    /// Maxwell stress tensor on the field with all particles present.
    Mst,
    /// Point dipole: DEP force plus dipole-dipole pair force.
    Pd,
    /// No electric force.
    None,
}

impl ForceModel {
    /// The name the scenario and the command line use.
    pub fn name(self) -> &'static str {
        match self {
            ForceModel::Mst => "mst",
            ForceModel::Pd => "pd",
            ForceModel::None => "none",
        }
    }
}

impl StokesChoice {
    /// The name the scenario uses.
    pub fn name(self) -> &'static str {
        match self {
            StokesChoice::Gmres => "gmres",
            StokesChoice::Minres => "minres",
            StokesChoice::Uzawa => "uzawa",
            StokesChoice::MinresPlain => "minres-plain",
            StokesChoice::MinresF64 => "minres-f64",
        }
    }
}

impl MstChoice {
    /// The name the scenario uses.
    pub fn name(self) -> &'static str {
        match self {
            MstChoice::Patch => "patch",
            MstChoice::Shell => "shell",
            MstChoice::Surface => "surface",
        }
    }
}

/// How the Maxwell-stress force is integrated (`[solver] mst`; docs/VALIDATION.md, forces
/// near walls and electrode edges).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum MstChoice {
    /// The shell integral, on a refined patch of cells for a particle the mesh does not
    /// resolve next to a wall, an edge or another particle (the default; 0.4-3 % against
    /// body-fitted references on the paper's mesh). AC fields take the shell on the mesh.
    Patch,
    /// The shell integral on the mesh as it is (up to 37 % off next to walls on the paper's
    /// mesh; for comparisons).
    Shell,
    /// The surface integral of the stress on a sphere around the particle (the paper's
    /// eq. 16; up to 160 % off and wrong in sign next to walls on the paper's mesh; for
    /// comparisons).
    Surface,
}

/// How the Stokes step of the flow is solved (`[solver] stokes`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum StokesChoice {
    /// Restarted GMRES on the whole saddle point with the block upper-triangular
    /// preconditioner (the default; fastest measured).
    Gmres,
    /// Preconditioned MINRES on the whole saddle point with the block-diagonal preconditioner
    /// of the same two blocks.
    Minres,
    /// Uzawa / CG on the pressure with inner velocity CG solves (the reference solver).
    Uzawa,
    /// MINRES as before the particle blocks: the Chebyshev polynomial alone as the velocity
    /// preconditioner, each solve started from the last step's velocity and pressure (for
    /// comparisons; docs/BENCHMARKS.md).
    #[serde(rename = "minres-plain")]
    MinresPlain,
    /// MINRES with the Chebyshev polynomial on the f64 velocity matrix, separate passes (as
    /// before the single-precision fused polynomial; for comparisons).
    #[serde(rename = "minres-f64")]
    MinresF64,
}

/// Solver choices.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SolverConfig {
    /// The electric force model.
    pub force: ForceModel,
    /// How the Maxwell-stress force is integrated (with `force = "mst"`, and for the
    /// force_mst of `depsim field`).
    pub mst: MstChoice,
    /// The Stokes solver.
    pub stokes: StokesChoice,
    /// Relative tolerance of the Stokes step (of the energy of the velocity and the load).
    pub stokes_rtol: f64,
    /// Relative residual of every potential solve (`[solver] potential_rtol`); None: each
    /// solve's own default (`electrostatics::PotentialOptions`: 1e-8 from scratch, the time
    /// loop's warm re-solves to `electrostatics::TIME_LOOP_WARM_RTOL`, the refined patches'
    /// to `forces::patch::PatchOptions::warm_rtol`).
    pub potential_rtol: Option<f64>,
    /// Relative tolerance of the DLM step's multiplier CG (`[solver] dlm_rtol`).
    pub dlm_rtol: f64,
}

/// `[solver] dlm_rtol` when not given: the rigid motion's residual below what the Stokes
/// tolerance leaves in the trajectories.
pub const DEFAULT_DLM_RTOL: f64 = 1e-10;

/// `[solver] stokes_rtol` when not given, for MINRES and Uzawa: measured not to show in
/// trajectories (docs/BENCHMARKS.md: fig. 9's first 400 steps with MINRES at 1e-5 and 1e-7
/// differ by 1.0e-9 m = 2e-5 a, a thousandth of what halving the time step moves the
/// particle).
pub const DEFAULT_STOKES_RTOL: f64 = 1e-5;

/// `[solver] stokes_rtol` when not given, for GMRES (the default solver): the same accuracy
/// of the trajectory as MINRES at [`DEFAULT_STOKES_RTOL`] (fig. 9's first 400 steps: 1.2e-9 m
/// from MINRES at 1e-7; 3.3e-11 m at 1e-5, 2.8e-10 m at 3e-5), in 5.3 instead of 8.1 GMRES
/// iterations a step (docs/BENCHMARKS.md, coupled step). GMRES minimises the true residual, so
/// its error at a given tolerance is smaller than MINRES's.
pub const DEFAULT_GMRES_RTOL: f64 = 1e-4;

/// The default `[solver] stokes_rtol` of a Stokes solver.
pub fn default_stokes_rtol(stokes: StokesChoice) -> f64 {
    match stokes {
        StokesChoice::Gmres => DEFAULT_GMRES_RTOL,
        _ => DEFAULT_STOKES_RTOL,
    }
}

/// Steps between checkpoints when `[output] checkpoint_every` is not given.
pub const DEFAULT_CHECKPOINT_EVERY: usize = 100;

/// The embedded default scenario of `depsim field`: the DEP cage with one particle (paper
/// figures 8 and 9), scenarios/cage.toml.
pub const DEFAULT_FIELD_SCENARIO: &str = include_str!("../../../scenarios/cage.toml");

/// The embedded default of `depsim run`, scenarios/run_default.toml.
pub const DEFAULT_RUN_SCENARIO: &str = include_str!("../../../scenarios/run_default.toml");

/// Output choices.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OutputConfig {
    /// Steps between field snapshots.
    pub every: usize,
    /// Steps between checkpoints of `depsim run` (0: only at the end and when interrupted).
    pub checkpoint_every: usize,
}

/// A complete, validated scenario.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Scenario {
    /// A free-text title.
    pub title: String,
    /// The box and its mesh.
    pub domain: Domain,
    /// The suspending fluid.
    pub fluid: Fluid,
    /// The electric field: frequency and edge correction.
    pub field: FieldConfig,
    /// The electrodes on the walls.
    pub electrodes: Vec<Electrode>,
    /// The particles.
    pub particles: Vec<Particle>,
    /// The walls that slide (the others are at rest).
    pub walls: Vec<WallMotion>,
    /// A through-flow: inlet, mean velocity and the outlet opposite (`None`: a closed box).
    pub inflow: Option<Inflow>,
    /// Particles entering a through-flow during the run (empty without).
    pub injections: Vec<Injection>,
    /// m/s^2.
    pub gravity: [f64; 3],
    /// Time stepping.
    pub time: TimeConfig,
    /// Solver choices.
    pub solver: SolverConfig,
    /// Output choices.
    pub output: OutputConfig,
}

/// Why a scenario was refused.
///
/// `message` is the whole one-line explanation, starting with the key path, e.g.
/// `particles[1].radius = -0.001: must be a finite number > 0 (m)`; `path` is the key path alone
/// (empty for syntax and file errors). `Display` prefixes the file and the line where known.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ScenarioError {
    /// The key path alone, e.g. `particles[1].radius` (empty for syntax and file errors).
    pub path: String,
    /// The whole one-line explanation, starting with the key path.
    pub message: String,
    /// The line of the scenario file, where known.
    pub line: Option<usize>,
    /// The scenario file, where known.
    pub file: Option<String>,
}

impl fmt::Display for ScenarioError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (&self.file, self.line) {
            (Some(file), Some(line)) => write!(f, "{file}:{line}: {}", self.message),
            (Some(file), None) => write!(f, "{file}: {}", self.message),
            (None, Some(line)) => write!(f, "line {line}: {}", self.message),
            (None, None) => f.write_str(&self.message),
        }
    }
}

impl std::error::Error for ScenarioError {}

type Res<T> = Result<T, ScenarioError>;

// ---------------------------------------------------------------------------------------------
// Entry points
// ---------------------------------------------------------------------------------------------

impl Scenario {
    /// Parses and validates a scenario given as TOML text.
    pub fn from_toml_str(src: &str) -> Result<Scenario, ScenarioError> {
        let table = toml::from_str::<Table>(src).map_err(|e| syntax_error(src, &e))?;
        Scenario::from_table(table)
    }

    /// Checks a scenario given as a TOML table (a parsed file, or a Python dict converted
    /// value by value) as a file is checked: the same key paths and messages, no line.
    pub fn from_table(table: Table) -> Result<Scenario, ScenarioError> {
        let scenario = check::read(table)?;
        scenario.check_geometry()?;
        Ok(scenario)
    }

    /// Checks a scenario given as its file's structure ([`file::ScenarioFile`], for example
    /// built from a Python dict) as a TOML file is checked.
    pub fn from_file_struct(f: &file::ScenarioFile) -> Result<Scenario, ScenarioError> {
        let scenario = check::read_file(f)?;
        scenario.check_geometry()?;
        Ok(scenario)
    }

    /// The scenario as a TOML file that gives it back (every value explicit).
    pub fn to_toml(&self) -> String {
        toml::to_string(&file::ScenarioFile::from_scenario(self))
            .expect("a scenario file serialises")
    }

    /// Reads, parses and validates a scenario file; errors name the file.
    pub fn from_file(path: &Path) -> Result<Scenario, ScenarioError> {
        Scenario::from_file_with_text(path).map(|(sc, _)| sc)
    }

    /// [`Scenario::from_file`], with the file's text.
    pub fn from_file_with_text(path: &Path) -> Result<(Scenario, String), ScenarioError> {
        let name = path.display().to_string();
        let refuse = |message: String| ScenarioError {
            path: String::new(),
            message,
            line: None,
            file: Some(name.clone()),
        };
        let src = read_bounded(path).map_err(refuse)?;
        let sc = Scenario::from_toml_str(&src).map_err(|mut e| {
            e.file = Some(name);
            e
        })?;
        Ok((sc, src))
    }

    /// Things that are allowed but probably not what the user meant.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if self.electrodes.is_empty() {
            w.push(
                "no electrodes: there is no electric field; particles move only under gravity, \
                 external forces and wall motion"
                    .to_string(),
            );
        } else if self.max_voltage_difference() == 0.0 {
            w.push(format!(
                "all {} electrodes are at the same voltage and phase: no field",
                self.electrodes.len()
            ));
        }
        if self.solver.force == ForceModel::None && !self.electrodes.is_empty() {
            w.push(
                "solver.force = \"none\": the electrodes make a field but no electric force acts \
                 on the particles"
                    .to_string(),
            );
        }
        let conducting = self.fluid.conductivity > 0.0
            || self
                .particles
                .iter()
                .any(|p| p.conductivity > 0.0 || p.shells.iter().any(|s| s.conductivity > 0.0));
        if self.field.frequency > 0.0 && !conducting {
            w.push(format!(
                "field.frequency = {}: every medium is non-conducting, so the frequency has no \
                 effect (the problem is the DC one)",
                num(self.field.frequency)
            ));
        }
        if self.particles.is_empty() && self.injections.is_empty() {
            w.push("no particles: there is nothing to move or to put a force on".to_string());
        }
        let steps = self.time.end / self.time.dt;
        let n_steps = self.time.n_steps();
        if (steps - steps.round()).abs() > 1e-6 * steps.max(1.0) {
            w.push(format!(
                "time.end = {} is not a whole number of steps of time.dt = {}: the run ends \
                 after {} steps, at t = {}",
                num(self.time.end),
                num(self.time.dt),
                n_steps,
                num(n_steps as f64 * self.time.dt)
            ));
        }
        if self.output.every > n_steps {
            w.push(format!(
                "output.every = {}: more than the {} steps of the run; only the final fields \
                 are written",
                self.output.every, n_steps
            ));
        }
        w
    }

    /// The largest potential difference between two electrodes (V): the field scale is this
    /// over L. With AC phases it is the largest |V_i e^{j phi_i} - V_j e^{j phi_j}|; with one
    /// electrode or none it is 0 (the insulating walls carry no potential of their own).
    pub fn max_voltage_difference(&self) -> f64 {
        let phasor = |e: &Electrode| {
            let p = e.phase_deg.to_radians();
            (e.voltage * p.cos(), e.voltage * p.sin())
        };
        let mut best: f64 = 0.0;
        for (i, a) in self.electrodes.iter().enumerate() {
            for b in &self.electrodes[i + 1..] {
                let (ar, ai) = phasor(a);
                let (br, bi) = phasor(b);
                best = best.max((ar - br).hypot(ai - bi));
            }
        }
        best
    }

    /// Cross-checks that need the whole scenario: electrodes, particles, walls.
    fn check_geometry(&self) -> Res<()> {
        self.check_electrodes()?;
        let own: Vec<(String, &Particle)> = self
            .particles
            .iter()
            .enumerate()
            .map(|(i, p)| (format!("particles[{i}]"), p))
            .collect();
        self.check_particles(&own, true)?;
        // An injection's template must fit the box and the mesh as a particle does; it may
        // overlap the particles (it waits until it fits).
        let templates: Vec<(String, &Particle)> = self
            .injections
            .iter()
            .enumerate()
            .map(|(i, j)| (format!("injections[{i}].particle"), &j.particle))
            .collect();
        self.check_particles(&templates, false)?;
        Ok(())
    }

    /// Electrodes that overlap or share a boundary point (on one wall, or along a box edge
    /// between adjacent walls) must carry one potential: their shared mesh nodes cannot hold two.
    fn check_electrodes(&self) -> Res<()> {
        let tol = 1e-9 * self.domain.size.iter().cloned().fold(0.0, f64::max);
        for (j, b) in self.electrodes.iter().enumerate() {
            for (i, a) in self.electrodes[..j].iter().enumerate() {
                // Along the normal each extent is the wall coordinate, so one closed-box test
                // covers both cases; electrodes on opposite walls never meet.
                let touch = (0..3).all(|k| {
                    a.extent[k][0] <= b.extent[k][1] + tol && b.extent[k][0] <= a.extent[k][1] + tol
                });
                if !touch || (a.voltage == b.voltage && a.phase_deg == b.phase_deg) {
                    continue;
                }
                let how = if a.wall == b.wall {
                    format!("overlaps or touches electrodes[{i}] on wall {}", a.wall)
                } else {
                    format!(
                        "touches electrodes[{i}] (wall {}) along the edge between walls {} and {}",
                        a.wall, a.wall, b.wall
                    )
                };
                return Err(fail(
                    &format!("electrodes[{j}]"),
                    format!(
                        "electrodes[{j}] (wall {}, {}) {how}, which has {}: electrodes that \
                         overlap or share a boundary point must have the same voltage and phase \
                         (their shared nodes would carry two potentials); leave a gap between them",
                        b.wall,
                        describe_potential(b),
                        describe_potential(a)
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Every sphere (named by its key path) strictly inside the box, apart from every other
    /// when `apart`, and resolved by the mesh.
    fn check_particles(&self, list: &[(String, &Particle)], apart: bool) -> Res<()> {
        let size = self.domain.size;
        let cells = self.domain.cells;
        let axis_name = ["x", "y", "z"];
        for (i, (path, p)) in list.iter().enumerate() {
            let cpath = format!("{path}.center");
            for k in 0..3 {
                if p.center[k] <= 0.0 || p.center[k] >= size[k] {
                    return Err(fail(
                        &cpath,
                        format!(
                            "{cpath} = {}: the centre lies outside the box ({} must be in \
                             (0, {}) m, domain.size[{k}])",
                            arr(&p.center),
                            axis_name[k],
                            num(size[k])
                        ),
                    ));
                }
            }
            let smallest = size.iter().copied().fold(f64::INFINITY, f64::min);
            if 2.0 * p.radius >= smallest {
                let rpath = format!("{path}.radius");
                return Err(fail(
                    &rpath,
                    format!(
                        "{rpath} = {}: the sphere does not fit in the box; the radius must be \
                         under half its smallest side, {} m",
                        num(p.radius),
                        num(0.5 * smallest)
                    ),
                ));
            }
            for w in Wall::ALL {
                let k = w.axis();
                let gap = if w.is_upper() {
                    size[k] - p.center[k] - p.radius
                } else {
                    p.center[k] - p.radius
                };
                if gap <= TOUCH * p.radius {
                    return Err(fail(
                        &cpath,
                        format!(
                            "{cpath} = {}: the sphere of radius {} m overlaps or touches wall {w} \
                             (gap {} m, at most 1e-9 of the radius); \
                             it must lie strictly inside the box, with {} in ({}, {}) m",
                            arr(&p.center),
                            num(p.radius),
                            sig(gap),
                            axis_name[k],
                            num(p.radius),
                            sig(size[k] - p.radius)
                        ),
                    ));
                }
            }
            for (j, q) in self.particles[..if apart { i } else { 0 }]
                .iter()
                .enumerate()
            {
                let d = dist(p.center, q.center);
                let gap = d - p.radius - q.radius;
                if gap <= TOUCH * p.radius.min(q.radius) {
                    return Err(fail(
                        &cpath,
                        format!(
                            "{cpath} = {}: the sphere overlaps or touches particles[{j}] at {} (centre \
                             distance {} m, sum of radii {} m, gap {} m); the centre distance \
                             must exceed the sum of the radii",
                            arr(&p.center),
                            arr(&q.center),
                            sig(d),
                            sig(p.radius + q.radius),
                            sig(gap)
                        ),
                    ));
                }
            }
            // The coarsest cell size decides whether the sphere holds any DLM collocation
            // points and P2 nodes at all.
            let (kmax, h) = (0..3)
                .map(|k| (k, size[k] / cells[k] as f64))
                .fold((0, 0.0), |b, c| if c.1 > b.1 { c } else { b });
            if p.radius < 0.5 * h {
                let need: Vec<usize> = (0..3)
                    .map(|k| cells[k].max((size[k] / (2.0 * p.radius)).ceil() as usize))
                    .collect();
                let total = need.iter().fold(1usize, |t, &n| t.saturating_mul(n));
                let hint = if need.iter().all(|&n| n as i64 <= MAX_CELLS_AXIS)
                    && total <= MAX_CELLS_TOTAL
                {
                    format!(
                        "use domain.cells = [{}, {}, {}] or more",
                        need[0], need[1], need[2]
                    )
                } else if need.iter().all(|&n| n < 1 << 40) {
                    format!(
                        "that needs domain.cells = [{}, {}, {}], beyond the limits ({} per axis, \
                         {} in total): enlarge the particle or shrink the box",
                        need[0], need[1], need[2], MAX_CELLS_AXIS, MAX_CELLS_TOTAL
                    )
                } else {
                    format!(
                        "no mesh within the limits ({MAX_CELLS_AXIS} cells per axis) resolves \
                         it: enlarge the particle or shrink the box"
                    )
                };
                let rpath = format!("{path}.radius");
                return Err(fail(
                    &rpath,
                    format!(
                        "{rpath} = {}: is {:.3} cells (cell size {} m along {}); the mesh cannot \
                         resolve a particle whose radius is under half a cell; {hint}",
                        num(p.radius),
                        p.radius / h,
                        sig(h),
                        axis_name[kmax]
                    ),
                ));
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// Messages
// ---------------------------------------------------------------------------------------------

fn fail(path: &str, message: String) -> ScenarioError {
    ScenarioError {
        path: path.to_string(),
        message,
        line: None,
        file: None,
    }
}

fn missing(path: &str, what: &str) -> ScenarioError {
    fail(path, format!("{path}: missing; required: {what}"))
}

/// A TOML syntax error, with the line of its span.
fn syntax_error(src: &str, e: &toml::de::Error) -> ScenarioError {
    let line = e
        .span()
        .map(|s| src[..s.start.min(src.len())].matches('\n').count() + 1);
    let text: Vec<&str> = e
        .message()
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    // The line itself, so that the user sees the key (escaped, at most 80 characters).
    let shown = line
        .and_then(|l| src.lines().nth(l - 1))
        .map(|l| {
            let l: String = l
                .trim()
                .chars()
                .flat_map(char::escape_debug)
                .take(80)
                .collect();
            format!(" in `{l}`")
        })
        .unwrap_or_default();
    ScenarioError {
        path: String::new(),
        message: format!("TOML syntax error: {}{shown}", text.join("; ")),
        line,
        file: None,
    }
}

fn describe_potential(e: &Electrode) -> String {
    if e.phase_deg == 0.0 {
        format!("voltage {} V", num(e.voltage))
    } else {
        format!(
            "voltage {} V, phase {} deg",
            num(e.voltage),
            num(e.phase_deg)
        )
    }
}

/// A number as a user would write it: plain in a middle range, scientific otherwise.
fn num(x: f64) -> String {
    if x.is_nan() {
        "nan".to_string()
    } else if x.is_infinite() {
        if x > 0.0 { "inf" } else { "-inf" }.to_string()
    } else if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// A computed number (a gap, a distance), rounded to 6 significant digits.
fn sig(x: f64) -> String {
    num(format!("{x:.5e}").parse().unwrap_or(x))
}

fn arr(xs: &[f64]) -> String {
    let parts: Vec<String> = xs.iter().map(|&x| num(x)).collect();
    format!("[{}]", parts.join(", "))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small valid scenario that the tests below break one rule at a time.
    const BASE: &str = r#"
title = "test"
[domain]
size = [1.0e-3, 0.5e-3, 1.0e-3]
cells = [32, 16, 32]
[[electrodes]]
wall = "x-"
z = [0.6e-3, 0.8e-3]
voltage = 100.0
[[electrodes]]
wall = "x-"
z = [0.2e-3, 0.4e-3]
voltage = -100.0
[[particles]]
center = [0.5e-3, 0.25e-3, 0.5e-3]
radius = 0.1e-3
permittivity = 1.2
"#;

    fn parse(src: &str) -> Result<Scenario, ScenarioError> {
        Scenario::from_toml_str(src)
    }

    /// Asserts that `src` is refused at `path` with a message containing every fragment.
    #[track_caller]
    fn refused(src: &str, path: &str, fragments: &[&str]) -> ScenarioError {
        let e = match parse(src) {
            Ok(_) => panic!("accepted, expected an error at {path}"),
            Err(e) => e,
        };
        assert_eq!(e.path, path, "wrong path; message: {}", e.message);
        for f in fragments {
            assert!(e.message.contains(f), "{:?} lacks {f:?}", e.message);
        }
        assert!(!e.message.contains('\n'), "not one line: {:?}", e.message);
        e
    }

    fn with(extra: &str) -> String {
        format!("{BASE}\n{extra}")
    }

    /// A travelling-wave array on wall z-: 8 strips of 0.0625 mm (2 cells) with 0.0625 mm gaps
    /// from x = 0.0625 mm, phases cycled, 10 V.
    const ARRAY: &str = r#"
[field]
frequency = 1.0e6
[[electrode_arrays]]
wall = "z-"
axis = "x"
first = 0.0625e-3
width = 0.0625e-3
gap = 0.0625e-3
count = 8
y = [0.1e-3, 0.4e-3]
voltages = [10.0]
phases = [0.0, 90.0, 180.0, 270.0]
"#;

    /// The expansion: after the two plain electrodes, one per strip at first + k (width +
    /// gap), the voltages and phases cycled, the other tangential extent as given; written
    /// back (to_toml) as plain electrodes that read to the same scenario.
    #[test]
    fn an_electrode_array_expands_into_strips() {
        let s = parse(&with(ARRAY)).unwrap();
        assert_eq!(s.electrodes.len(), 2 + 8);
        for k in 0..8 {
            let e = &s.electrodes[2 + k];
            let lo = 0.0625e-3 + k as f64 * 0.125e-3;
            assert_eq!(e.wall, Wall::ZMinus);
            assert!(
                (e.extent[0][0] - lo).abs() < 1e-18
                    && (e.extent[0][1] - lo - 0.0625e-3).abs() < 1e-18
            );
            assert_eq!(e.extent[1], [0.1e-3, 0.4e-3]);
            assert_eq!(e.extent[2], [0.0, 0.0]);
            assert_eq!(e.voltage, 10.0);
            assert_eq!(e.phase_deg, [0.0, 90.0, 180.0, 270.0][k % 4]);
        }
        let again = parse(&s.to_toml()).unwrap();
        assert_eq!(again.electrodes, s.electrodes);
        // Interdigitated: +V / -V, no phases.
        let idt = ARRAY
            .replace("voltages = [10.0]", "voltages = [10.0, -10.0]")
            .replace("phases = [0.0, 90.0, 180.0, 270.0]\n", "");
        let s = parse(&with(&idt)).unwrap();
        let v: Vec<f64> = s.electrodes[2..].iter().map(|e| e.voltage).collect();
        assert_eq!(v, [10.0, -10.0, 10.0, -10.0, 10.0, -10.0, 10.0, -10.0]);
        assert!(s.electrodes[2..].iter().all(|e| e.phase_deg == 0.0));
    }

    /// Arrays that leave the wall, overlap an electrode, have fewer than two cells across a
    /// strip, name an axis not tangential to the wall or have no voltages are refused with the
    /// key and what is allowed.
    #[test]
    fn bad_electrode_arrays_are_refused_with_their_key() {
        refused(
            &with(&ARRAY.replace("count = 8", "count = 9")),
            "electrode_arrays[0]",
            &["outside the wall", "domain.size[0]"],
        );
        refused(
            &with(&ARRAY.replace("first = 0.0625e-3", "first = -0.01e-3")),
            "electrode_arrays[0]",
            &["outside the wall"],
        );
        refused(
            &with(&ARRAY.replace("width = 0.0625e-3", "width = 0.05e-3")),
            "electrode_arrays[0].width",
            &["1.60 cells", "at least 2"],
        );
        refused(
            &with(&ARRAY.replace("axis = \"x\"", "axis = \"z\"")),
            "electrode_arrays[0].axis",
            &["tangential to wall z-"],
        );
        refused(
            &with(&ARRAY.replace("voltages = [10.0]\n", "")),
            "electrode_arrays[0].voltages",
            &[],
        );
        refused(
            &with(&ARRAY.replace("gap = 0.0625e-3", "gap = 0.0")),
            "electrode_arrays[0].gap",
            &[],
        );
        // Overlap: an array on wall x- across the plain electrodes there.
        let over = ARRAY
            .replace("wall = \"z-\"", "wall = \"x-\"")
            .replace("axis = \"x\"", "axis = \"z\"");
        refused(
            &with(&over),
            "electrode_arrays[0]",
            &["strip 1", "overlaps electrode 1", "wall x-"],
        );
        // Phases at DC.
        let dc = ARRAY.replace("frequency = 1.0e6", "frequency = 0.0");
        refused(
            &with(&dc),
            "electrode_arrays[0].phases[1]",
            &["needs an AC field"],
        );
    }

    #[test]
    fn base_scenario_is_accepted() {
        let s = parse(BASE).unwrap();
        assert_eq!(s.electrodes.len(), 2);
        assert_eq!(s.particles.len(), 1);
    }

    #[test]
    fn shipped_scenarios_parse() {
        let files = [
            (
                "side_wall",
                include_str!(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../../scenarios/side_wall.toml"
                )),
            ),
            (
                "side_wall_empty",
                include_str!(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../../scenarios/side_wall_empty.toml"
                )),
            ),
            (
                "cage",
                include_str!(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../../scenarios/cage.toml"
                )),
            ),
            (
                "cage_empty",
                include_str!(concat!(
                    env!("CARGO_MANIFEST_DIR"),
                    "/../../scenarios/cage_empty.toml"
                )),
            ),
        ];
        for (name, src) in files {
            let s = parse(src).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert_eq!(s.domain.cells, [32, 16, 32], "{name}");
            assert_eq!(s.time.dt, 1.0e-4, "{name}");
            assert_eq!(s.time.end, 0.15, "{name}");
            assert_eq!(s.solver.force, ForceModel::Mst, "{name}");
        }
    }

    /// The shipped voltages reproduce the paper's Re with Re = rho U* a / eta.
    #[test]
    fn shipped_voltages_reproduce_paper_reynolds_numbers() {
        let eps0 = 8.8541878128e-12;
        let re = |s: &Scenario| {
            let p = &s.particles[0];
            let (ec, l) = (s.fluid.permittivity, s.domain.size[0]);
            let beta = (p.permittivity - ec) / (p.permittivity + 2.0 * ec);
            let e0 = s.max_voltage_difference() / l;
            let u =
                2.0 * eps0 * ec * beta * p.radius.powi(2) * e0 * e0 / (3.0 * s.fluid.viscosity * l);
            s.fluid.density * u * p.radius / s.fluid.viscosity
        };
        let side = parse(include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../scenarios/side_wall.toml"
        )))
        .unwrap();
        let cage = parse(include_str!(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../scenarios/cage.toml"
        )))
        .unwrap();
        assert!(
            (re(&side) - 0.652).abs() < 0.002,
            "side wall Re = {}",
            re(&side)
        );
        assert!((re(&cage) - 0.113).abs() < 0.001, "cage Re = {}", re(&cage));
    }

    #[test]
    fn edge_correction_and_grading_are_read_and_checked() {
        let d = "[domain]\nsize = [1.0e-3, 1.0e-3, 1.0e-3]\ncells = [8, 8, 8]\n";
        let s = parse(d).unwrap();
        assert!(s.field.edge_correction);
        assert_eq!(s.domain.grading, 1.0);
        let s = parse(&format!(
            "{d}grading = 2.0\n[field]\nedge_correction = false\n"
        ))
        .unwrap();
        assert!(!s.field.edge_correction);
        assert_eq!(s.domain.grading, 2.0);
        let e = parse(&format!("{d}[field]\nedge_correction = 1\n")).unwrap_err();
        assert_eq!(e.path, "field.edge_correction");
        assert!(e.message.contains("true or false"), "{}", e.message);
        let e = parse(&format!("{d}grading = 0.5\n")).unwrap_err();
        assert_eq!(e.path, "domain.grading");
    }

    #[test]
    fn defaults_are_applied() {
        let s = parse(
            "[domain]\nsize = [1.0e-3, 1.0e-3, 1.0e-3]\ncells = [8, 8, 8]\n\
             [[particles]]\ncenter = [0.5e-3, 0.5e-3, 0.5e-3]\nradius = 0.2e-3\npermittivity = 2\n",
        )
        .unwrap();
        assert_eq!(s.title, "");
        assert_eq!(
            s.fluid,
            Fluid {
                density: 1000.0,
                viscosity: 1.0e-3,
                permittivity: 1.0,
                conductivity: 0.0
            }
        );
        assert_eq!(s.field.frequency, 0.0);
        assert!(s.electrodes.is_empty() && s.walls.is_empty());
        assert_eq!(s.gravity, [0.0; 3]);
        assert_eq!(
            s.time,
            TimeConfig {
                dt: 1.0e-4,
                end: 0.1
            }
        );
        assert_eq!(s.solver.force, ForceModel::Mst);
        assert_eq!(s.output.every, 10);
        assert_eq!(s.output.checkpoint_every, DEFAULT_CHECKPOINT_EVERY);
        let p = &s.particles[0];
        assert_eq!(p.density, 1000.0);
        assert_eq!(p.conductivity, 0.0);
        assert_eq!(p.external_force, [0.0; 3]);
        assert_eq!(p.external_torque, [0.0; 3]);
    }

    #[test]
    fn particle_density_defaults_to_fluid_density() {
        let s = parse(&with("[fluid]\ndensity = 1100.0")).unwrap();
        assert_eq!(s.particles[0].density, 1100.0);
    }

    #[test]
    fn omitted_tangential_extent_is_the_whole_wall() {
        let s = parse(BASE).unwrap();
        let e = &s.electrodes[0];
        assert_eq!(e.wall, Wall::XMinus);
        assert_eq!(e.extent, [[0.0, 0.0], [0.0, 0.5e-3], [0.6e-3, 0.8e-3]]);
        let s = parse(&BASE.replace("wall = \"x-\"\nz = [0.6e-3", "wall = \"x+\"\nz = [0.6e-3"))
            .unwrap();
        assert_eq!(s.electrodes[0].extent[0], [1.0e-3, 1.0e-3]);
    }

    #[test]
    fn wall_helpers() {
        for w in Wall::ALL {
            assert_eq!(Wall::parse(w.name()), Some(w));
            let t = w.tangential_axes();
            assert!(t[0] < t[1] && !t.contains(&w.axis()));
        }
        assert_eq!(Wall::ZPlus.axis(), 2);
        assert!(Wall::YPlus.is_upper() && !Wall::YMinus.is_upper());
        assert_eq!(Wall::YMinus.tangential_axes(), [0, 2]);
        assert_eq!(Wall::parse("x"), None);
        assert_eq!(serde_json::to_string(&Wall::XPlus).unwrap(), "\"x+\"");
        assert_eq!(serde_json::to_string(&ForceModel::Pd).unwrap(), "\"pd\"");
    }

    #[test]
    fn scenario_serialises_to_json() {
        let s = parse(BASE).unwrap();
        let j = serde_json::to_value(&s).unwrap();
        assert_eq!(j["electrodes"][0]["wall"], "x-");
        assert_eq!(j["solver"]["force"], "mst");
    }

    #[test]
    fn syntax_error_gives_line() {
        let e = parse("title = \"x\"\n[domain]\nsize = [1, 2\ncells = 3\n").unwrap_err();
        assert!(e.line.is_some_and(|l| (3..=4).contains(&l)), "{e:?}");
        assert!(e.message.starts_with("TOML syntax error"), "{}", e.message);
        assert!(e.to_string().starts_with("line "), "{e}");
        assert!(!e.message.contains('\n'));
    }

    #[test]
    fn duplicate_key_is_a_syntax_error_with_line() {
        let e = parse("[domain]\ncells = [1, 1, 1]\ncells = [2, 2, 2]\n").unwrap_err();
        assert_eq!(e.line, Some(3), "{e:?}");
    }

    #[test]
    fn display_names_file_and_path() {
        let e = ScenarioError {
            path: "particles[1].radius".into(),
            message: "particles[1].radius = -0.001: must be a finite number > 0 (m)".into(),
            line: None,
            file: Some("scenario.toml".into()),
        };
        assert_eq!(
            e.to_string(),
            "scenario.toml: particles[1].radius = -0.001: must be a finite number > 0 (m)"
        );
    }

    #[test]
    fn negative_radius_message_matches_the_spec_style() {
        let src = BASE.replace("radius = 0.1e-3", "radius = -0.001");
        let e = refused(&src, "particles[0].radius", &[]);
        assert_eq!(
            e.message,
            "particles[0].radius = -0.001: must be a finite number > 0 (m)"
        );
    }

    #[test]
    fn from_file_names_the_file() {
        let missing = Path::new("/nonexistent/dir/scenario.toml");
        let e = Scenario::from_file(missing).unwrap_err();
        assert_eq!(e.file.as_deref(), Some("/nonexistent/dir/scenario.toml"));
        assert!(e
            .to_string()
            .starts_with("/nonexistent/dir/scenario.toml: cannot read"));

        let dir = std::env::temp_dir().join(format!("depsim-scenario-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("bad.toml");
        std::fs::write(&f, BASE.replace("radius = 0.1e-3", "radius = -0.001")).unwrap();
        let e = Scenario::from_file(&f).unwrap_err();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(
            e.to_string()
                .contains("bad.toml: particles[0].radius = -0.001"),
            "{e}"
        );
    }

    #[test]
    fn unknown_key_suggests_closest() {
        let src = BASE.replace("radius = 0.1e-3", "raduis = 0.1e-3");
        refused(
            &src,
            "particles[0].raduis",
            &["unknown key", "did you mean \"radius\""],
        );
    }

    #[test]
    fn unknown_top_level_key_lists_allowed_keys() {
        refused(
            &format!("frobnicate = 1\n{BASE}"),
            "frobnicate",
            &["unknown key", "allowed at the top level: title, domain"],
        );
        refused(
            &format!("[partciles]\nx = 1\n{BASE}"),
            "partciles",
            &["did you mean \"particles\""],
        );
    }

    #[test]
    fn unknown_key_in_table_is_refused() {
        refused(
            &with("[time]\ndt = 1e-4\nsteps = 10"),
            "time.steps",
            &["unknown key", "allowed in time: dt, end"],
        );
        refused(
            &BASE.replace("voltage = 100.0", "voltage = 100.0\nvoltag = 1"),
            "electrodes[0].voltag",
            &["did you mean \"voltage\""],
        );
    }

    #[test]
    fn missing_domain_is_refused() {
        refused("title = \"x\"", "domain", &["missing", "[domain]"]);
        refused("[domain]\ncells = [1, 1, 1]", "domain.size", &["missing"]);
    }

    #[test]
    fn domain_size_must_be_three_positive_numbers() {
        refused(
            &BASE.replace("size = [1.0e-3, 0.5e-3, 1.0e-3]", "size = [1.0e-3, 0.5e-3]"),
            "domain.size",
            &["must be an array of 3 numbers", "found 2 elements"],
        );
        refused(
            &BASE.replace(
                "size = [1.0e-3, 0.5e-3, 1.0e-3]",
                "size = [1.0e-3, 0.0, 1.0e-3]",
            ),
            "domain.size[1]",
            &["= 0.0: must be a finite number > 0 (m)"],
        );
        refused(
            &BASE.replace(
                "size = [1.0e-3, 0.5e-3, 1.0e-3]",
                "size = [1.0e-3, 0.5e-3, 2.0]",
            ),
            "domain.size[2]",
            &["= 2: must be <= 1 m"],
        );
    }

    #[test]
    fn string_where_number_is_wanted_is_refused() {
        refused(
            &BASE.replace("voltage = 100.0", "voltage = \"100 V\""),
            "electrodes[0].voltage",
            &[
                "= \"100 V\"",
                "must be a finite number (V)",
                "found a string",
            ],
        );
    }

    #[test]
    fn integers_are_accepted_as_floats() {
        let s = parse(&BASE.replace("voltage = 100.0", "voltage = 100")).unwrap();
        assert_eq!(s.electrodes[0].voltage, 100.0);
    }

    #[test]
    fn float_where_integer_is_wanted_is_refused() {
        refused(
            &BASE.replace("cells = [32, 16, 32]", "cells = [32.0, 16, 32]"),
            "domain.cells[0]",
            &["= 32.0", "an integer in 1..=512", "found a float"],
        );
        refused(
            &with("[output]\nevery = 2.5"),
            "output.every",
            &["an integer >= 1", "found a float"],
        );
    }

    #[test]
    fn cells_out_of_range_are_refused() {
        refused(
            &BASE.replace("cells = [32, 16, 32]", "cells = [32, 0, 32]"),
            "domain.cells[1]",
            &["= 0: must be an integer in 1..=512"],
        );
        refused(
            &BASE.replace("cells = [32, 16, 32]", "cells = [513, 16, 32]"),
            "domain.cells[0]",
            &["1..=512"],
        );
    }

    #[test]
    fn too_many_cells_in_total_are_refused() {
        refused(
            &BASE.replace("cells = [32, 16, 32]", "cells = [512, 256, 512]"),
            "domain.cells",
            &["67108864 cells in total", "at most 4000000", "memory"],
        );
    }

    #[test]
    fn nan_is_refused() {
        refused(
            &BASE.replace("radius = 0.1e-3", "radius = nan"),
            "particles[0].radius",
            &["= nan", "nan and inf are not allowed"],
        );
        refused(
            &BASE.replace(
                "center = [0.5e-3, 0.25e-3, 0.5e-3]",
                "center = [0.5e-3, nan, 0.5e-3]",
            ),
            "particles[0].center[1]",
            &["= nan"],
        );
    }

    #[test]
    fn inf_is_refused() {
        refused(
            &with("[gravity]\nacceleration = [0.0, 0.0, -inf]"),
            "gravity.acceleration[2]",
            &["= -inf", "must be in [-1e7, 1e7] m/s^2"],
        );
        refused(
            &with("[fluid]\nviscosity = inf"),
            "fluid.viscosity",
            &["= inf", "must be in [1e-6, 1e6] Pa s"],
        );
    }

    #[test]
    fn negative_viscosity_is_refused() {
        refused(
            &with("[fluid]\nviscosity = -1e-3"),
            "fluid.viscosity",
            &["= -0.001", "must be in [1e-6, 1e6] Pa s"],
        );
    }

    #[test]
    fn negative_conductivity_is_refused() {
        refused(
            &with("[fluid]\nconductivity = -1"),
            "fluid.conductivity",
            &["must be in [0, 1e8] S/m"],
        );
        refused(
            &BASE.replace(
                "permittivity = 1.2",
                "permittivity = 1.2\nconductivity = -0.1",
            ),
            "particles[0].conductivity",
            &["must be in [0, 1e8] S/m"],
        );
    }

    #[test]
    fn negative_frequency_is_refused() {
        refused(
            &with("[field]\nfrequency = -50"),
            "field.frequency",
            &["must be in [0, 1e12] Hz"],
        );
    }

    #[test]
    fn table_where_array_of_tables_is_wanted_is_refused() {
        let src = "[domain]\nsize = [1e-3, 1e-3, 1e-3]\ncells = [8, 8, 8]\n\
                   [particles]\nradius = 1e-4\n";
        refused(
            src,
            "particles",
            &[
                "must be an array of tables",
                "[[particles]]",
                "found a table",
            ],
        );
    }

    #[test]
    fn scalar_where_table_is_wanted_is_refused() {
        let src = BASE.replace("title = \"test\"", "time = 0.1");
        refused(&src, "time", &["must be a table", "found a float"]);
    }

    #[test]
    fn bad_wall_name_is_refused() {
        refused(
            &BASE.replace("wall = \"x-\"\nz = [0.6e-3", "wall = \"left\"\nz = [0.6e-3"),
            "electrodes[0].wall",
            &["= \"left\"", "one of \"x-\", \"x+\""],
        );
    }

    #[test]
    fn electrode_with_normal_axis_key_is_refused() {
        refused(
            &BASE.replace(
                "z = [0.6e-3, 0.8e-3]",
                "z = [0.6e-3, 0.8e-3]\nx = [0.0, 1e-3]",
            ),
            "electrodes[0].x",
            &[
                "lies in the plane x = 0 m",
                "only the two tangential keys y and z",
            ],
        );
    }

    #[test]
    fn electrode_off_its_wall_is_refused() {
        refused(
            &BASE.replace("z = [0.6e-3, 0.8e-3]", "z = [0.6e-3, 1.2e-3]"),
            "electrodes[0].z",
            &["0 <= lo < hi <= 0.001 m (domain.size[2])"],
        );
        refused(
            &BASE.replace("z = [0.6e-3, 0.8e-3]", "z = [0.8e-3, 0.6e-3]"),
            "electrodes[0].z",
            &["lo < hi"],
        );
        refused(
            &BASE.replace("z = [0.6e-3, 0.8e-3]", "z = [0.6e-3]"),
            "electrodes[0].z",
            &["array of 2 numbers [lo, hi]"],
        );
    }

    #[test]
    fn electrode_without_voltage_is_refused() {
        refused(
            &BASE.replace("voltage = 100.0", ""),
            "electrodes[0].voltage",
            &["missing"],
        );
    }

    #[test]
    fn huge_voltage_is_refused() {
        refused(
            &BASE.replace("voltage = 100.0", "voltage = 2e6"),
            "electrodes[0].voltage",
            &["|V| <= 1e6 V"],
        );
    }

    #[test]
    fn phase_without_ac_field_is_refused() {
        refused(
            &BASE.replace("voltage = 100.0", "voltage = 100.0\nphase = 90"),
            "electrodes[0].phase",
            &["needs an AC field", "field.frequency = 0"],
        );
        let s = parse(
            &with("[field]\nfrequency = 1e5")
                .replace("voltage = 100.0", "voltage = 100.0\nphase = 90"),
        )
        .unwrap();
        assert_eq!(s.electrodes[0].phase_deg, 90.0);
    }

    #[test]
    fn overlapping_electrodes_with_different_voltages_are_refused() {
        let src = BASE.replace("z = [0.2e-3, 0.4e-3]", "z = [0.5e-3, 0.7e-3]");
        refused(
            &src,
            "electrodes[1]",
            &[
                "electrodes[1]",
                "overlaps or touches electrodes[0] on wall x-",
                "same voltage",
            ],
        );
    }

    #[test]
    fn touching_electrodes_with_different_voltages_are_refused() {
        let src = BASE.replace("z = [0.2e-3, 0.4e-3]", "z = [0.2e-3, 0.6e-3]");
        refused(
            &src,
            "electrodes[1]",
            &["electrodes[0]", "share a boundary point"],
        );
    }

    #[test]
    fn touching_electrodes_with_equal_voltages_are_accepted() {
        let src = BASE
            .replace("z = [0.2e-3, 0.4e-3]", "z = [0.2e-3, 0.6e-3]")
            .replace("voltage = -100.0", "voltage = 100.0");
        parse(&src).unwrap();
    }

    #[test]
    fn electrodes_touching_at_a_box_edge_with_different_voltages_are_refused() {
        let src = "[domain]\nsize = [1e-3, 1e-3, 1e-3]\ncells = [8, 8, 8]\n\
                   [[electrodes]]\nwall = \"x-\"\nz = [0.0, 0.5e-3]\nvoltage = 1.0\n\
                   [[electrodes]]\nwall = \"z-\"\nx = [0.0, 0.5e-3]\nvoltage = -1.0\n";
        refused(
            src,
            "electrodes[1]",
            &["touches electrodes[0] (wall x-) along the edge between walls x- and z-"],
        );
        // The cage's electrodes stop short of the edges and are accepted.
        parse(&src.replace("z = [0.0, 0.5e-3]", "z = [0.25e-3, 0.5e-3]")).unwrap();
    }

    /// `[inflow]`: a flow rate becomes the mean velocity over the inlet's section, the
    /// scenario round-trips through its file form, and every conflict is refused at its key.
    #[test]
    fn an_inflow_is_read_and_its_conflicts_are_refused() {
        let with = |extra: &str| format!("{BASE}\n[inflow]\n{extra}\n");
        let sc = parse(&with("wall = \"y-\"\nflow_rate = 5.0e-11")).unwrap();
        let i = sc.inflow.unwrap();
        assert_eq!((i.wall, i.outlet()), (Wall::YMinus, Wall::YPlus));
        assert!((i.mean_velocity - 5.0e-11 / (1.0e-3 * 1.0e-3)).abs() < 1e-20);
        let back = parse(&sc.to_toml()).unwrap();
        assert_eq!(back, sc);
        refused(
            &with("wall = \"y-\""),
            "inflow.mean_velocity",
            &["missing", "flow_rate"],
        );
        refused(
            &with("wall = \"y-\"\nmean_velocity = 1e-4\nflow_rate = 1e-12"),
            "inflow.flow_rate",
            &["not both"],
        );
        refused(
            &with("wall = \"y-\"\nmean_velocity = 0.0"),
            "inflow.mean_velocity",
            &["> 0"],
        );
        refused(&with("mean_velocity = 1e-4"), "inflow.wall", &["missing"]);
        // The electrodes lie on x-: an x inflow has one on its inlet, x+ on its outlet.
        refused(
            &with("wall = \"x-\"\nmean_velocity = 1e-4"),
            "inflow.wall",
            &["inlet", "side walls"],
        );
        refused(
            &with("wall = \"x+\"\nmean_velocity = 1e-4"),
            "inflow.wall",
            &["outlet", "side walls"],
        );
        let sliding = format!(
            "{}[[walls]]\nwall = \"y+\"\nvelocity = [1e-4, 0.0, 0.0]\n",
            with("wall = \"y-\"\nmean_velocity = 1e-4")
        );
        refused(
            &sliding,
            "walls[0].wall",
            &["outlet", "side walls may slide"],
        );
    }

    #[test]
    fn electrodes_on_opposite_walls_never_touch() {
        let src = "[domain]\nsize = [1e-3, 1e-3, 1e-3]\ncells = [8, 8, 8]\n\
                   [[electrodes]]\nwall = \"x-\"\nvoltage = 1.0\n\
                   [[electrodes]]\nwall = \"x+\"\nvoltage = -1.0\n";
        let s = parse(src).unwrap();
        assert_eq!(s.max_voltage_difference(), 2.0);
    }

    #[test]
    fn electrodes_with_different_phases_that_touch_are_refused() {
        let src = with("[field]\nfrequency = 1e5")
            .replace("z = [0.2e-3, 0.4e-3]", "z = [0.2e-3, 0.6e-3]")
            .replace("voltage = -100.0", "voltage = 100.0\nphase = 180");
        refused(&src, "electrodes[1]", &["phase 180 deg"]);
    }

    #[test]
    fn particle_without_permittivity_is_refused() {
        refused(
            &BASE.replace("permittivity = 1.2", ""),
            "particles[0].permittivity",
            &["missing"],
        );
    }

    #[test]
    fn particle_with_two_center_coordinates_is_refused() {
        refused(
            &BASE.replace(
                "center = [0.5e-3, 0.25e-3, 0.5e-3]",
                "center = [0.5e-3, 0.5e-3]",
            ),
            "particles[0].center",
            &["array of 3 numbers", "found 2 elements"],
        );
    }

    #[test]
    fn particle_outside_box_is_refused() {
        refused(
            &BASE.replace(
                "center = [0.5e-3, 0.25e-3, 0.5e-3]",
                "center = [1.5e-3, 0.25e-3, 0.5e-3]",
            ),
            "particles[0].center",
            &["outside the box", "x must be in (0, 0.001) m"],
        );
    }

    #[test]
    fn particle_overlapping_wall_is_refused() {
        refused(
            &BASE.replace(
                "center = [0.5e-3, 0.25e-3, 0.5e-3]",
                "center = [0.5e-3, 0.25e-3, 0.95e-3]",
            ),
            "particles[0].center",
            &[
                "overlaps or touches wall z+",
                "gap -5e-5 m",
                "strictly inside",
            ],
        );
    }

    #[test]
    fn particle_touching_wall_is_refused() {
        // The sphere y in [0, 0.2] mm touches wall y- exactly: gap 0 is not allowed.
        refused(
            &BASE.replace(
                "center = [0.5e-3, 0.25e-3, 0.5e-3]",
                "center = [0.5e-3, 0.1e-3, 0.5e-3]",
            ),
            "particles[0].center",
            &["overlaps or touches wall y-", "gap 0 m"],
        );
    }

    #[test]
    fn overlapping_particles_are_refused() {
        let src = with(
            "[[particles]]\ncenter = [0.65e-3, 0.25e-3, 0.5e-3]\nradius = 0.1e-3\npermittivity = 1.2",
        );
        refused(
            &src,
            "particles[1].center",
            &[
                "overlaps or touches particles[0]",
                "centre distance 1.5e-4 m",
                "sum of radii 2e-4 m",
            ],
        );
    }

    #[test]
    fn separated_particles_are_accepted() {
        let src = with(
            "[[particles]]\ncenter = [0.75e-3, 0.25e-3, 0.5e-3]\nradius = 0.1e-3\npermittivity = 1.2",
        );
        assert_eq!(parse(&src).unwrap().particles.len(), 2);
    }

    #[test]
    fn particle_smaller_than_half_a_cell_is_refused() {
        // h = 1 mm / 8 = 0.125 mm along x; a = 0.05 mm is 0.4 cells.
        let src = BASE
            .replace("cells = [32, 16, 32]", "cells = [8, 16, 32]")
            .replace("radius = 0.1e-3", "radius = 0.05e-3");
        refused(
            &src,
            "particles[0].radius",
            &[
                "is 0.400 cells",
                "along x",
                "cannot resolve",
                "domain.cells = [10, 16, 32]",
            ],
        );
    }

    #[test]
    fn unresolvable_particle_says_the_limits() {
        let src = BASE.replace("radius = 0.1e-3", "radius = 1e-7");
        refused(&src, "particles[0].radius", &["beyond the limits"]);
    }

    #[test]
    fn wall_listed_twice_is_refused() {
        let src = with(
            "[[walls]]\nwall = \"z+\"\nvelocity = [1e-3, 0, 0]\n\
             [[walls]]\nwall = \"z+\"\nvelocity = [2e-3, 0, 0]",
        );
        refused(&src, "walls[1].wall", &["already listed in walls[0]"]);
    }

    #[test]
    fn wall_moving_along_its_normal_is_refused() {
        let src = with("[[walls]]\nwall = \"z+\"\nvelocity = [1e-3, 0, 1e-4]");
        refused(
            &src,
            "walls[0].velocity",
            &["normal to wall z+ (z) must be 0"],
        );
    }

    #[test]
    fn sliding_wall_is_accepted() {
        let s = parse(&with("[[walls]]\nwall = \"z+\"\nvelocity = [1e-3, 0, 0]")).unwrap();
        assert_eq!(
            s.walls,
            vec![WallMotion {
                wall: Wall::ZPlus,
                velocity: [1e-3, 0.0, 0.0]
            }]
        );
    }

    #[test]
    fn end_before_dt_is_refused() {
        refused(
            &with("[time]\ndt = 1e-3\nend = 1e-4"),
            "time.end",
            &["must be >= time.dt"],
        );
        refused(&with("[time]\ndt = 0"), "time.dt", &["> 0 (s)"]);
    }

    #[test]
    fn unknown_force_model_is_refused() {
        refused(
            &with("[solver]\nforce = \"dipole\""),
            "solver.force",
            &["= \"dipole\"", "one of \"mst\", \"pd\", \"none\""],
        );
        let s = parse(&with("[solver]\nforce = \"pd\"")).unwrap();
        assert_eq!(s.solver.force, ForceModel::Pd);
    }

    #[test]
    fn checkpoint_every_is_a_whole_number_of_steps_zero_allowed() {
        let s = parse(&with("[output]\ncheckpoint_every = 0")).unwrap();
        assert_eq!(s.output.checkpoint_every, 0);
        assert_eq!(s.output.every, 10);
        refused(
            &with("[output]\ncheckpoint_every = -5"),
            "output.checkpoint_every",
            &["= -5", "an integer >= 0", "0 = only at the end"],
        );
        refused(
            &with("[output]\ncheckpoint_every = 2.5"),
            "output.checkpoint_every",
            &["found a float"],
        );
    }

    #[test]
    fn output_every_zero_is_refused() {
        refused(
            &with("[output]\nevery = 0"),
            "output.every",
            &["an integer >= 1"],
        );
    }

    #[test]
    fn title_must_be_a_string() {
        refused(
            &BASE.replace("title = \"test\"", "title = 3"),
            "title",
            &["must be a string", "found an integer"],
        );
    }

    #[test]
    fn warnings_report_missing_field() {
        let none = parse("[domain]\nsize = [1e-3, 1e-3, 1e-3]\ncells = [8, 8, 8]").unwrap();
        assert!(none
            .warnings()
            .iter()
            .any(|w| w.starts_with("no electrodes")));
        let same = parse(&BASE.replace("voltage = -100.0", "voltage = 100.0")).unwrap();
        assert_eq!(same.max_voltage_difference(), 0.0);
        assert!(same.warnings().iter().any(|w| w.contains("no field")));
        let ok = parse(BASE).unwrap();
        assert_eq!(ok.max_voltage_difference(), 200.0);
        assert!(ok.warnings().iter().all(|w| !w.contains("no field")));
    }

    #[test]
    fn the_uneven_end_warning_names_the_steps_the_run_takes() {
        // end / dt = 4.016: the run takes 4 steps (nearest), and the warning must say so
        // (it said 5, the next whole number, while the run took 4).
        let mut sc = parse(BASE).unwrap();
        sc.time.dt = 2.54e-3;
        sc.time.end = 1.02e-2;
        assert_eq!(sc.time.n_steps(), 4);
        let w = sc.warnings();
        let uneven = w.iter().find(|w| w.contains("not a whole number")).unwrap();
        assert!(uneven.contains("after 4 steps"), "{uneven}");
        sc.time.end = 1.1e-2; // 4.33 steps: 4
        assert_eq!(sc.time.n_steps(), 4);
        sc.time.end = 1.2e-2; // 4.72 steps: 5
        assert_eq!(sc.time.n_steps(), 5);
    }

    #[test]
    fn max_voltage_difference_uses_phasors() {
        let s = parse(
            &with("[field]\nfrequency = 1e5")
                .replace("voltage = -100.0", "voltage = 100.0\nphase = 90"),
        )
        .unwrap();
        assert!((s.max_voltage_difference() - 100.0 * 2f64.sqrt()).abs() < 1e-9);
    }

    /// A cell-like membrane and a cell wall, outermost first, on the particle of BASE.
    const SHELLS: &str = r#"
[[particles.shells]]
thickness = 5e-9
permittivity = 8.7
conductivity = 1e-8
[[particles.shells]]
thickness = 2e-6
permittivity = 60.0
"#;

    #[test]
    fn particle_shells_are_read_outermost_first() {
        let s = parse(&with(SHELLS)).unwrap();
        let sh = &s.particles[0].shells;
        assert_eq!(sh.len(), 2);
        assert_eq!(
            sh[0],
            Shell {
                thickness: 5e-9,
                permittivity: 8.7,
                conductivity: 1e-8
            }
        );
        assert_eq!(sh[1].thickness, 2e-6);
        assert_eq!(sh[1].conductivity, 0.0, "conductivity defaults to 0");
        // the particle's own values stay the core's
        assert_eq!(s.particles[0].permittivity, 1.2);
        assert!(parse(BASE).unwrap().particles[0].shells.is_empty());
        let j = serde_json::to_value(&s).unwrap();
        assert_eq!(j["particles"][0]["shells"][0]["permittivity"], 8.7);
    }

    #[test]
    fn unknown_shell_key_suggests_closest() {
        let src = with(&SHELLS.replacen("permittivity = 8.7", "permitivity = 8.7", 1));
        refused(
            &src,
            "particles[0].shells[0].permitivity",
            &[
                "unknown key",
                "did you mean \"permittivity\"?",
                "in particles[0].shells[0]",
                "thickness, permittivity, conductivity",
            ],
        );
    }

    #[test]
    fn shell_values_are_checked() {
        refused(
            &with(&SHELLS.replace("thickness = 5e-9", "thickness = 0.0")),
            "particles[0].shells[0].thickness",
            &["must be a finite number > 0 (m)"],
        );
        refused(
            &with(&SHELLS.replace("permittivity = 60.0", "permittivity = -1.0")),
            "particles[0].shells[1].permittivity",
            &["must be in [1e-3, 1e6] (relative"],
        );
        refused(
            &with(&SHELLS.replace("conductivity = 1e-8", "conductivity = -1e-8")),
            "particles[0].shells[0].conductivity",
            &["must be in [0, 1e8] S/m"],
        );
        refused(
            &with(&SHELLS.replace("thickness = 2e-6\n", "")),
            "particles[0].shells[1].thickness",
            &["missing", "> 0 (m)"],
        );
        refused(
            &with(&SHELLS.replace("permittivity = 8.7\n", "")),
            "particles[0].shells[0].permittivity",
            &["missing"],
        );
        refused(
            &with("shells = 3"),
            "particles[0].shells",
            &["must be an array of tables", "[[particles[0].shells]]"],
        );
    }

    #[test]
    fn shells_thicker_than_the_radius_are_refused() {
        // radius 0.1e-3: 5 nm + 0.1 mm reaches it
        let e = refused(
            &with(&SHELLS.replace("thickness = 2e-6", "thickness = 1e-4")),
            "particles[0].shells[1].thickness",
            &[
                "particles[0]",
                "less than the radius",
                "1.00005e-4 m thick in all",
                "radius 1e-4 m",
            ],
        );
        assert!(e.message.contains("outermost"), "{}", e.message);
        // just under the radius is accepted
        parse(&with(
            &SHELLS.replace("thickness = 2e-6", "thickness = 0.99e-4"),
        ))
        .unwrap();
    }

    #[test]
    fn conducting_shell_counts_for_the_frequency_warning() {
        let src = with(&format!(
            "{}\n[field]\nfrequency = 1e5",
            SHELLS.replace("conductivity = 1e-8", "conductivity = 0.0")
        ));
        let s = parse(&src).unwrap();
        assert!(s.warnings().iter().any(|w| w.contains("non-conducting")));
        let src = with(&format!("{SHELLS}\n[field]\nfrequency = 1e5"));
        let s = parse(&src).unwrap();
        assert!(!s.warnings().iter().any(|w| w.contains("non-conducting")));
    }

    /// Every shipped scenario written back as TOML (`to_toml`) reads back as the same
    /// scenario.
    #[test]
    fn every_shipped_scenario_reads_back_from_its_toml() {
        let root =
            std::path::PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios"));
        let mut n = 0;
        for dir in [root.clone(), root.join("paper")] {
            for e in std::fs::read_dir(&dir).unwrap() {
                let p = e.unwrap().path();
                if p.extension().is_none_or(|x| x != "toml") {
                    continue;
                }
                let sc = Scenario::from_file(&p).unwrap();
                let back = Scenario::from_toml_str(&sc.to_toml())
                    .unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                assert_eq!(back, sc, "{}", p.display());
                let f = file::ScenarioFile::from_scenario(&sc);
                assert_eq!(Scenario::from_file_struct(&f).unwrap(), sc);
                n += 1;
            }
        }
        assert!(n >= 20);
    }

    #[test]
    fn the_mst_method_defaults_to_the_patches_and_names_its_choices_when_refused() {
        let mst = |line: &str| {
            parse(&format!("{BASE}\n[solver]\n{line}"))
                .unwrap()
                .solver
                .mst
        };
        assert_eq!(parse(BASE).unwrap().solver.mst, MstChoice::Patch);
        assert_eq!(mst("mst = \"patch\""), MstChoice::Patch);
        assert_eq!(mst("mst = \"shell\""), MstChoice::Shell);
        assert_eq!(mst("mst = \"surface\""), MstChoice::Surface);
        refused(
            &format!("{BASE}\n[solver]\nmst = \"eggshell\""),
            "solver.mst",
            &[
                "\"eggshell\"",
                "\"patch\", \"shell\", \"surface\"",
                "default \"patch\"",
            ],
        );
    }

    #[test]
    fn the_stokes_tolerance_defaults_by_solver_and_an_explicit_one_wins() {
        let rtol = |solver: &str| {
            parse(&format!("{BASE}\n[solver]\n{solver}"))
                .unwrap()
                .solver
                .stokes_rtol
        };
        assert_eq!(parse(BASE).unwrap().solver.stokes_rtol, DEFAULT_GMRES_RTOL);
        assert_eq!(rtol("stokes = \"gmres\""), DEFAULT_GMRES_RTOL);
        assert_eq!(rtol("stokes = \"minres\""), DEFAULT_STOKES_RTOL);
        assert_eq!(rtol("stokes = \"uzawa\""), DEFAULT_STOKES_RTOL);
        assert_eq!(rtol("stokes = \"minres\"\nstokes_rtol = 3e-6"), 3e-6);
        assert_eq!(rtol("stokes_rtol = 2e-5"), 2e-5);
        refused(
            &format!("{BASE}\n[solver]\nstokes_rtol = 0.5"),
            "solver.stokes_rtol",
            &[
                "0.5",
                "[1e-14, 1e-2]",
                "1e-4 with gmres",
                "1e-5 with the other",
            ],
        );
    }

    #[test]
    fn the_potential_and_dlm_tolerances_reach_their_solvers() {
        use crate::electrostatics::{PotentialOptions, TIME_LOOP_WARM_RTOL};
        let base = parse(BASE).unwrap();
        assert_eq!(base.solver.potential_rtol, None);
        assert_eq!(base.solver.dlm_rtol, DEFAULT_DLM_RTOL);
        let o = PotentialOptions::time_loop_for(&base);
        assert_eq!((o.rtol, o.warm_rtol), (1e-8, Some(TIME_LOOP_WARM_RTOL)));
        let mst = crate::forces::MstOptions::for_scenario(&base);
        assert_eq!(mst.patch.warm_rtol, 1e-6);
        let tight = parse(&format!(
            "{BASE}\n[solver]\npotential_rtol = 1e-13\ndlm_rtol = 1e-15"
        ))
        .unwrap();
        assert_eq!(tight.solver.potential_rtol, Some(1e-13));
        assert_eq!(tight.solver.dlm_rtol, 1e-15);
        let o = PotentialOptions::time_loop_for(&tight);
        assert_eq!((o.rtol, o.warm_rtol), (1e-13, Some(1e-13)));
        let o = PotentialOptions::for_scenario(&tight);
        assert_eq!((o.rtol, o.warm_rtol), (1e-13, Some(1e-13)));
        let mst = crate::forces::MstOptions::for_scenario(&tight);
        assert_eq!(mst.patch.warm_rtol, 1e-13);
        // The file written back with the run reads as the same scenario.
        let text =
            toml::to_string(&crate::scenario::file::ScenarioFile::from_scenario(&tight)).unwrap();
        assert_eq!(parse(&text).unwrap().solver, tight.solver);
        refused(
            &format!("{BASE}\n[solver]\npotential_rtol = 1e-3"),
            "solver.potential_rtol",
            &["0.001", "[1e-14, 1e-4]", "1e-8 for a solve from scratch"],
        );
        refused(
            &format!("{BASE}\n[solver]\ndlm_rtol = 1e-16"),
            "solver.dlm_rtol",
            &["1e-16", "[1e-15, 1e-6]", "1e-10"],
        );
    }
}
