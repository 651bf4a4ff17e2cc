//! The scenario file's schema: what a TOML scenario may contain, section by section, with
//! every default in one place (the `Default` impls and the `DEFAULT_*` constants). Read with
//! serde (unknown keys refused); `super::check` turns it into a validated
//! [`super::Scenario`], and [`ScenarioFile::from_scenario`] turns a scenario back into a file
//! (`Scenario::to_toml`).
//!
//! A key that the file must give (the box, a particle's centre, radius and permittivity, an
//! electrode's wall and voltage, a moving wall's velocity) is an `Option` here, so that its
//! absence is reported by the checks with what it must be, not by serde.

use serde::{Deserialize, Serialize};

/// `[fluid]` when not given: water-like.
pub const DEFAULT_FLUID_DENSITY: f64 = 1000.0;
/// `[fluid] viscosity` when not given (Pa s).
pub const DEFAULT_FLUID_VISCOSITY: f64 = 1.0e-3;
/// `[fluid] permittivity` when not given (relative permittivity).
pub const DEFAULT_FLUID_PERMITTIVITY: f64 = 1.0;
/// `[time]` when not given (s).
pub const DEFAULT_DT: f64 = 1.0e-4;
/// `[time] end` when not given (s).
pub const DEFAULT_END: f64 = 0.1;
/// `[output] every` when not given (steps between flow snapshots).
pub const DEFAULT_OUTPUT_EVERY: i64 = 10;

/// A whole scenario file.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// `title`: free text (empty when omitted).
    #[serde(default)]
    pub title: String,
    /// `[domain]` (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub domain: Option<DomainFile>,
    /// `[fluid]`.
    #[serde(default)]
    pub fluid: FluidFile,
    /// `[field]`.
    #[serde(default)]
    pub field: FieldFile,
    /// `[[electrodes]]`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub electrodes: Vec<ElectrodeFile>,
    /// `[[electrode_arrays]]`: rows of equal strips, expanded into electrodes after those of
    /// `[[electrodes]]` (a scenario written back has the expansion as `[[electrodes]]`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub electrode_arrays: Vec<ElectrodeArrayFile>,
    /// `[[particles]]`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub particles: Vec<ParticleFile>,
    /// `[[walls]]`: the sliding walls.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub walls: Vec<WallFile>,
    /// `[inflow]`: a through-flow channel.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inflow: Option<InflowFile>,
    /// `[[injections]]`: particles entering a through-flow during the run.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub injections: Vec<InjectionFile>,
    /// `[gravity]`.
    #[serde(default)]
    pub gravity: GravityFile,
    /// `[time]`.
    #[serde(default)]
    pub time: TimeFile,
    /// `[solver]`.
    #[serde(default)]
    pub solver: SolverFile,
    /// `[output]`.
    #[serde(default)]
    pub output: OutputFile,
}

/// `[domain]`: the box (m) and its cells; grading towards electrode edges (1 = uniform).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct DomainFile {
    /// Box size `[Lx, Ly, Lz]` (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<[f64; 3]>,
    /// Cells along x, y, z (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cells: Option<[i64; 3]>,
    /// Grading of the cells towards electrode edges (1 = uniform; default 1).
    #[serde(default = "one")]
    pub grading: f64,
}

fn one() -> f64 {
    1.0
}

/// `[fluid]`: density (kg/m^3), viscosity (Pa s), relative permittivity, conductivity (S/m).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct FluidFile {
    /// Density (kg/m^3).
    pub density: f64,
    /// Dynamic viscosity (Pa s).
    pub viscosity: f64,
    /// Relative permittivity.
    pub permittivity: f64,
    /// Conductivity (S/m; default 0).
    pub conductivity: f64,
}

impl Default for FluidFile {
    fn default() -> Self {
        FluidFile {
            density: DEFAULT_FLUID_DENSITY,
            viscosity: DEFAULT_FLUID_VISCOSITY,
            permittivity: DEFAULT_FLUID_PERMITTIVITY,
            conductivity: 0.0,
        }
    }
}

/// `[field]`: frequency (Hz, 0 = DC) and the electrode-edge correction.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct FieldFile {
    /// Frequency (Hz; 0 = DC).
    pub frequency: f64,
    /// Move electrode edges inside a wall inwards to cancel the edge singularity's leading
    /// error (default true).
    pub edge_correction: bool,
}

impl Default for FieldFile {
    fn default() -> Self {
        FieldFile {
            frequency: 0.0,
            edge_correction: true,
        }
    }
}

/// `[[electrodes]]`: the wall, its extent along the two tangential axes ([lo, hi] m; the whole
/// wall where omitted), the voltage (V, RMS when AC) and the phase (degrees).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ElectrodeFile {
    /// The wall: "x-", "x+", "y-", "y+", "z-" or "z+" (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall: Option<String>,
    /// Extent along x, `[lo, hi]` (m; a tangential axis omitted is the whole wall).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<[f64; 2]>,
    /// Extent along y, `[lo, hi]` (m; a tangential axis omitted is the whole wall).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<[f64; 2]>,
    /// Extent along z, `[lo, hi]` (m; a tangential axis omitted is the whole wall).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<[f64; 2]>,
    /// Voltage (V, RMS when AC; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voltage: Option<f64>,
    /// Phase (degrees; default 0).
    #[serde(default)]
    pub phase: f64,
}

/// `[[electrode_arrays]]`: `count` strips on `wall`, repeating along the tangential `axis`
/// from the first strip's lower edge `first` with `width` and `gap` (m), the other tangential
/// axis's extent as for an electrode (the whole wall where omitted); the strips take
/// `voltages` (V, RMS when AC) and `phases` (degrees; default all 0) in turn, cycled
/// (interdigitated: [+V, -V]; travelling wave: phases [0, 90, 180, 270]).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ElectrodeArrayFile {
    /// The wall (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall: Option<String>,
    /// The tangential axis the strips repeat along: "x", "y" or "z" (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axis: Option<String>,
    /// The first strip's lower edge along `axis` (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first: Option<f64>,
    /// Each strip's width along `axis` (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub width: Option<f64>,
    /// The gap between neighbouring strips (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gap: Option<f64>,
    /// How many strips (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<i64>,
    /// Extent along x of every strip where x is the other tangential axis (m).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x: Option<[f64; 2]>,
    /// Extent along y, as `x`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub y: Option<[f64; 2]>,
    /// Extent along z, as `x`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z: Option<[f64; 2]>,
    /// The strips' voltages, cycled (V; required, at least one).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub voltages: Vec<f64>,
    /// The strips' phases, cycled (degrees; default [0]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub phases: Vec<f64>,
}

/// `[[particles]]`: centre (m), radius (m), density (kg/m^3; the fluid's when omitted),
/// relative permittivity and conductivity (S/m) of the core, applied force (N) and torque
/// (N m), and its shells.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ParticleFile {
    /// Centre (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub center: Option<[f64; 3]>,
    /// Radius (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f64>,
    /// Density (kg/m^3; the fluid's when omitted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub density: Option<f64>,
    /// Relative permittivity of the core (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub permittivity: Option<f64>,
    /// Conductivity of the core (S/m; default 0).
    #[serde(default)]
    pub conductivity: f64,
    /// Applied external force (N; default 0).
    #[serde(default)]
    pub external_force: [f64; 3],
    /// Applied external torque (N m; default 0).
    #[serde(default)]
    pub external_torque: [f64; 3],
    /// Shells around the core, outermost first.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub shells: Vec<ShellFile>,
    /// The population label (default "").
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub population: String,
}

/// `[[particles.shells]]`, outermost first: thickness (m), relative permittivity,
/// conductivity (S/m).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ShellFile {
    /// Thickness (m; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub thickness: Option<f64>,
    /// Relative permittivity (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub permittivity: Option<f64>,
    /// Conductivity (S/m; default 0).
    #[serde(default)]
    pub conductivity: f64,
}

/// `[[walls]]`: a wall sliding in its plane with `velocity` (m/s).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct WallFile {
    /// The wall: "x-", "x+", "y-", "y+", "z-" or "z+" (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall: Option<String>,
    /// Velocity (m/s; required; its normal component must be 0).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity: Option<[f64; 3]>,
}

/// `[inflow]`: the inlet wall and either the mean velocity (m/s) or the flow rate (m^3/s);
/// the opposite wall is the outlet.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct InflowFile {
    /// The inlet: "x-", "x+", "y-", "y+", "z-" or "z+" (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall: Option<String>,
    /// Mean velocity over the inlet (m/s; this or `flow_rate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mean_velocity: Option<f64>,
    /// Flow rate through the inlet (m^3/s; this or `mean_velocity`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flow_rate: Option<f64>,
}

/// `[[injections]]`: the template (`[injections.particle]`, the keys of `[[particles]]`), the
/// first entry's time (s), the period (s) and the count of a stream.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct InjectionFile {
    /// The first entry (s; required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time: Option<f64>,
    /// Between entries (s; required with count > 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub period: Option<f64>,
    /// How many enter (default 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub count: Option<i64>,
    /// The particle that enters (required).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub particle: Option<ParticleFile>,
}

/// `[gravity]`: the acceleration (m/s^2; none when omitted).
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GravityFile {
    /// Acceleration (m/s^2; default 0).
    pub acceleration: [f64; 3],
}

/// `[time]`: the step and the end (s).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct TimeFile {
    /// Time step (s).
    pub dt: f64,
    /// End time (s).
    pub end: f64,
}

impl Default for TimeFile {
    fn default() -> Self {
        TimeFile {
            dt: DEFAULT_DT,
            end: DEFAULT_END,
        }
    }
}

/// `[solver]`: the force model, the MST integral, the Stokes solver and its tolerance (the
/// solver's default when omitted: `super::default_stokes_rtol`), the potential's tolerance. The choices are names,
/// checked against their lists by `super::check`.
#[derive(Debug, Clone, Default, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SolverFile {
    /// Force model: "mst", "pd" or "none".
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force: Option<String>,
    /// Maxwell-stress integral: "patch", "shell" or "surface" (see `super::MstChoice`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mst: Option<String>,
    /// Stokes solver (see `super::StokesChoice` for the names).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stokes: Option<String>,
    /// Relative tolerance of the Stokes step (the solver's default when omitted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stokes_rtol: Option<f64>,
    /// Relative residual of every potential solve (each solve's default when omitted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub potential_rtol: Option<f64>,
    /// Relative tolerance of the DLM step's multiplier CG (1e-10 when omitted).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dlm_rtol: Option<f64>,
}

/// `[output]`: steps between flow snapshots and between checkpoints.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputFile {
    /// Steps between flow snapshots.
    pub every: i64,
    /// Steps between checkpoints (0: only at the end and when interrupted).
    pub checkpoint_every: i64,
}

impl Default for OutputFile {
    fn default() -> Self {
        OutputFile {
            every: DEFAULT_OUTPUT_EVERY,
            checkpoint_every: super::DEFAULT_CHECKPOINT_EVERY as i64,
        }
    }
}

impl ScenarioFile {
    /// The file that gives `sc` (every value explicit).
    pub fn from_scenario(sc: &super::Scenario) -> ScenarioFile {
        let d = &sc.domain;
        ScenarioFile {
            title: sc.title.clone(),
            domain: Some(DomainFile {
                size: Some(d.size),
                cells: Some(d.cells.map(|c| c as i64)),
                grading: d.grading,
            }),
            fluid: FluidFile {
                density: sc.fluid.density,
                viscosity: sc.fluid.viscosity,
                permittivity: sc.fluid.permittivity,
                conductivity: sc.fluid.conductivity,
            },
            field: FieldFile {
                frequency: sc.field.frequency,
                edge_correction: sc.field.edge_correction,
            },
            electrodes: sc
                .electrodes
                .iter()
                .map(|e| {
                    let n = e.wall.axis();
                    let along = |k: usize| (k != n).then_some(e.extent[k]);
                    ElectrodeFile {
                        wall: Some(e.wall.name().to_string()),
                        x: along(0),
                        y: along(1),
                        z: along(2),
                        voltage: Some(e.voltage),
                        phase: e.phase_deg,
                    }
                })
                .collect(),
            electrode_arrays: Vec::new(),
            particles: sc.particles.iter().map(particle_file).collect(),
            injections: sc
                .injections
                .iter()
                .map(|j| InjectionFile {
                    time: Some(j.time),
                    period: (j.count > 1).then_some(j.period),
                    count: Some(j.count as i64),
                    particle: Some(particle_file(&j.particle)),
                })
                .collect(),
            walls: sc
                .walls
                .iter()
                .map(|w| WallFile {
                    wall: Some(w.wall.name().to_string()),
                    velocity: Some(w.velocity),
                })
                .collect(),
            inflow: sc.inflow.map(|i| InflowFile {
                wall: Some(i.wall.name().to_string()),
                mean_velocity: Some(i.mean_velocity),
                flow_rate: None,
            }),
            gravity: GravityFile {
                acceleration: sc.gravity,
            },
            time: TimeFile {
                dt: sc.time.dt,
                end: sc.time.end,
            },
            solver: SolverFile {
                force: Some(sc.solver.force.name().to_string()),
                mst: Some(sc.solver.mst.name().to_string()),
                stokes: Some(sc.solver.stokes.name().to_string()),
                stokes_rtol: Some(sc.solver.stokes_rtol),
                potential_rtol: sc.solver.potential_rtol,
                dlm_rtol: Some(sc.solver.dlm_rtol),
            },
            output: OutputFile {
                every: sc.output.every as i64,
                checkpoint_every: sc.output.checkpoint_every as i64,
            },
        }
    }
}

/// The file form of a particle (every value explicit).
fn particle_file(p: &super::Particle) -> ParticleFile {
    ParticleFile {
        center: Some(p.center),
        radius: Some(p.radius),
        density: Some(p.density),
        permittivity: Some(p.permittivity),
        conductivity: p.conductivity,
        external_force: p.external_force,
        external_torque: p.external_torque,
        population: p.population.clone(),
        shells: p
            .shells
            .iter()
            .map(|s| ShellFile {
                thickness: Some(s.thickness),
                permittivity: Some(s.permittivity),
                conductivity: s.conductivity,
            })
            .collect(),
    }
}
