//! `depsim cm`: the Clausius-Mossotti spectrum K(f) of one particle (a scenario's, or one given
//! on the command line) in a liquid: Re K (= beta, paper eq. 10) and Im K from `fmin` to `fmax`,
//! its limits and crossover frequencies; `cm.csv` and `cm.png` in the output folder.

use crate::app::{check_out_dir, load_scenario, write_whole, AppError, DEFAULT_FIELD_SCENARIO};
use depsim::dielectric::{cm_factor, Medium, ShelledSphere};
use depsim::output::plot::{plot_lines, Curve, LinePlot, VMarker};
use depsim::scenario::Shell;
use std::fmt::Write as _;
use std::path::PathBuf;

/// Options of `depsim cm`.
#[derive(Debug, Clone, Default)]
pub struct CmArgs {
    pub scenario: Option<PathBuf>,
    /// Index of the scenario's particle (default 0).
    pub particle: Option<usize>,
    /// A particle given on the command line: relative permittivity (of the core).
    pub permittivity: Option<f64>,
    /// S/m (of the core); default 0.
    pub conductivity: Option<f64>,
    /// m; needed with shells.
    pub radius: Option<f64>,
    /// "THICKNESS,PERMITTIVITY\[,CONDUCTIVITY\]" per shell, outermost first.
    pub shells: Vec<String>,
    pub medium_permittivity: Option<f64>,
    pub medium_conductivity: Option<f64>,
    pub fmin: f64,
    pub fmax: f64,
    pub points: usize,
    pub out: Option<PathBuf>,
    pub json: bool,
    pub overwrite: bool,
}

/// A frequency with an SI prefix and 3 significant digits: "29.3 kHz", "1.45 GHz".
pub fn hz(f: f64) -> String {
    if !f.is_finite() || f <= 0.0 {
        return format!("{f} Hz");
    }
    let prefixes = [
        (1e12, "THz"),
        (1e9, "GHz"),
        (1e6, "MHz"),
        (1e3, "kHz"),
        (1.0, "Hz"),
    ];
    let (scale, unit) = prefixes
        .iter()
        .copied()
        .find(|(s, _)| f >= *s * (1.0 - 5e-4))
        .unwrap_or((1.0, "Hz"));
    if !(1e-3..1e15).contains(&f) {
        return format!("{f:.3e} Hz");
    }
    let v = f / scale;
    let decimals = if v >= 99.95 {
        0
    } else if v >= 9.995 {
        1
    } else {
        2
    };
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    format!("{s} {unit}")
}

fn positive(name: &str, v: f64, unit: &str) -> Result<f64, AppError> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(AppError::input(format!(
            "{name} {v}: must be a finite number > 0 ({unit})"
        )))
    }
}

fn non_negative(name: &str, v: f64, unit: &str) -> Result<f64, AppError> {
    if v.is_finite() && v >= 0.0 {
        Ok(v)
    } else {
        Err(AppError::input(format!(
            "{name} {v}: must be a finite number >= 0 ({unit})"
        )))
    }
}

/// `--shell THICKNESS,PERMITTIVITY[,CONDUCTIVITY]`.
fn parse_shell(s: &str) -> Result<Shell, AppError> {
    let bad = || {
        AppError::input(format!(
            "--shell {s}: expected THICKNESS,PERMITTIVITY[,CONDUCTIVITY] (m, relative, S/m), \
             e.g. --shell 5e-9,8.7,1e-8 for a cell membrane"
        ))
    };
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    if !(2..=3).contains(&parts.len()) {
        return Err(bad());
    }
    let x: Vec<f64> = parts
        .iter()
        .map(|p| p.parse::<f64>().map_err(|_| bad()))
        .collect::<Result<_, _>>()?;
    let name = format!("--shell {s}:");
    Ok(Shell {
        thickness: positive(&format!("{name} thickness"), x[0], "m")?,
        permittivity: positive(&format!("{name} permittivity"), x[1], "relative")?,
        conductivity: non_negative(
            &format!("{name} conductivity"),
            x.get(2).copied().unwrap_or(0.0),
            "S/m",
        )?,
    })
}

/// What `depsim cm` computes: the spectrum and where its particle came from.
struct Spectrum {
    source: String,
    sphere: ShelledSphere,
    /// False when the command line gave no radius (it does not matter without shells).
    radius_known: bool,
    medium: Medium,
    spec: depsim::dielectric::Spectrum,
}

/// The particle and the liquid, from the scenario and the command line, all checked.
fn resolve(args: &CmArgs) -> Result<(String, String, ShelledSphere, bool, Medium), AppError> {
    let (sc, stem) = load_scenario(args.scenario.as_deref(), DEFAULT_FIELD_SCENARIO)?;
    let scenario_name = match &args.scenario {
        Some(p) => p.display().to_string(),
        None => "the embedded default scenario (DEP cage)".to_string(),
    };
    let cli_only = [
        (args.conductivity.is_some(), "--conductivity"),
        (args.radius.is_some(), "--radius"),
        (!args.shells.is_empty(), "--shell"),
    ];
    let (source, sphere, radius_known) = match args.permittivity {
        Some(e) => {
            if let Some(n) = args.particle {
                return Err(AppError::input(format!(
                    "--particle {n} and --permittivity: choose one, a particle of the scenario \
                     (--particle) or one given on the command line (--permittivity ...)"
                )));
            }
            let permittivity = positive("--permittivity", e, "relative")?;
            let conductivity =
                non_negative("--conductivity", args.conductivity.unwrap_or(0.0), "S/m")?;
            let shells: Vec<Shell> = args
                .shells
                .iter()
                .map(|s| parse_shell(s))
                .collect::<Result<_, _>>()?;
            let radius = match args.radius {
                Some(a) => positive("--radius", a, "m")?,
                None if shells.is_empty() => 1.0,
                None => {
                    return Err(AppError::input(
                        "--shell needs --radius (m): the shells' effect depends on their \
                         thickness relative to the radius",
                    ))
                }
            };
            let total: f64 = shells.iter().map(|s| s.thickness).sum();
            if total >= radius {
                return Err(AppError::input(format!(
                    "--shell: the shells are {total:e} m thick in all, not less than --radius \
                     {radius:e} m; the thicknesses must sum to less than the radius"
                )));
            }
            let sphere = ShelledSphere {
                radius,
                core: Medium::new(permittivity, conductivity),
                shells,
            };
            (
                "the particle given on the command line".to_string(),
                sphere,
                args.radius.is_some(),
            )
        }
        None => {
            if let Some((_, name)) = cli_only.iter().find(|(given, _)| *given) {
                return Err(AppError::input(format!(
                    "{name} describes a particle given on the command line and needs \
                     --permittivity; without it the particle comes from the scenario \
                     (--particle N)"
                )));
            }
            let n = args.particle.unwrap_or(0);
            if sc.particles.is_empty() {
                return Err(AppError::input(format!(
                    "{scenario_name} has no particles; give one with --permittivity E \
                     [--conductivity S] [--radius A --shell T,E,S ...]"
                )));
            }
            let p = sc.particles.get(n).ok_or_else(|| {
                AppError::input(format!(
                    "--particle {n}: {scenario_name} has {} particle{} (0..={})",
                    sc.particles.len(),
                    if sc.particles.len() == 1 { "" } else { "s" },
                    sc.particles.len() - 1
                ))
            })?;
            (
                format!("particles[{n}] of {scenario_name}"),
                ShelledSphere::of_particle(p),
                true,
            )
        }
    };
    sphere.check().map_err(AppError::input)?;
    let mut medium = Medium::of_fluid(&sc.fluid);
    if let Some(e) = args.medium_permittivity {
        medium.permittivity = positive("--medium-permittivity", e, "relative")?;
    }
    if let Some(s) = args.medium_conductivity {
        medium.conductivity = non_negative("--medium-conductivity", s, "S/m")?;
    }
    let stem = if args.scenario.is_none() && args.permittivity.is_some() {
        "particle".to_string()
    } else {
        stem
    };
    Ok((stem, source, sphere, radius_known, medium))
}

fn compute(args: &CmArgs) -> Result<(String, Spectrum), AppError> {
    let (fmin, fmax, points) = (args.fmin, args.fmax, args.points);
    depsim::dielectric::Spectrum::check_range(fmin, fmax, points, "--").map_err(AppError::input)?;
    let (stem, source, sphere, radius_known, medium) = resolve(args)?;
    let spec = depsim::dielectric::Spectrum::compute(&sphere, medium, fmin, fmax, points, "--")
        .map_err(AppError::input)?;
    Ok((
        stem,
        Spectrum {
            source,
            sphere,
            radius_known,
            medium,
            spec,
        },
    ))
}

fn describe(s: &Spectrum) -> Vec<String> {
    let p = &s.sphere;
    let mut lines = vec![format!(
        "particle: {}: eps_p = {}, sigma_p = {} S/m{}",
        s.source,
        p.core.permittivity,
        p.core.conductivity,
        if s.radius_known {
            format!(", radius {:e} m", p.radius)
        } else {
            String::new()
        }
    )];
    if !p.shells.is_empty() {
        lines[0].push_str(" (core)");
        for (i, sh) in p.shells.iter().enumerate() {
            lines.push(format!(
                "  shell {i}{}: thickness {:e} m, eps = {}, sigma = {:e} S/m",
                if i == 0 { " (outermost)" } else { "" },
                sh.thickness,
                sh.permittivity,
                sh.conductivity
            ));
        }
    }
    lines.push(format!(
        "medium: eps_c = {}, sigma_c = {} S/m",
        s.medium.permittivity, s.medium.conductivity
    ));
    lines.push(format!(
        "limits: K(f -> 0) = {:.6}, K(f -> inf) = {:.6}",
        s.spec.dc, s.spec.high
    ));
    let fs = (s.spec.freqs[0], s.spec.freqs[s.spec.freqs.len() - 1]);
    if s.spec.crossovers.is_empty() {
        lines.push(format!(
            "no crossover (Re K = 0) between {} and {}",
            hz(fs.0),
            hz(fs.1)
        ));
    } else {
        let list: Vec<String> = s
            .spec
            .crossovers
            .iter()
            .map(|f| format!("{} ({f:.6e} Hz)", hz(*f)))
            .collect();
        lines.push(format!("crossovers (Re K = 0): {}", list.join(", ")));
    }
    if let Some(fc) = s.spec.closed_form {
        lines.push(format!(
            "closed form of the homogeneous sphere: f_c = {fc:.6e} Hz"
        ));
    }
    lines
}

fn csv(s: &Spectrum) -> String {
    let mut out = String::from("f,re_k,im_k\n");
    for (f, k) in s.spec.freqs.iter().zip(&s.spec.k) {
        let _ = writeln!(out, "{f:.9e},{:.9e},{:.9e}", k.re, k.im);
    }
    out
}

fn json(s: &Spectrum) -> serde_json::Value {
    let p = &s.sphere;
    serde_json::json!({
        "particle": {
            "source": s.source,
            "radius": if s.radius_known { Some(p.radius) } else { None },
            "permittivity": p.core.permittivity,
            "conductivity": p.core.conductivity,
            "shells": p.shells,
        },
        "medium": s.medium,
        "limits": {"dc": s.spec.dc, "high_frequency": s.spec.high},
        "crossovers_hz": s.spec.crossovers,
        "closed_form_crossover_hz": s.spec.closed_form,
        "f": s.spec.freqs,
        "re_k": s.spec.k.iter().map(|k| k.re).collect::<Vec<_>>(),
        "im_k": s.spec.k.iter().map(|k| k.im).collect::<Vec<_>>(),
    })
}

fn picture(path: &std::path::Path, s: &Spectrum) -> std::io::Result<()> {
    let (lo, hi) = s
        .spec
        .k
        .iter()
        .flat_map(|k| [k.re, k.im])
        .filter(|v| v.is_finite())
        .fold((-0.5f64, 1.0f64), |(a, b), v| (a.min(v), b.max(v)));
    // -0.5..1 holds every homogeneous sphere's Re K; Im K can reach -0.75 or 0.75
    let y_range = [
        (lo * 4.0 + 1e-9).floor() / 4.0,
        (hi * 4.0 - 1e-9).ceil() / 4.0,
    ];
    let subscripts = ['\u{2081}', '\u{2082}', '\u{2083}', '\u{2084}', '\u{2085}'];
    let markers = s
        .spec
        .crossovers
        .iter()
        .enumerate()
        .map(|(i, &f)| VMarker {
            x: f,
            label: match subscripts.get(i) {
                Some(c) if s.spec.crossovers.len() > 1 => format!("f{c} = {}", hz(f)),
                _ => format!("f = {}", hz(f)),
            },
        })
        .collect();
    let p = &s.sphere;
    let mut sub = if p.shells.is_empty() {
        format!(
            "particle \u{3b5} = {}, \u{3c3} = {} S/m",
            p.core.permittivity, p.core.conductivity
        )
    } else {
        let shells: Vec<String> = p
            .shells
            .iter()
            .map(|sh| {
                format!(
                    "{:e} m, \u{3b5} = {}, \u{3c3} = {:e} S/m",
                    sh.thickness, sh.permittivity, sh.conductivity
                )
            })
            .collect();
        format!(
            "radius {:e} m, core \u{3b5} = {}, \u{3c3} = {} S/m; shell{} (outermost first) {}",
            p.radius,
            p.core.permittivity,
            p.core.conductivity,
            if p.shells.len() == 1 { "" } else { "s" },
            shells.join("; ")
        )
    };
    let _ = write!(
        sub,
        "  |  liquid \u{3b5} = {}, \u{3c3} = {} S/m",
        s.medium.permittivity, s.medium.conductivity
    );
    plot_lines(
        path,
        &LinePlot {
            title: "Clausius-Mossotti factor K(f)".into(),
            subtitle: sub,
            x_label: "frequency f  [Hz]".into(),
            y_label: "K".into(),
            x_range: [s.spec.freqs[0], s.spec.freqs[s.spec.freqs.len() - 1]],
            y_range,
            log_x: true,
            curves: vec![
                Curve {
                    label: "Re K  (\u{3b2}: > 0 pDEP, < 0 nDEP)".into(),
                    xs: s.spec.freqs.clone(),
                    ys: s.spec.k.iter().map(|k| k.re).collect(),
                    colour: (0x1f, 0x4e, 0xd6),
                    width: 2.6,
                    dashed: false,
                },
                Curve {
                    label: "Im K".into(),
                    xs: s.spec.freqs.clone(),
                    ys: s.spec.k.iter().map(|k| k.im).collect(),
                    colour: (0xd6, 0x5a, 0x1f),
                    width: 2.2,
                    dashed: true,
                },
            ],
            markers,
        },
    )
}

/// `depsim cm`: the Clausius-Mossotti spectrum of one particle; `cm.csv` and `cm.png` in the
/// output folder, the JSON on standard output with `--json`.
pub fn run(args: &CmArgs) -> Result<(), AppError> {
    let (stem, s) = compute(args)?;
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("{stem}-cm")));
    check_out_dir(&out, args.overwrite)?;
    let say = |m: &str| {
        if args.json {
            eprintln!("{m}");
        } else {
            println!("{m}");
        }
    };
    for l in describe(&s) {
        say(&l);
    }
    if !args.json {
        // one row per decade of the range, and its ends
        println!("{:>12}  {:>10}  {:>10}", "f [Hz]", "Re K", "Im K");
        let (lo, hi) = (s.spec.freqs[0], s.spec.freqs[s.spec.freqs.len() - 1]);
        let mut rows = vec![lo];
        let mut k = lo.log10().floor() as i32 + 1;
        while 10f64.powi(k) < hi * (1.0 - 1e-12) {
            if 10f64.powi(k) > lo * (1.0 + 1e-12) {
                rows.push(10f64.powi(k));
            }
            k += 1;
        }
        rows.push(hi);
        for f in rows {
            let kf = cm_factor(&s.sphere, s.medium, f);
            println!("{f:>12.4e}  {:>10.6}  {:>10.6}", kf.re, kf.im);
        }
    }
    std::fs::create_dir_all(&out)
        .map_err(|e| AppError::failed(format!("--out {}: {e}", out.display())))?;
    let io = |e: std::io::Error| AppError::failed(format!("writing to {}: {e}", out.display()));
    write_whole(&out.join("cm.csv"), csv(&s).as_bytes()).map_err(io)?;
    picture(&out.join("cm.png"), &s).map_err(io)?;
    let j = json(&s);
    write_whole(
        &out.join("cm.json"),
        serde_json::to_string_pretty(&j).unwrap().as_bytes(),
    )
    .map_err(io)?;
    say(&format!(
        "wrote {} (cm.csv, cm.png, cm.json)",
        out.display()
    ));
    if args.json {
        println!("{}", serde_json::to_string_pretty(&j).unwrap());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frequencies_get_si_prefixes() {
        assert_eq!(hz(29_263.0), "29.3 kHz");
        assert_eq!(hz(1.455e8), "146 MHz");
        assert_eq!(hz(1e3), "1 kHz");
        assert_eq!(hz(999.99), "1 kHz");
        assert_eq!(hz(2.5e9), "2.5 GHz");
        assert_eq!(hz(50.0), "50 Hz");
    }

    #[test]
    fn shells_parse_from_the_command_line() {
        let s = parse_shell("5e-9, 8.7, 1e-8").unwrap();
        assert_eq!(
            (s.thickness, s.permittivity, s.conductivity),
            (5e-9, 8.7, 1e-8)
        );
        assert_eq!(parse_shell("1e-6,3").unwrap().conductivity, 0.0);
        for bad in ["1e-6", "a,b", "0,3,0", "1e-6,3,-1", "1,2,3,4"] {
            let e = parse_shell(bad).unwrap_err();
            assert_eq!(e.code, 2, "{bad}");
        }
    }

    fn args() -> CmArgs {
        CmArgs {
            fmin: 1e2,
            fmax: 1e10,
            points: 50,
            ..CmArgs::default()
        }
    }

    #[test]
    fn bad_input_is_refused_with_code_2() {
        let cases: Vec<(CmArgs, &str)> = vec![
            (
                CmArgs {
                    fmin: 0.0,
                    ..args()
                },
                "--fmin",
            ),
            (
                CmArgs {
                    fmax: 1.0,
                    ..args()
                },
                "fmin < fmax",
            ),
            (
                CmArgs {
                    points: 1,
                    ..args()
                },
                "--points",
            ),
            (
                CmArgs {
                    particle: Some(3),
                    ..args()
                },
                "has 1 particle",
            ),
            (
                CmArgs {
                    conductivity: Some(0.1),
                    ..args()
                },
                "needs --permittivity",
            ),
            (
                CmArgs {
                    permittivity: Some(2.0),
                    particle: Some(0),
                    ..args()
                },
                "choose one",
            ),
            (
                CmArgs {
                    permittivity: Some(2.0),
                    shells: vec!["1e-9,8".into()],
                    ..args()
                },
                "needs --radius",
            ),
            (
                CmArgs {
                    permittivity: Some(2.0),
                    radius: Some(1e-6),
                    shells: vec!["6e-7,8".into(), "6e-7,8".into()],
                    ..args()
                },
                "less than --radius",
            ),
            (
                CmArgs {
                    permittivity: Some(-2.0),
                    ..args()
                },
                "--permittivity -2",
            ),
            (
                CmArgs {
                    permittivity: Some(2.0),
                    medium_conductivity: Some(f64::NAN),
                    ..args()
                },
                "--medium-conductivity",
            ),
        ];
        for (a, frag) in cases {
            match compute(&a) {
                Ok(_) => panic!("accepted: {a:?}"),
                Err(e) => {
                    assert_eq!(e.code, 2, "{}", e.message);
                    assert!(e.message.contains(frag), "{:?} lacks {frag:?}", e.message);
                }
            }
        }
    }

    #[test]
    fn command_line_cell_has_its_two_crossovers() {
        let a = CmArgs {
            permittivity: Some(60.0),
            conductivity: Some(0.5),
            radius: Some(5e-6),
            shells: vec!["5e-9,8.7,1e-8".into()],
            medium_permittivity: Some(78.0),
            medium_conductivity: Some(0.01),
            ..args()
        };
        let (stem, s) = compute(&a).unwrap();
        assert_eq!(stem, "particle");
        assert_eq!(s.spec.crossovers.len(), 2);
        assert!((s.spec.dc + 0.5).abs() < 1e-3);
        assert_eq!(s.spec.freqs.len(), 50);
        assert!(s.spec.closed_form.is_none());
        let c = csv(&s);
        assert!(c.starts_with("f,re_k,im_k\n1.000000000e2,"));
        assert_eq!(c.lines().count(), 51);
    }
}
