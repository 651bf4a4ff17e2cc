//! The `depsim` command line: parse, run the command, report. Exit status 0 success, 1 a
//! check or run failed, 2 bad input (nothing run, nothing written).

use clap::{Parser, Subcommand};
use depsim::app;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "depsim",
    version,
    about = "Direct numerical simulation of dielectric particles in the non-uniform electric field of a microfluidic device",
    long_about = "depsim solves the electric field of a microfluidic device with dielectric particles in it \
(P2 finite elements, multigrid), and (in later versions) the flow and particle motion of the paper \
by Amah, Janjua & Singh. Scenario files are TOML in SI units: see scenarios/ and the README.\n\n\
Exit status: 0 success, 1 a check or run failed, 2 bad input (nothing run, nothing written)."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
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
    },
    /// Run the verification cases (computed vs reference, tolerance, pass/fail); exit status 1
    /// if any fails.
    #[command(
        after_help = "Cases: p2-interpolation, manufactured, sphere-uniform, cut-cell, side-wall-2d, cage-2d, edge-correction, cage-symmetry.\n\
Without CASE all run (about a minute here). The recorded table is docs/VALIDATION.md.\n\nExamples:\n  depsim validate\n  depsim validate manufactured cage-2d --json"
    )]
    Validate {
        /// Cases to run (default: all).
        cases: Vec<String>,
        /// Print the table as JSON on standard output.
        #[arg(long)]
        json: bool,
    },
    /// Benchmark the potential solver: per-phase times of the cold solve and of a warm re-solve
    /// after the particle moved a tenth of a cell (DEP cage, one particle).
    #[command(
        after_help = "Example:\n  depsim bench --cells 32x16x32,40x20x40\n\nThe recorded numbers are docs/BENCHMARKS.md."
    )]
    Bench {
        /// Comma-separated meshes NXxNYxNZ.
        #[arg(long, default_value = "32x16x32,40x20x40")]
        cells: String,
        /// Repetitions of each measurement (the fastest is reported with the median).
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Print the results as JSON on standard output.
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Field {
            scenario,
            out,
            probe,
            json,
            overwrite,
        } => app::field(&app::FieldArgs {
            scenario,
            out,
            probes: probe,
            json,
            overwrite,
        }),
        Command::Validate { cases, json } => depsim::validate::run(&cases, json),
        Command::Bench {
            cells,
            repeat,
            json,
        } => depsim::bench::run(&cells, repeat, json),
    };
    if let Err(e) = result {
        eprintln!("error: {e}");
        std::process::exit(e.code);
    }
}
