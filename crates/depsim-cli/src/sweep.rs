//! `depsim sweep SWEEP.toml --out DIR`: a parameter study. The sweep file names a base
//! scenario and the values of any of its keys, by path (`field.frequency`,
//! `electrodes[0].voltage`, `particles[*].radius`), as a grid (every combination) or a list of
//! runs. The sweep expands into run folders `DIR/run-0000`, ... each with its scenario, and
//! `DIR/manifest.jsonl`, one line per run (its parameters, the depsim version and git
//! commit); every scenario is checked before anything is written. Then either the runs go
//! here, `--jobs N` at a time, or `--slurm` writes `DIR/sweep.slurm`, a job array whose task
//! `i` is `depsim sweep SWEEP.toml --out DIR --task i`. A sweep started again runs only what
//! is missing: a completed run is kept, an interrupted one resumed from its checkpoint.
//! `depsim sweep --collect DIR` writes `DIR/sweep.csv`: per run and particle, the parameters
//! beside the status, the fate, the arrival time and the final position.

use crate::app::{write_whole, AppError};
use depsim::scenario::Scenario;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// The most runs one sweep expands to.
pub const MAX_RUNS: usize = 10_000;

/// A sweep file.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    /// The base scenario, relative to the sweep file.
    scenario: PathBuf,
    /// Values per key path: every combination is a run.
    #[serde(default)]
    grid: Option<toml::Table>,
    /// Or the runs one by one: key path -> value.
    #[serde(default)]
    runs: Option<Vec<toml::Table>>,
}

/// One run of a sweep: its folder name, its parameters (key path and value, sorted by key
/// path) and its scenario.
#[derive(Debug, Clone)]
pub struct SweepRun {
    pub name: String,
    pub parameters: Vec<(String, toml::Value)>,
    pub scenario_toml: String,
}

/// One step of a key path.
#[derive(Debug, Clone, PartialEq)]
enum Step {
    Key(String),
    Index(usize),
    Every,
}

/// `electrodes[0].voltage` -> Key(electrodes), Index(0), Key(voltage).
fn parse_path(path: &str) -> Result<Vec<Step>, String> {
    let bad = |why: &str| {
        format!(
            "{path}: {why}; a key path is keys joined by '.', each optionally followed by [i] \
             or [*] (e.g. field.frequency, electrodes[0].voltage, particles[*].radius)"
        )
    };
    let mut steps = Vec::new();
    for part in path.split('.') {
        let (key, rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if key.is_empty() || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            return Err(bad(&format!("`{part}` is not a key")));
        }
        steps.push(Step::Key(key.to_string()));
        let mut rest = rest;
        while !rest.is_empty() {
            let close = rest.find(']').ok_or_else(|| bad("an unclosed ["))?;
            let inner = &rest[1..close];
            if inner == "*" {
                steps.push(Step::Every);
            } else {
                let i = inner
                    .parse::<usize>()
                    .map_err(|_| bad(&format!("[{inner}] is not an index")))?;
                steps.push(Step::Index(i));
            }
            rest = &rest[close + 1..];
            if !rest.is_empty() && !rest.starts_with('[') {
                return Err(bad(&format!("`{rest}` after ]")));
            }
        }
    }
    Ok(steps)
}

/// Sets the value at `steps` in `v` (a missing last key of a table is added; the scenario's
/// own checks then name a misspelt one).
fn set_path(
    v: &mut toml::Value,
    steps: &[Step],
    value: &toml::Value,
    path: &str,
) -> Result<(), String> {
    let Some((first, rest)) = steps.split_first() else {
        *v = value.clone();
        return Ok(());
    };
    match first {
        Step::Key(k) => {
            let t = v
                .as_table_mut()
                .ok_or_else(|| format!("{path}: `{k}` is not in a table of the scenario"))?;
            if rest.is_empty() {
                t.insert(k.clone(), value.clone());
                return Ok(());
            }
            if !t.contains_key(k) {
                if matches!(rest[0], Step::Key(_)) {
                    t.insert(k.clone(), toml::Value::Table(toml::Table::new()));
                } else {
                    return Err(format!("{path}: the scenario has no `{k}` list"));
                }
            }
            set_path(t.get_mut(k).expect("present"), rest, value, path)
        }
        Step::Index(i) => {
            let a = v
                .as_array_mut()
                .ok_or_else(|| format!("{path}: [{i}] of something that is not a list"))?;
            let n = a.len();
            let e = a.get_mut(*i).ok_or_else(|| {
                format!("{path}: index {i} is past the scenario's list of {n} (indices from 0)")
            })?;
            set_path(e, rest, value, path)
        }
        Step::Every => {
            let a = v
                .as_array_mut()
                .ok_or_else(|| format!("{path}: [*] of something that is not a list"))?;
            if a.is_empty() {
                return Err(format!("{path}: [*] of an empty list"));
            }
            for e in a.iter_mut() {
                set_path(e, rest, value, path)?;
            }
            Ok(())
        }
    }
}

/// The runs of the sweep file at `path`, each scenario checked (an error names the run, its
/// parameters and the scenario's message).
pub fn expand(path: &Path) -> Result<(PathBuf, Vec<SweepRun>), AppError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| AppError::input(format!("{}: {e}", path.display())))?;
    let file: SweepFile = toml::from_str(&text)
        .map_err(|e| AppError::input(format!("{}: {}", path.display(), e.message())))?;
    let base_path = path.parent().unwrap_or(Path::new(".")).join(&file.scenario);
    let base_text = std::fs::read_to_string(&base_path).map_err(|e| {
        AppError::input(format!(
            "{}: scenario = {:?}: {e}",
            path.display(),
            file.scenario
        ))
    })?;
    let base: toml::Value = toml::from_str(&base_text)
        .map_err(|e| AppError::input(format!("{}: {}", base_path.display(), e.message())))?;
    let sets: Vec<Vec<(String, toml::Value)>> = match (file.grid, file.runs) {
        (Some(_), Some(_)) => {
            return Err(AppError::input(format!(
                "{}: give [grid] or [[runs]], not both",
                path.display()
            )))
        }
        (None, None) => {
            return Err(AppError::input(format!(
                "{}: no [grid] and no [[runs]]: nothing to sweep",
                path.display()
            )))
        }
        (Some(grid), None) => {
            let mut sets = vec![Vec::new()];
            for (key, values) in &grid {
                let values = values.as_array().filter(|a| !a.is_empty()).ok_or_else(|| {
                    AppError::input(format!(
                        "{}: grid.\"{key}\" = {values}: a non-empty list of values is allowed",
                        path.display()
                    ))
                })?;
                if sets.len() * values.len() > MAX_RUNS {
                    return Err(AppError::input(format!(
                        "{}: the grid has more than {MAX_RUNS} runs",
                        path.display()
                    )));
                }
                sets = sets
                    .into_iter()
                    .flat_map(|s| {
                        values.iter().map(move |v| {
                            let mut s = s.clone();
                            s.push((key.clone(), v.clone()));
                            s
                        })
                    })
                    .collect();
            }
            sets
        }
        (None, Some(runs)) => {
            if runs.is_empty() || runs.len() > MAX_RUNS {
                return Err(AppError::input(format!(
                    "{}: [[runs]] has {} runs; allowed 1..={MAX_RUNS}",
                    path.display(),
                    runs.len()
                )));
            }
            runs.into_iter().map(|t| t.into_iter().collect()).collect()
        }
    };
    let mut out = Vec::with_capacity(sets.len());
    for (i, params) in sets.into_iter().enumerate() {
        let name = format!("run-{i:04}");
        let mut v = base.clone();
        let described = describe(&params);
        for (key, value) in &params {
            let steps =
                parse_path(key).map_err(|e| AppError::input(format!("{}: {e}", path.display())))?;
            set_path(&mut v, &steps, value, key)
                .map_err(|e| AppError::input(format!("{}: {name}: {e}", path.display())))?;
        }
        let body = toml::to_string(&v).map_err(|e| AppError::failed(e.to_string()))?;
        let scenario_toml = format!(
            "# {name} of the sweep {} on {}: {described}\n\n{body}",
            path.display(),
            base_path.display()
        );
        Scenario::from_toml_str(&scenario_toml).map_err(|e| {
            AppError::input(format!("{}: {name} ({described}): {e}", path.display()))
        })?;
        out.push(SweepRun {
            name,
            parameters: params,
            scenario_toml,
        });
    }
    Ok((base_path, out))
}

fn describe(params: &[(String, toml::Value)]) -> String {
    params
        .iter()
        .map(|(k, v)| format!("{k} = {v}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The manifest line of a run.
fn manifest_line(r: &SweepRun) -> String {
    let params: serde_json::Map<String, serde_json::Value> = r
        .parameters
        .iter()
        .map(|(k, v)| {
            (
                k.clone(),
                serde_json::to_value(v).unwrap_or(serde_json::Value::Null),
            )
        })
        .collect();
    serde_json::json!({
        "run": r.name,
        "parameters": params,
        "depsim_version": env!("CARGO_PKG_VERSION"),
        "git_commit": env!("DEPSIM_GIT_COMMIT"),
    })
    .to_string()
}

/// Where a run stands.
#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    Completed,
    Interrupted,
    New,
}

fn state(dir: &Path) -> State {
    let done = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|j| j["status"] == "completed");
    if done {
        State::Completed
    } else if dir.join("checkpoint.bin").is_file() {
        State::Interrupted
    } else {
        State::New
    }
}

/// Writes the run folders and the manifest (a folder of the same sweep is kept as it is; one
/// of another sweep is refused).
fn prepare(sweep: &Path, out: &Path, runs: &[SweepRun]) -> Result<(), AppError> {
    let manifest: String = runs.iter().map(|r| manifest_line(r) + "\n").collect();
    let mpath = out.join("manifest.jsonl");
    if let Ok(old) = std::fs::read_to_string(&mpath) {
        let key = |s: &str| -> Vec<serde_json::Value> {
            s.lines()
                .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
                .map(|j| serde_json::json!([j["run"], j["parameters"]]))
                .collect()
        };
        if key(&old) != key(&manifest) {
            return Err(AppError::input(format!(
                "--out {}: holds another sweep (its manifest.jsonl lists other runs or \
                 parameters); choose another folder",
                out.display()
            )));
        }
    } else if out.exists() && std::fs::read_dir(out).map_or(true, |mut d| d.next().is_some()) {
        return Err(AppError::input(format!(
            "--out {}: exists and is not a sweep folder (no manifest.jsonl); choose another",
            out.display()
        )));
    }
    let io = |p: &Path, e: std::io::Error| AppError::failed(format!("{}: {e}", p.display()));
    std::fs::create_dir_all(out).map_err(|e| io(out, e))?;
    for r in runs {
        let dir = out.join(&r.name);
        std::fs::create_dir_all(&dir).map_err(|e| io(&dir, e))?;
        let s = dir.join("scenario.toml");
        if std::fs::read_to_string(&s).ok().as_deref() != Some(r.scenario_toml.as_str()) {
            write_whole(&s, r.scenario_toml.as_bytes()).map_err(|e| io(&s, e))?;
        }
    }
    let copy = out.join("sweep.toml");
    let text = std::fs::read(sweep).map_err(|e| io(sweep, e))?;
    write_whole(&copy, &text).map_err(|e| io(&copy, e))?;
    write_whole(&mpath, manifest.as_bytes()).map_err(|e| io(&mpath, e))
}

/// The `depsim run` command of a run in `dir`: a new one (`fresh`, or nothing to resume), or
/// `--resume` of an interrupted one; its output goes to `dir/run.log`.
fn run_command(dir: &Path, threads: usize, fresh: bool) -> Result<Command, AppError> {
    let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("depsim"));
    let mut c = Command::new(exe);
    c.env("RAYON_NUM_THREADS", threads.to_string());
    let log_path = dir.join("run.log");
    let log = std::fs::File::create(&log_path)
        .map_err(|e| AppError::failed(format!("{}: {e}", log_path.display())))?;
    let err = log
        .try_clone()
        .map_err(|e| AppError::failed(format!("{}: {e}", log_path.display())))?;
    c.stdout(log).stderr(err);
    if !fresh && state(dir) == State::Interrupted {
        c.arg("run").arg("--resume").arg(dir).arg("--quiet");
    } else {
        c.arg("run")
            .arg(dir.join("scenario.toml"))
            .arg("--out")
            .arg(dir)
            .arg("--overwrite")
            .arg("--quiet");
    }
    Ok(c)
}

/// `depsim sweep SWEEP --out DIR [--jobs N | --slurm | --task I]`.
pub fn run(
    sweep: &Path,
    out: &Path,
    jobs: usize,
    slurm: bool,
    task: Option<usize>,
) -> Result<(), AppError> {
    if !(1..=256).contains(&jobs) {
        return Err(AppError::input(format!("--jobs {jobs}: allowed 1..=256")));
    }
    let (_, runs) = expand(sweep)?;
    prepare(sweep, out, &runs)?;
    if let Some(i) = task {
        let r = runs.get(i).ok_or_else(|| {
            AppError::input(format!(
                "--task {i}: the sweep has runs 0..={}",
                runs.len() - 1
            ))
        })?;
        let dir = out.join(&r.name);
        if state(&dir) == State::Completed {
            eprintln!("{}: completed already", r.name);
            return Ok(());
        }
        let threads = rayon::current_num_threads();
        for fresh in [false, true] {
            let status = run_command(&dir, threads, fresh)?
                .status()
                .map_err(|e| AppError::failed(format!("{}: {e}", r.name)))?;
            if !status.success() {
                return Err(AppError::failed(format!(
                    "{}: depsim run exited with {status} (see {})",
                    r.name,
                    dir.join("run.log").display()
                )));
            }
            if state(&dir) == State::Completed {
                return Ok(());
            }
        }
        return Err(AppError::failed(format!(
            "{}: depsim run wrote no completed summary.json (see {})",
            r.name,
            dir.join("run.log").display()
        )));
    }
    if slurm {
        let abs = |p: &Path| std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
        let exe = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("depsim"));
        let script = format!(
            "#!/bin/bash\n\
             # The {n} runs of the sweep {sweep} as a job array: task i runs run-i (kept when\n\
             # completed, resumed when interrupted). Submit with: sbatch {script}\n\
             #SBATCH --job-name=depsim-sweep\n\
             #SBATCH --array=0-{last}\n\
             #SBATCH --cpus-per-task=2\n\
             #SBATCH --output={dir}/run-%a.log\n\
             export RAYON_NUM_THREADS=\"${{SLURM_CPUS_PER_TASK:-2}}\"\n\
             exec {exe} sweep {sweep} --out {dir} --task \"$SLURM_ARRAY_TASK_ID\"\n",
            n = runs.len(),
            last = runs.len() - 1,
            sweep = abs(sweep).display(),
            dir = abs(out).display(),
            exe = exe.display(),
            script = abs(out).join("sweep.slurm").display(),
        );
        let p = out.join("sweep.slurm");
        write_whole(&p, script.as_bytes())
            .map_err(|e| AppError::failed(format!("{}: {e}", p.display())))?;
        println!(
            "{} runs in {}; submit the job array with: sbatch {}",
            runs.len(),
            out.display(),
            p.display()
        );
        return Ok(());
    }
    let todo: Vec<&SweepRun> = runs
        .iter()
        .filter(|r| state(&out.join(&r.name)) != State::Completed)
        .collect();
    println!(
        "{} runs in {}: {} completed, {} to run, {} at a time",
        runs.len(),
        out.display(),
        runs.len() - todo.len(),
        todo.len(),
        jobs
    );
    let threads = (rayon::current_num_threads() / jobs).max(1);
    let t0 = Instant::now();
    let mut failed = Vec::new();
    // (name, fresh): a run whose resume left no completed summary (its checkpoint was at
    // the end) goes once more from the start.
    let mut queue: std::collections::VecDeque<(String, bool)> =
        todo.iter().map(|r| (r.name.clone(), false)).collect();
    let mut running: Vec<(String, bool, std::process::Child, Instant)> = Vec::new();
    let mut done = 0;
    loop {
        while running.len() < jobs {
            let Some((name, fresh)) = queue.pop_front() else {
                break;
            };
            let child = run_command(&out.join(&name), threads, fresh)?
                .spawn()
                .map_err(|e| AppError::failed(format!("{name}: {e}")))?;
            running.push((name, fresh, child, Instant::now()));
        }
        if running.is_empty() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
        let mut k = 0;
        while k < running.len() {
            match running[k].2.try_wait() {
                Ok(Some(status)) => {
                    let (name, fresh, _, t) = running.swap_remove(k);
                    if status.success() && !fresh && state(&out.join(&name)) != State::Completed {
                        queue.push_back((name, true));
                        continue;
                    }
                    done += 1;
                    if status.success() && state(&out.join(&name)) == State::Completed {
                        println!(
                            "{name}: completed in {:.1} s ({done} done, {:.0} s so far)",
                            t.elapsed().as_secs_f64(),
                            t0.elapsed().as_secs_f64()
                        );
                    } else {
                        eprintln!(
                            "{name}: depsim run exited with {status} (see {})",
                            out.join(&name).join("run.log").display()
                        );
                        failed.push(name);
                    }
                }
                Ok(None) => k += 1,
                Err(e) => return Err(AppError::failed(format!("{}: {e}", running[k].0))),
            }
        }
    }
    if failed.is_empty() {
        println!(
            "all {} runs completed; collect with: depsim sweep --collect {}",
            runs.len(),
            out.display()
        );
        Ok(())
    } else {
        Err(AppError::failed(format!(
            "{} of {} runs failed: {}",
            failed.len(),
            runs.len(),
            failed.join(", ")
        )))
    }
}

/// `depsim sweep --collect DIR`: DIR/sweep.csv, one row per run and particle.
pub fn collect(out: &Path) -> Result<(), AppError> {
    let mpath = out.join("manifest.jsonl");
    let text = std::fs::read_to_string(&mpath).map_err(|e| {
        AppError::input(format!(
            "--collect {}: no readable manifest.jsonl ({e}): not a sweep folder",
            out.display()
        ))
    })?;
    let lines: Vec<serde_json::Value> = text
        .lines()
        .map(|l| {
            serde_json::from_str(l)
                .map_err(|e| AppError::input(format!("{}: {e}", mpath.display())))
        })
        .collect::<Result<_, _>>()?;
    let keys: Vec<String> = lines
        .first()
        .and_then(|j| j["parameters"].as_object())
        .map(|o| o.keys().cloned().collect())
        .unwrap_or_default();
    let quote = |s: &str| {
        if s.contains([',', '"', '\n']) {
            format!("\"{}\"", s.replace('"', "\"\""))
        } else {
            s.to_string()
        }
    };
    let mut csv = String::from("run");
    for k in &keys {
        csv += &format!(",{}", quote(k));
    }
    csv += ",status,particle,fate,arrival_time_s,x,y,z\n";
    let mut missing = 0;
    for j in &lines {
        let name = j["run"].as_str().unwrap_or("?");
        let dir = out.join(name);
        let mut head = quote(name);
        for k in &keys {
            let v = &j["parameters"][k];
            let s = v.as_str().map_or_else(|| v.to_string(), str::to_string);
            head += &format!(",{}", quote(&s));
        }
        let summary: Option<serde_json::Value> = std::fs::read_to_string(dir.join("summary.json"))
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
        let Some(s) = summary else {
            missing += 1;
            csv += &format!("{head},not run,,,,,,\n");
            continue;
        };
        let status = s["status"].as_str().unwrap_or("?").to_string();
        let lx = s["scenario"]["domain"]["size"][0]
            .as_f64()
            .unwrap_or(f64::NAN);
        let tracks = std::fs::read_to_string(dir.join("trajectories.csv"))
            .ok()
            .and_then(|t| crate::pictures::parse_trajectories(&t).ok())
            .unwrap_or_default();
        let particles = s["particles"].as_array().cloned().unwrap_or_default();
        if particles.is_empty() {
            csv += &format!("{head},{},,,,,,\n", quote(&status));
        }
        for (i, p) in particles.iter().enumerate() {
            let fate = p["fate"].as_str().unwrap_or("");
            // The arrival: the first time within 1 % of Lx of the end point (as `depsim
            // compare`), for a particle that came to rest.
            let moving = p["fate_detail"]["kind"] == "still_moving";
            let arrival = tracks
                .get(i)
                .filter(|_| !moving)
                .and_then(|t| crate::pictures::arrival_time(t, 0.01 * lx))
                .map_or(String::new(), |t| format!("{t:.6e}"));
            let c = &p["center"];
            csv += &format!(
                "{head},{},{i},{},{arrival},{},{},{}\n",
                quote(&status),
                quote(fate),
                c[0],
                c[1],
                c[2]
            );
        }
    }
    let p = out.join("sweep.csv");
    write_whole(&p, csv.as_bytes())
        .map_err(|e| AppError::failed(format!("{}: {e}", p.display())))?;
    println!(
        "{}: {} runs{}",
        p.display(),
        lines.len(),
        if missing > 0 {
            format!(", {missing} not run yet")
        } else {
            String::new()
        }
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_paths_parse_and_set_into_tables_and_lists() {
        assert_eq!(
            parse_path("electrodes[0].voltage").unwrap(),
            vec![
                Step::Key("electrodes".into()),
                Step::Index(0),
                Step::Key("voltage".into())
            ]
        );
        for bad in ["", "a..b", "a[", "a[x]", "a[0]b", "a b"] {
            assert!(parse_path(bad).is_err(), "{bad}");
        }
        let mut v: toml::Value = toml::from_str(
            "[field]\nfrequency = 0.0\n[[particles]]\nradius = 1.0\n[[particles]]\nradius = 2.0\n",
        )
        .unwrap();
        let set = |v: &mut toml::Value, p: &str, x: toml::Value| {
            set_path(v, &parse_path(p).unwrap(), &x, p)
        };
        set(&mut v, "field.frequency", toml::Value::Float(1e6)).unwrap();
        set(&mut v, "particles[*].radius", toml::Value::Float(3.0)).unwrap();
        set(&mut v, "particles[1].density", toml::Value::Float(5.0)).unwrap();
        assert_eq!(v["field"]["frequency"].as_float(), Some(1e6));
        assert_eq!(v["particles"][0]["radius"].as_float(), Some(3.0));
        assert_eq!(v["particles"][1]["radius"].as_float(), Some(3.0));
        assert_eq!(v["particles"][1]["density"].as_float(), Some(5.0));
        let e = set(&mut v, "particles[2].radius", toml::Value::Float(1.0)).unwrap_err();
        assert!(
            e.contains("index 2 is past the scenario's list of 2"),
            "{e}"
        );
        assert!(set(&mut v, "electrodes[0].voltage", toml::Value::Float(1.0)).is_err());
    }
}
