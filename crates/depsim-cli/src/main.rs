//! The `depsim` command line: parse, run the command, report. Exit status 0 success, 1 a
//! check or run failed, 2 bad input (nothing run, nothing written), 130 interrupted (Ctrl-C).

use clap::{Parser, Subcommand};
use depsim_cli::app;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "depsim",
    version,
    about = "Direct numerical simulation of dielectric particles in the non-uniform electric field of a microfluidic device",
    long_about = "depsim solves the electric field of a microfluidic device with dielectric particles in it \
(P2 finite elements, multigrid), the force on every particle (Maxwell stress and point dipole), and the flow and particle motion \
(P2-P1 Navier-Stokes, distributed Lagrange multipliers) of the paper by Amah, Janjua & Singh. Scenario files are TOML in SI units: see scenarios/ and the README.\n\n\
Exit status: 0 success, 1 a check or run failed, 2 bad input (nothing run, nothing written), \
130 interrupted by Ctrl-C (`depsim run --resume DIR` continues)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// The full simulation: flow (P2-P1 Navier-Stokes), particle motion (distributed Lagrange
    /// multipliers) and, unless solver.force = "none", the electric force on every particle at
    /// every step (Maxwell stress from a re-solved potential, or the point dipole).
    #[command(
        after_help = "Examples:\n  depsim run                                    # embedded default: DEP cage, one particle, coarse mesh\n  depsim run scenarios/cage.toml --force pd --out cage-pd\n  depsim run scenarios/couette_sphere.toml      # no field: a sphere spinning in shear flow\n  depsim run --resume cage-pd                   # continue a stopped run from its checkpoint\n\n\
Writes into DIR: trajectories.csv (t, id, x, y, z, u, v, w, wx, wy, wz, fx, fy, fz: SI units; f = the\n\
applied electric + external force), flow_NNNNNN.vtu every output.every steps with flow.pvd (open in\n\
ParaView), summary.json (scenario, per-phase timings, iterations, final state and fate of every\n\
particle, closest approach, status), checkpoint.bin every output.checkpoint_every steps (default\n\
100; 0 = only at the end) and at the end. Every file is written whole (temporary file, then rename).\n\n\
Ctrl-C finishes the step, writes the checkpoint, trajectories.csv and summary.json (\"interrupted\") and\n\
exits with status 130 (Ctrl-C twice: at once); `depsim run --resume DIR` continues to the end, with the\n\
same trajectory as an uninterrupted run. A failed solve stops the run with the step, phase and\n\
residual; the files written so far stay complete and summary.json says \"failed\"."
    )]
    Run {
        /// Scenario file (TOML); without it the embedded default (scenarios/run_default.toml).
        /// With --resume it may be omitted (the run's own is in its checkpoint); if given, it
        /// must be the run's.
        scenario: Option<PathBuf>,
        /// Output folder (default: <scenario name>-run). Refused if it exists and is not
        /// empty, unless --overwrite.
        #[arg(long, value_name = "DIR", conflicts_with = "resume")]
        out: Option<PathBuf>,
        /// Electric force model, overriding the scenario's solver.force.
        #[arg(long, value_parser = ["mst", "pd", "none"], conflicts_with = "resume")]
        force: Option<String>,
        /// Replace the files of an existing output folder.
        #[arg(long, conflicts_with = "resume")]
        overwrite: bool,
        /// Continue the run in DIR from its checkpoint (DIR/checkpoint.bin) to the scenario's
        /// end; scenario and force model are the run's.
        #[arg(long, value_name = "DIR")]
        resume: Option<PathBuf>,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Allow more than 1,000,000 time steps (time.end / time.dt; days of computing here).
        #[arg(long)]
        allow_long: bool,
        /// Tests: stop after step N exactly as Ctrl-C would (checkpoint, summary, exit 130).
        #[arg(long, value_name = "N", hide = true)]
        stop_after_step: Option<usize>,
        /// Tests: make the potential CG fail at step N (one iteration, no tolerance).
        #[arg(long, value_name = "N", hide = true)]
        fail_at_step: Option<usize>,
        /// Tests: make writing the output of step N fail (as a full disk would).
        #[arg(long, value_name = "N", hide = true)]
        fail_output_at_step: Option<usize>,
    },
    /// The paper's figure 4: run a scenario on several meshes and time steps, draw x(t) of one
    /// particle for all of them, tabulate the largest differences from the finest run.
    #[command(
        after_help = "Examples:\n  depsim convergence scenarios/paper/fig3a.toml --cells 32x16x32,40x20x40 --dt 2e-4,1e-4,0.5e-4 --out fig4\n  depsim convergence scenarios/paper/fig3a.toml --out fig4 \\\n      --runs 32x16x32@2e-4,32x16x32@1e-4,32x16x32@0.5e-4,40x20x40@1e-4   # the paper's four runs (hours here)\n  depsim convergence scenarios/paper/fig3a.toml --out fig4 --runs ... --resume   # continue a stopped study\n\nEach run has its own folder under --out (with the scenario it ran); x_t.png, convergence.csv (each run against the finest mesh at its smallest time step), convergence_pairs.csv (each run against the next smaller time step and the next finer mesh)."
    )]
    Convergence {
        /// Scenario file (TOML).
        scenario: PathBuf,
        /// Comma-separated meshes NXxNYxNZ.
        #[arg(long, default_value = "32x16x32,40x20x40")]
        cells: String,
        /// Comma-separated time steps (s).
        #[arg(long, default_value = "2e-4,1e-4,0.5e-4")]
        dt: String,
        /// The particle whose x(t) is compared (id as in trajectories.csv; the paper's particle 1 is 0).
        #[arg(long, default_value_t = 0)]
        particle: usize,
        /// Output folder.
        #[arg(long, default_value = "convergence")]
        out: PathBuf,
        /// Replace the files of an existing --out folder.
        #[arg(long, conflicts_with = "resume")]
        overwrite: bool,
        /// Run these NXxNYxNZ@DT pairs (comma-separated) instead of every combination of --cells and --dt.
        #[arg(long, conflicts_with_all = ["cells", "dt"])]
        runs: Option<String>,
        /// Continue a study in an existing --out: complete runs are reused, the others resumed from their checkpoints.
        #[arg(long)]
        resume: bool,
    },
    /// Compare runs (e.g. PD against MST, paper figs. 9-11): z(t) and w(t) of their particles
    /// in one picture each, final positions and arrival times.
    #[command(
        after_help = "Example:\n  depsim run scenarios/paper/fig9_mst.toml --out fig9-mst\n  depsim run scenarios/paper/fig9_pd.toml --out fig9-pd\n  depsim compare fig9-mst fig9-pd --out fig9-compare\n  depsim compare e1-32 e1-40 --mark-w -0.036 --out e1-compare   (a measured settling velocity)"
    )]
    Compare {
        /// Run folders (each with trajectories.csv and summary.json); the first is drawn solid.
        #[arg(required = true, num_args = 2..)]
        runs: Vec<PathBuf>,
        /// Only this particle (id as in trajectories.csv).
        #[arg(long)]
        particle: Option<usize>,
        /// Output folder for z_t.png and w_t.png.
        #[arg(long, default_value = "compare")]
        out: PathBuf,
        /// Replace the files of an existing --out folder.
        #[arg(long)]
        overwrite: bool,
        /// Draw a dashed line across w(t) at this z velocity (m/s; negative is downwards),
        /// e.g. a measured settling velocity.
        #[arg(long, allow_hyphen_values = true)]
        mark_w: Option<f64>,
    },
    /// The dimensionless groups of the paper (eqs. 24-25) for every particle: beta (Re K),
    /// U*, Re, P1-P4, PE, L/a.
    #[command(
        after_help = "E0 = (largest voltage difference) / L with L = Lx; U* = 2 eps0 eps_c |beta| a^2 E0^2 / (3 eta L).\n\
Examples:\n  depsim params scenarios/cage.toml\n  depsim params scenarios/side_wall.toml --json"
    )]
    Params {
        /// Scenario file (TOML); without it the embedded default of `depsim run`.
        scenario: Option<PathBuf>,
        /// Print JSON on standard output.
        #[arg(long)]
        json: bool,
    },
    /// Solve the electric potential with the particles at their initial positions; print
    /// probe values; write the fields (.vtu for ParaView) and mid-plane pictures (PNG).
    #[command(
        after_help = "Examples:\n  depsim field                                  # embedded default: DEP cage, one particle (paper fig. 8)\n  depsim field scenarios/side_wall.toml --out sw --probe 2e-4,2.5e-4,7e-4\n  depsim field scenarios/cage_empty.toml --json > cage.json\n\n\
Writes into DIR: field.vtu (phi, E, |E|, log10|E|, grad|E|^2 at the P2 nodes, eps per tetrahedron),\n\
log_e.png (isolines of log10|E| on y = Ly/2), grad_e2.png (grad|E|^2 arrows over its magnitude), field.json."
    )]
    Field {
        /// Scenario file (TOML); without it the embedded DEP cage with one particle.
        scenario: Option<PathBuf>,
        /// Output folder (default: <scenario name>-field). Refused if it exists and is not
        /// empty, unless --overwrite.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// A point X,Y,Z in metres at which to report phi, E, |E| and grad|E|^2; repeatable.
        #[arg(long, value_name = "X,Y,Z", allow_hyphen_values = true)]
        probe: Vec<String>,
        /// Print the result as JSON on standard output (and nothing else there).
        #[arg(long)]
        json: bool,
        /// Replace the files of an existing output folder.
        #[arg(long)]
        overwrite: bool,
        /// On MPI ranks: solve to this relative residual (default: the scenario's
        /// `[solver] potential_rtol`, else 1e-8).
        #[arg(long, value_name = "RTOL", hide = true)]
        rtol: Option<f64>,
        /// On MPI ranks, tests: gather the potential on rank 0, solve serially there, fail if
        /// the largest nodal difference relative to max |phi| exceeds BOUND.
        #[arg(long, value_name = "BOUND", hide = true)]
        check_serial: Option<f64>,
    },
    /// The Clausius-Mossotti factor K(f) of one particle in the liquid (paper eq. 10): Re K
    /// (beta: > 0 positive DEP, < 0 negative DEP) and Im K against frequency, the limits
    /// f -> 0 and f -> infinity, the crossover frequencies (Re K = 0); cm.csv and cm.png.
    #[command(
        after_help = "The particle is particles[N] of SCENARIO (default: the first; without SCENARIO the embedded\n\
DEP cage), or, with --permittivity, one given on the command line (--conductivity default 0; --radius\n\
and --shell for a shelled sphere, shells outermost first, as [[particles.shells]] in a scenario).\n\
The liquid is the scenario's [fluid] (permittivity 1, conductivity 0 by default), changed by\n\
--medium-permittivity / --medium-conductivity. Permittivities are relative, conductivities in S/m.\n\n\
Examples:\n  depsim cm scenarios/cage.toml                 # non-conducting media: K real and constant\n  \
depsim cm --permittivity 2.55 --conductivity 0.02 --medium-permittivity 78 --medium-conductivity 1e-3\n  \
depsim cm --permittivity 60 --conductivity 0.5 --radius 5e-6 --shell 5e-9,8.7,1e-8 \\\n            \
--medium-permittivity 78 --medium-conductivity 0.01 --out cell-cm      # a cell: two crossovers\n  \
depsim cm my.toml --particle 1 --fmin 1e3 --fmax 1e9 --json > cm.json\n\n\
Writes into DIR: cm.csv (f [Hz], re_k, im_k), cm.png (Re K and Im K on a log frequency axis, the\n\
crossovers marked), cm.json (the same as --json prints)."
    )]
    Cm {
        /// Scenario file (TOML); without it the embedded DEP cage.
        scenario: Option<PathBuf>,
        /// Which particle of the scenario (0-based).
        #[arg(long, value_name = "N")]
        particle: Option<usize>,
        /// A particle given on the command line: its (core's) relative permittivity.
        #[arg(long, value_name = "E", allow_hyphen_values = true)]
        permittivity: Option<f64>,
        /// Its (core's) conductivity in S/m (default 0); needs --permittivity.
        #[arg(long, value_name = "S", allow_hyphen_values = true)]
        conductivity: Option<f64>,
        /// Its radius in m (needed with --shell); needs --permittivity.
        #[arg(long, value_name = "A", allow_hyphen_values = true)]
        radius: Option<f64>,
        /// A shell THICKNESS,PERMITTIVITY[,CONDUCTIVITY] (m, relative, S/m); repeatable,
        /// outermost first; needs --permittivity and --radius.
        #[arg(long, value_name = "T,E,S", allow_hyphen_values = true)]
        shell: Vec<String>,
        /// The liquid's relative permittivity (default: the scenario's).
        #[arg(long, value_name = "E", allow_hyphen_values = true)]
        medium_permittivity: Option<f64>,
        /// The liquid's conductivity in S/m (default: the scenario's).
        #[arg(long, value_name = "S", allow_hyphen_values = true)]
        medium_conductivity: Option<f64>,
        /// Lowest frequency (Hz).
        #[arg(long, default_value_t = 1e2, allow_hyphen_values = true)]
        fmin: f64,
        /// Highest frequency (Hz).
        #[arg(long, default_value_t = 1e10, allow_hyphen_values = true)]
        fmax: f64,
        /// Number of frequencies, evenly spaced in log f.
        #[arg(long, default_value_t = 400)]
        points: usize,
        /// Output folder (default: <scenario name>-cm, or particle-cm for a command-line
        /// particle). Refused if it exists and is not empty, unless --overwrite.
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
        /// Print the result as JSON on standard output (and nothing else there).
        #[arg(long)]
        json: bool,
        /// Replace the files of an existing output folder.
        #[arg(long)]
        overwrite: bool,
    },
    /// Run the verification cases (computed vs reference, tolerance, pass/fail); exit status 1
    /// if any fails.
    #[command(
        after_help = "Cases: p2-interpolation, manufactured, recovery, sphere-uniform, cut-cell, side-wall-2d, cage-2d, edge-correction, cage-symmetry, force-linear-field, force-quadratic-field, force-pair,\n\
force-single-sphere, cm-factor, ac, ac-shelled-crossover, ac-travelling-wave, stokes, flow-momentum, flow-couette-spin, flow-torque; long (with --full, or by name): force-near-edge, ac-lossy-bead, ac-electrorotation-spin, settling-ten-cate, settling-ten-cate-fine (about 1 h), settling-haberman.\n\
Without CASE all but the long ones run. The recorded table is docs/VALIDATION.md.\n\nExamples:\n  depsim validate\n  depsim validate manufactured cage-2d --json\n  depsim validate settling-ten-cate"
    )]
    Validate {
        /// Cases to run (default: all).
        cases: Vec<String>,
        /// Print the table as JSON on standard output.
        #[arg(long)]
        json: bool,
        /// Also run the long cases (settling spheres: tens of minutes).
        #[arg(long)]
        full: bool,
    },
    /// A parameter study: the runs of a sweep file (a base scenario and values of its keys by
    /// path, as a grid or a list) in run folders with a manifest, run here --jobs at a time
    /// (what is completed is kept, what was interrupted resumed), or as a Slurm job array;
    /// --collect gathers every run's particles into one CSV.
    #[command(
        after_help = "Sweep file:\n  scenario = \"../scenarios/cage.toml\"   # relative to the sweep file\n  [grid]                                  # every combination; or [[runs]] one table each\n  \"field.frequency\" = [1e5, 1e6]\n  \"particles[*].radius\" = [4e-5, 5e-5]\n\nExamples:\n  depsim sweep study.toml --out study --jobs 2\n  depsim sweep study.toml --out study --slurm     (then: sbatch study/sweep.slurm)\n  depsim sweep --collect study                    (study/sweep.csv)"
    )]
    Sweep {
        /// The sweep file (TOML).
        #[arg(required_unless_present = "collect")]
        sweep: Option<PathBuf>,
        /// The sweep's folder: run-0000, ... , manifest.jsonl.
        #[arg(long, value_name = "DIR", required_unless_present = "collect")]
        out: Option<PathBuf>,
        /// Runs at once here (each with the threads divided among them).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// Write DIR/sweep.slurm (a job array, one task per run) instead of running.
        #[arg(long, conflicts_with_all = ["jobs", "task"])]
        slurm: bool,
        /// Run only run I (what a job array's task runs).
        #[arg(long, value_name = "I")]
        task: Option<usize>,
        /// Gather the runs of the sweep folder DIR into DIR/sweep.csv.
        #[arg(long, value_name = "DIR", conflicts_with_all = ["sweep", "out", "slurm", "task"])]
        collect: Option<PathBuf>,
    },
    /// Benchmark the potential solver: per-phase times of the cold solve and of a warm re-solve
    /// after the particle moved a tenth of a cell (DEP cage, one particle).
    #[command(
        after_help = "Examples:\n  depsim bench --cells 32x16x32,40x20x40\n  depsim bench --step --cells 16x8x16,32x16x32 --stokes minres,uzawa --steps 5\n  depsim bench --measure list\n  depsim bench --measure multigrid-poisson\n\nThe recorded numbers are docs/BENCHMARKS.md."
    )]
    Bench {
        /// Comma-separated meshes NXxNYxNZ.
        #[arg(long, default_value = "32x16x32,40x20x40")]
        cells: String,
        /// Repetitions of each measurement (the fastest is reported with the median); with
        /// --step, only with --threads (rounds).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Print the results as JSON on standard output.
        #[arg(long)]
        json: bool,
        /// Benchmark the coupled time step instead (DEP cage, two particles, MST force):
        /// seconds per step by phase, iterations, peak memory, growth with the mesh.
        #[arg(long)]
        step: bool,
        /// With --step: steps per measurement (from rest).
        #[arg(long, default_value_t = 5)]
        steps: usize,
        /// With --step: Stokes solvers to compare, comma-separated (gmres: the time loop's,
        /// minres, uzawa, minres-plain: MINRES without the particle blocks and the extrapolated
        /// start, minres-f64: MINRES with the Chebyshev polynomial in f64, separate passes).
        #[arg(long, default_value = "gmres")]
        stokes: String,
        /// With --step: the fields to compare, comma-separated: real (the DEP cage as it is)
        /// and ac (the same cage in a conducting liquid at 1 MHz, electrodes in quadrature,
        /// lossy beads: the complex potential re-solved every step).
        #[arg(long, default_value = "real")]
        field: String,
        /// With --step: thread counts to compare, comma-separated (say 1,2): each measurement
        /// on pools of those sizes, --repeat alternated rounds, the fastest and the median of
        /// each phase and the speed-up from the first count to the last, beside the STREAM
        /// triad bandwidth measured on the same pool before each round (its gain is the
        /// memory-bound phases' ceiling).
        #[arg(long, requires = "step")]
        threads: Option<String>,
        /// Benchmark one cold generalised Stokes solve instead (alpha h^2/nu = 10, rtol 1e-8,
        /// set-up included), MINRES and Uzawa; the problem of bench/peers/.
        #[arg(long, conflicts_with = "step")]
        stokes_cold: bool,
        /// Measure the hardware limits instead: STREAM-like bandwidth, the CSR product and the
        /// velocity pass against it, and 1 against all threads for the kernels and the cold
        /// potential and Stokes solves.
        #[arg(long, conflicts_with_all = ["step", "stokes_cold"])]
        limits: bool,
        /// Run one of the measurements behind documented choices instead (`list` names them
        /// with what each measures and how long it takes): a table on standard output.
        #[arg(long, value_name = "NAME", conflicts_with_all = ["step", "stokes_cold", "limits", "json"])]
        measure: Option<String>,
    },
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Params { scenario, json } => depsim_cli::params::run(scenario, json),
        Command::Convergence {
            scenario,
            cells,
            dt,
            particle,
            out,
            overwrite,
            runs,
            resume,
        } => depsim_cli::convergence::run(&depsim_cli::convergence::Study {
            scenario: &scenario,
            cells: &cells,
            dts: &dt,
            runs: runs.as_deref(),
            particle,
            out: &out,
            overwrite,
            resume,
        }),
        Command::Compare {
            runs,
            particle,
            out,
            overwrite,
            mark_w,
        } => depsim_cli::pictures::compare(&runs, particle, &out, overwrite, mark_w),
        Command::Run {
            scenario,
            out,
            force,
            overwrite,
            resume,
            quiet,
            allow_long,
            stop_after_step,
            fail_at_step,
            fail_output_at_step,
        } => run(&depsim_cli::run::RunArgs {
            scenario,
            out,
            force: force.map(|f| match f.as_str() {
                "mst" => depsim::scenario::ForceModel::Mst,
                "pd" => depsim::scenario::ForceModel::Pd,
                _ => depsim::scenario::ForceModel::None,
            }),
            overwrite,
            quiet,
            allow_long,
            resume,
            stop_after_step,
            fail_at_step,
            fail_output_at_step,
            silent: false,
        }),
        Command::Field {
            scenario,
            out,
            probe,
            json,
            overwrite,
            rtol,
            check_serial,
        } => {
            let args = app::FieldArgs {
                scenario,
                out,
                probes: probe,
                json,
                overwrite,
            };
            field(&args, rtol, check_serial)
        }
        Command::Cm {
            scenario,
            particle,
            permittivity,
            conductivity,
            radius,
            shell,
            medium_permittivity,
            medium_conductivity,
            fmin,
            fmax,
            points,
            out,
            json,
            overwrite,
        } => depsim_cli::cm::run(&depsim_cli::cm::CmArgs {
            scenario,
            particle,
            permittivity,
            conductivity,
            radius,
            shells: shell,
            medium_permittivity,
            medium_conductivity,
            fmin,
            fmax,
            points,
            out,
            json,
            overwrite,
        }),
        Command::Sweep {
            sweep,
            out,
            jobs,
            slurm,
            task,
            collect,
        } => match (collect, sweep, out) {
            (Some(dir), _, _) => depsim_cli::sweep::collect(&dir),
            (None, Some(sweep), Some(out)) => {
                depsim_cli::sweep::run(&sweep, &out, jobs, slurm, task)
            }
            _ => Err(depsim_cli::app::AppError::input(
                "sweep: give SWEEP and --out DIR, or --collect DIR",
            )),
        },
        Command::Validate { cases, json, full } => depsim_cli::validate::run(&cases, json, full),
        Command::Bench {
            cells,
            repeat,
            json,
            step,
            steps,
            stokes,
            field,
            threads,
            stokes_cold,
            limits,
            measure,
        } => {
            if let Some(name) = measure {
                depsim_cli::measure::run(&name)
            } else if limits {
                depsim_cli::bench::run_limits(&cells, json)
            } else if stokes_cold {
                depsim_cli::bench::run_stokes_cold(&cells, repeat, json)
            } else if step {
                depsim_cli::bench::run_step(
                    &cells,
                    steps,
                    &stokes,
                    &field,
                    threads.as_deref(),
                    repeat,
                    json,
                )
            } else {
                depsim_cli::bench::run(&cells, repeat, json)
            }
        }
    };
    if let Err(e) = result {
        if e.message.is_empty() {
            // Another MPI rank printed the message (depsim_cli::distributed).
        } else if e.code == 130 {
            eprintln!("{e}"); // interrupted on request: not an error
        } else {
            eprintln!("error: {e}");
        }
        std::process::exit(e.code);
    }
}

/// `depsim field`: on MPI ranks when started by mpirun (with the feature `mpi`), else serial.
fn field(
    args: &app::FieldArgs,
    rtol: Option<f64>,
    check_serial: Option<f64>,
) -> Result<(), app::AppError> {
    #[cfg(feature = "mpi")]
    if depsim_cli::distributed::launched_by_mpirun() {
        let extra = depsim_cli::distributed::MpiFieldArgs { rtol, check_serial };
        return depsim_cli::distributed::field(args, &extra);
    }
    if rtol.is_some() || check_serial.is_some() {
        return Err(app::AppError::input(
            "--rtol and --check-serial are for depsim field on MPI ranks (a build with --features mpi, under mpirun)",
        ));
    }
    app::field(args)
}

/// `depsim run`: a scenario without particles on MPI ranks when started by mpirun (with the
/// feature `mpi`; one with particles refused on more than one rank), else serial.
fn run(args: &depsim_cli::run::RunArgs) -> Result<(), app::AppError> {
    #[cfg(feature = "mpi")]
    if depsim_cli::distributed::launched_by_mpirun() {
        if let Some(r) = depsim_cli::mpi_run::run(args) {
            return r;
        }
    }
    depsim_cli::run::run(args)
}
