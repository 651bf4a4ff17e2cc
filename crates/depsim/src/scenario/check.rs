//! From a scenario file to a validated [`Scenario`]: what every key may hold (one rule per key
//! path, with its unit), the refusals of serde translated into the project's one-line form
//! (key path, the value as written, what is allowed), and the one pass of range and cross
//! checks.
//!
//! ```text
//! particles[1].radius = -0.001: must be a finite number > 0 (m)
//! fluid.viscosty = 0.001: unknown key; did you mean "viscosity"? allowed in fluid: density, ...
//! ```

use super::file::{
    ElectrodeArrayFile, ElectrodeFile, InflowFile, InjectionFile, ParticleFile, ScenarioFile,
};
use super::{
    arr, default_stokes_rtol, fail, num, sig, Domain, Electrode, FieldConfig, Fluid, ForceModel,
    Inflow, Injection, MstChoice, OutputConfig, Particle, Res, Scenario, ScenarioError, Shell,
    SolverConfig, StokesChoice, TimeConfig, Wall, WallMotion, DEFAULT_DLM_RTOL, DEFAULT_GMRES_RTOL,
    DEFAULT_STOKES_RTOL, MAX_CELLS_AXIS, MAX_CELLS_TOTAL, MAX_SIZE, MAX_VOLTAGE, MIN_SIZE,
};
use toml::{Table, Value};

/// What a number must be, besides finite.
#[derive(Clone, Copy, Debug)]
pub(super) enum Bound {
    Finite,
    Positive,
    /// In [lo, hi], and why: the physical range depsim's model and solvers are made for.
    Between(f64, f64, &'static str),
}

impl Bound {
    fn ok(self, x: f64) -> bool {
        x.is_finite()
            && match self {
                Bound::Finite => true,
                Bound::Positive => x > 0.0,
                Bound::Between(lo, hi, _) => (lo..=hi).contains(&x),
            }
    }

    fn describe(self, unit: &str) -> String {
        let b = match self {
            Bound::Finite => "a finite number".to_string(),
            Bound::Positive => "a finite number > 0".to_string(),
            Bound::Between(lo, hi, why) => {
                let unit = if unit.is_empty() {
                    String::new()
                } else {
                    format!(" {unit}")
                };
                let short = |x: f64| {
                    if x == 0.0 {
                        "0".to_string()
                    } else {
                        format!("{x:e}")
                    }
                };
                return format!("in [{}, {}]{unit} ({why})", short(lo), short(hi));
            }
        };
        if unit.is_empty() {
            b
        } else {
            format!("{b} ({unit})")
        }
    }
}

/// What one key may hold.
#[derive(Clone, Copy, Debug)]
enum Rule {
    Table,
    Tables,
    Str,
    Bool,
    Wall,
    Number(Bound, &'static str),
    /// An integer in lo..=hi (hi = i64::MAX: no upper bound), with its unit.
    Integer(i64, i64, &'static str),
    /// Three numbers.
    Vec3(Bound, &'static str),
    /// An electrode extent [lo, hi] (m).
    Range,
    /// An array of numbers, each within its bound, with their unit.
    Numbers(Bound, &'static str),
    /// Three cell counts.
    Cells,
}

/// Every key of the schema (`[]`: any index) and its rule.
const RULES: &[(&str, Rule)] = &[
    ("title", Rule::Str),
    ("domain", Rule::Table),
    ("domain.size", Rule::Vec3(Bound::Positive, "m")),
    ("domain.cells", Rule::Cells),
    ("domain.grading", Rule::Number(Bound::Positive, "")),
    ("fluid", Rule::Table),
    ("fluid.density", Rule::Number(Bound::Between(1e-2, 1e5, "from a light gas to four times osmium"), "kg/m^3")),
    ("fluid.viscosity", Rule::Number(Bound::Between(1e-6, 1e6, "from liquid helium to bitumen"), "Pa s")),
    ("fluid.permittivity", Rule::Number(Bound::Between(1e-3, 1e6, "relative; water is 80, ferroelectric ceramics 1e4"), "")),
    ("fluid.conductivity", Rule::Number(Bound::Between(0.0, 1e8, "copper is 6e7 S/m"), "S/m")),
    ("field", Rule::Table),
    ("field.frequency", Rule::Number(Bound::Between(0.0, 1e12, "the static permittivities of the dielectric model hold far below the terahertz range"), "Hz")),
    ("field.edge_correction", Rule::Bool),
    ("electrodes", Rule::Tables),
    ("electrodes[].wall", Rule::Wall),
    ("electrodes[].x", Rule::Range),
    ("electrodes[].y", Rule::Range),
    ("electrodes[].z", Rule::Range),
    ("electrodes[].voltage", Rule::Number(Bound::Finite, "V")),
    ("electrodes[].phase", Rule::Number(Bound::Finite, "degrees")),
    ("electrode_arrays", Rule::Tables),
    ("electrode_arrays[].wall", Rule::Wall),
    ("electrode_arrays[].axis", Rule::Str),
    ("electrode_arrays[].first", Rule::Number(Bound::Finite, "m")),
    ("electrode_arrays[].width", Rule::Number(Bound::Positive, "m")),
    ("electrode_arrays[].gap", Rule::Number(Bound::Positive, "m")),
    ("electrode_arrays[].count", Rule::Integer(1, 10_000, "strips")),
    ("electrode_arrays[].x", Rule::Range),
    ("electrode_arrays[].y", Rule::Range),
    ("electrode_arrays[].z", Rule::Range),
    ("electrode_arrays[].voltages", Rule::Numbers(Bound::Finite, "V")),
    ("electrode_arrays[].phases", Rule::Numbers(Bound::Finite, "degrees")),
    ("particles", Rule::Tables),
    ("particles[].center", Rule::Vec3(Bound::Finite, "m")),
    ("particles[].radius", Rule::Number(Bound::Positive, "m")),
    ("particles[].density", Rule::Number(Bound::Between(1e-2, 1e5, "from a light gas to four times osmium"), "kg/m^3")),
    ("particles[].permittivity", Rule::Number(Bound::Between(1e-3, 1e6, "relative; water is 80, ferroelectric ceramics 1e4"), "")),
    ("particles[].conductivity", Rule::Number(Bound::Between(0.0, 1e8, "copper is 6e7 S/m"), "S/m")),
    ("particles[].external_force", Rule::Vec3(Bound::Finite, "N")),
    (
        "particles[].external_torque",
        Rule::Vec3(Bound::Finite, "N m"),
    ),
    ("particles[].population", Rule::Str),
    ("particles[].shells", Rule::Tables),
    (
        "particles[].shells[].thickness",
        Rule::Number(Bound::Positive, "m"),
    ),
    ("particles[].shells[].permittivity", Rule::Number(Bound::Between(1e-3, 1e6, "relative; water is 80, ferroelectric ceramics 1e4"), "")),
    ("particles[].shells[].conductivity", Rule::Number(Bound::Between(0.0, 1e8, "copper is 6e7 S/m"), "S/m")),
    ("walls", Rule::Tables),
    ("walls[].wall", Rule::Wall),
    ("walls[].velocity", Rule::Vec3(Bound::Finite, "m/s")),
    ("inflow", Rule::Table),
    ("inflow.wall", Rule::Wall),
    ("inflow.mean_velocity", Rule::Number(Bound::Positive, "m/s")),
    ("inflow.flow_rate", Rule::Number(Bound::Positive, "m^3/s")),
    ("injections", Rule::Tables),
    ("injections[].time", Rule::Number(Bound::Finite, "s")),
    ("injections[].period", Rule::Number(Bound::Positive, "s")),
    ("injections[].count", Rule::Integer(1, 100_000, "particles")),
    ("injections[].particle", Rule::Table),
    ("gravity", Rule::Table),
    ("gravity.acceleration", Rule::Vec3(Bound::Between(-1e7, 1e7, "each component; an ultracentrifuge reaches 1e6 g"), "m/s^2")),
    ("time", Rule::Table),
    ("time.dt", Rule::Number(Bound::Positive, "s")),
    ("time.end", Rule::Number(Bound::Positive, "s")),
    ("solver", Rule::Table),
    ("solver.force", Rule::Str),
    ("solver.mst", Rule::Str),
    ("solver.stokes", Rule::Str),
    ("solver.stokes_rtol", Rule::Number(Bound::Positive, "")),
    ("solver.potential_rtol", Rule::Number(Bound::Positive, "")),
    ("solver.dlm_rtol", Rule::Number(Bound::Positive, "")),
    ("output", Rule::Table),
    ("output.every", Rule::Integer(1, i64::MAX, "steps")),
    (
        "output.checkpoint_every",
        Rule::Integer(
            0,
            i64::MAX,
            "steps; 0 = only at the end and when interrupted",
        ),
    ),
];

const WALLS: &str = "one of \"x-\", \"x+\", \"y-\", \"y+\", \"z-\", \"z+\"";

/// `particles[3].shells[0].thickness` -> `particles[].shells[].thickness`.
fn pattern(path: &str) -> String {
    let mut out = String::with_capacity(path.len());
    let mut in_index = false;
    for c in path.chars() {
        match c {
            '[' => {
                in_index = true;
                out.push('[');
            }
            ']' => {
                in_index = false;
                out.push(']');
            }
            _ if in_index => {}
            c => out.push(c),
        }
    }
    out
}

fn rule_of(path: &str) -> Option<Rule> {
    let p = pattern(path);
    // An injection's template holds the keys of a particle.
    let p = match p.strip_prefix("injections[].particle.") {
        Some(rest) => format!("particles[].{rest}"),
        None => p,
    };
    RULES.iter().find(|(k, _)| *k == p).map(|&(_, r)| r)
}

/// The value at a key path in the file's table (`a.b[2].c`).
fn lookup<'t>(table: &'t Table, path: &str) -> Option<&'t Value> {
    let mut cur: Option<&Value> = None;
    let mut tab = Some(table);
    for seg in path.split('.') {
        let (name, indices) = match seg.find('[') {
            Some(i) => (&seg[..i], &seg[i..]),
            None => (seg, ""),
        };
        let mut v = tab?.get(name)?;
        for idx in indices.split('[').filter(|s| !s.is_empty()) {
            let i: usize = idx.trim_end_matches(']').parse().ok()?;
            v = v.as_array()?.get(i)?;
        }
        tab = v.as_table();
        cur = Some(v);
    }
    cur
}

/// The parent key path and the last key of `path`.
fn split_last(path: &str) -> (&str, &str) {
    match path.rfind('.') {
        Some(i) => (&path[..i], &path[i + 1..]),
        None => ("", path),
    }
}

/// The names in a serde message's "expected one of `a`, `b`" / "expected `a`" list.
fn expected_names(msg: &str) -> Vec<&str> {
    let Some(i) = msg.find("expected") else {
        return vec![];
    };
    msg[i..].split('`').skip(1).step_by(2).collect()
}

/// A serde refusal of the file's table at `path` in the project's form.
pub(super) fn translate(table: &Table, path: &str, message: &str) -> ScenarioError {
    let message = message.lines().next().unwrap_or("").trim();
    let p = path;
    let value = lookup(table, p);
    let shown = value.map(show).unwrap_or_default();
    if let Some(rest) = message.strip_prefix("unknown field `") {
        let key = rest.split('`').next().unwrap_or("");
        let allowed = expected_names(rest);
        let (parent, _) = split_last(p);
        let hint = match closest(key, &allowed) {
            Some(s) => format!("did you mean \"{s}\"? "),
            None => String::new(),
        };
        let place = if parent.is_empty() {
            "at the top level".to_string()
        } else {
            format!("in {parent}")
        };
        return fail(
            p,
            format!(
                "{p} = {shown}: unknown key; {hint}allowed {place}: {}",
                allowed.join(", ")
            ),
        );
    }
    let Some(v) = value else {
        return fail(p, format!("{p}: {message}"));
    };
    let found = kind(v);
    // An element of an array of three numbers or of cells, or of an extent.
    let element_rule = || {
        let i = p.rfind('[')?;
        match rule_of(&p[..i])? {
            Rule::Vec3(b, u) => Some(Rule::Number(b, u)),
            Rule::Range => Some(Rule::Number(Bound::Finite, "m")),
            Rule::Numbers(b, u) => Some(Rule::Number(b, u)),
            Rule::Cells => Some(Rule::Integer(1, MAX_CELLS_AXIS, "cells")),
            Rule::Tables => Some(Rule::Table),
            _ => None,
        }
    };
    let rule = if p.ends_with(']') {
        element_rule()
    } else {
        rule_of(p)
    };
    let array_of = |len: usize, what: &str| -> String {
        match v {
            Value::Array(a) => format!(
                "{p} = {shown}: must be an array of {len} {what}, found {} element{}",
                a.len(),
                if a.len() == 1 { "" } else { "s" }
            ),
            _ => format!("{p} = {shown}: must be an array of {len} {what}, found {found}"),
        }
    };
    let text = match rule {
        Some(Rule::Table) if p.ends_with(']') => {
            let parent = &p[..p.rfind('[').unwrap_or(p.len())];
            format!("{p} = {shown}: must be a table (write [[{parent}]] sections), found {found}")
        }
        Some(Rule::Table) => {
            format!("{p} = {shown}: must be a table ([{p}] section), found {found}")
        }
        Some(Rule::Tables) => format!(
            "{p} = {shown}: must be an array of tables (write [[{p}]] sections, one per entry), \
             found {found}"
        ),
        Some(Rule::Str) => format!("{p} = {shown}: must be a string, found {found}"),
        Some(Rule::Bool) => format!("{p} = {shown}: must be true or false, found {found}"),
        Some(Rule::Wall) => format!("{p} = {shown}: must be a string, {WALLS}; found {found}"),
        Some(Rule::Number(b, u)) => {
            format!("{p} = {shown}: must be {}, found {found}", b.describe(u))
        }
        Some(Rule::Integer(lo, hi, u)) => {
            let range = integer_range(lo, hi, u);
            match v {
                Value::Integer(_) => format!("{p} = {shown}: must be {range}"),
                Value::Float(_) => format!(
                    "{p} = {shown}: must be {range}, found a float (write it without a decimal \
                     point)"
                ),
                _ => format!("{p} = {shown}: must be {range}, found {found}"),
            }
        }
        Some(Rule::Vec3(b, u)) => array_of(3, &format!("numbers ({})", b.describe(u))),
        Some(Rule::Range) => array_of(2, "numbers [lo, hi] (m)"),
        Some(Rule::Numbers(b, u)) => {
            format!(
                "{p} = {shown}: must be an array of numbers ({}), found {found}",
                b.describe(u)
            )
        }
        Some(Rule::Cells) => array_of(3, "integers in 1..=512"),
        None => format!("{p} = {shown}: {message}"),
    };
    fail(p, text)
}

fn integer_range(lo: i64, hi: i64, unit: &str) -> String {
    if hi == i64::MAX {
        format!("an integer >= {lo} ({unit})")
    } else {
        format!("an integer in {lo}..={hi} ({unit})")
    }
}

/// The checks of one pass over the file, with its table for the values as written.
struct Checker<'t> {
    table: &'t Table,
}

impl Checker<'_> {
    /// The value at `p` as written in the file (or `x` formatted).
    fn shown(&self, p: &str, x: f64) -> String {
        lookup(self.table, p).map(show).unwrap_or_else(|| num(x))
    }

    fn number(&self, p: &str, x: f64) -> Res<f64> {
        let Some(Rule::Number(bound, unit)) = rule_of(p) else {
            unreachable!("{p} has a number rule")
        };
        self.bounded(p, x, bound, unit)
    }

    fn bounded(&self, p: &str, x: f64, bound: Bound, unit: &str) -> Res<f64> {
        if bound.ok(x) {
            return Ok(x);
        }
        let extra = if x.is_finite() {
            ""
        } else {
            "; nan and inf are not allowed"
        };
        Err(fail(
            p,
            format!(
                "{p} = {}: must be {}{extra}",
                self.shown(p, x),
                bound.describe(unit)
            ),
        ))
    }

    fn vec3(&self, p: &str, v: [f64; 3]) -> Res<[f64; 3]> {
        let Some(Rule::Vec3(bound, unit)) = rule_of(p) else {
            unreachable!("{p} has a vec3 rule")
        };
        for (i, &x) in v.iter().enumerate() {
            self.bounded(&format!("{p}[{i}]"), x, bound, unit)?;
        }
        Ok(v)
    }

    fn integer(&self, p: &str, x: i64) -> Res<i64> {
        let Some(Rule::Integer(lo, hi, unit)) = rule_of(p) else {
            unreachable!("{p} has an integer rule")
        };
        if (lo..=hi).contains(&x) {
            return Ok(x);
        }
        Err(fail(
            p,
            format!("{p} = {x}: must be {}", integer_range(lo, hi, unit)),
        ))
    }

    fn wall(&self, p: &str, s: &Option<String>) -> Res<Wall> {
        let s = s.as_deref().ok_or_else(|| super::missing(p, WALLS))?;
        Wall::parse(s).ok_or_else(|| {
            fail(
                p,
                format!("{p} = {}: must be {WALLS}", show(&Value::String(s.into()))),
            )
        })
    }

    /// One of a few named values (the first is the default).
    fn pick<T: Copy>(&self, p: &str, given: &Option<String>, options: &[(&str, T)]) -> Res<T> {
        let Some(g) = given else {
            return Ok(options[0].1);
        };
        match options.iter().find(|(n, _)| n == g) {
            Some(&(_, v)) => Ok(v),
            None => {
                let list: Vec<String> = options.iter().map(|(o, _)| format!("\"{o}\"")).collect();
                Err(fail(
                    p,
                    format!(
                        "{p} = {}: must be one of {} (default {})",
                        show(&Value::String(g.clone())),
                        list.join(", "),
                        list[0]
                    ),
                ))
            }
        }
    }

    fn scenario(&self, f: &ScenarioFile) -> Res<Scenario> {
        // The title reaches the terminal and the pictures: no escape sequences, no line breaks.
        let hostile = |c: &char| {
            c.is_control()
                || matches!(
                    *c,
                    '\u{2028}' | '\u{2029}' | '\u{200E}' | '\u{200F}' | '\u{061C}'
                )
                || ('\u{202A}'..='\u{202E}').contains(c)
                || ('\u{2066}'..='\u{2069}').contains(c)
        };
        if let Some(c) = f.title.chars().find(hostile) {
            return Err(fail(
                "title",
                format!(
                    "title = \"{}\": must not contain control, line-separator or text-direction \
                     characters (found U+{:04X}); a title is one line of plain text",
                    f.title
                        .chars()
                        .map(|c| if hostile(&c) {
                            c.escape_unicode().to_string()
                        } else {
                            c.to_string()
                        })
                        .collect::<String>(),
                    c as u32
                ),
            ));
        }
        let d = f
            .domain
            .as_ref()
            .ok_or_else(|| super::missing("domain", "a [domain] table with size and cells"))?;
        let size = self.vec3(
            "domain.size",
            d.size.ok_or_else(|| {
                super::missing(
                    "domain.size",
                    "3 numbers > 0 (m), e.g. [1.0e-3, 0.5e-3, 1.0e-3]",
                )
            })?,
        )?;
        for (k, &s) in size.iter().enumerate() {
            if s < MIN_SIZE {
                let p = format!("domain.size[{k}]");
                return Err(fail(
                    &p,
                    format!(
                        "{p} = {}: must be >= {} m (10 nm: a smaller box is not a continuum \
                         liquid; scenario lengths are in metres)",
                        num(s),
                        num(MIN_SIZE)
                    ),
                ));
            }
            if s > MAX_SIZE {
                let p = format!("domain.size[{k}]");
                return Err(fail(
                    &p,
                    format!(
                        "{p} = {}: must be <= {} m (depsim models microfluidic devices; \
                         scenario lengths are in metres)",
                        num(s),
                        num(MAX_SIZE)
                    ),
                ));
            }
        }
        let c = d.cells.ok_or_else(|| {
            super::missing("domain.cells", "3 integers in 1..=512, e.g. [32, 16, 32]")
        })?;
        let mut cells = [0usize; 3];
        for (i, &n) in c.iter().enumerate() {
            if !(1..=MAX_CELLS_AXIS).contains(&n) {
                let p = format!("domain.cells[{i}]");
                return Err(fail(
                    &p,
                    format!(
                        "{p} = {n}: must be {}",
                        integer_range(1, MAX_CELLS_AXIS, "cells")
                    ),
                ));
            }
            cells[i] = n as usize;
        }
        let total: usize = cells.iter().product();
        if total > MAX_CELLS_TOTAL {
            return Err(fail(
                "domain.cells",
                format!(
                    "domain.cells = [{}, {}, {}]: {total} cells in total; at most \
                     {MAX_CELLS_TOTAL} allowed (memory: the P2 mesh has about 8 nodes per cell \
                     and the flow, potential and DLM systems on it would not fit in a \
                     workstation's memory)",
                    cells[0], cells[1], cells[2]
                ),
            ));
        }
        let grading = self.number("domain.grading", d.grading)?;
        if !(1.0..=8.0).contains(&grading) {
            return Err(fail(
                "domain.grading",
                format!(
                    "domain.grading = {}: must be in [1, 8] (1 = uniform grid lines)",
                    num(grading)
                ),
            ));
        }
        let domain = Domain {
            size,
            cells,
            grading,
        };
        let fl = &f.fluid;
        let fluid = Fluid {
            density: self.number("fluid.density", fl.density)?,
            viscosity: self.number("fluid.viscosity", fl.viscosity)?,
            permittivity: self.number("fluid.permittivity", fl.permittivity)?,
            conductivity: self.number("fluid.conductivity", fl.conductivity)?,
        };
        let field = FieldConfig {
            frequency: self.number("field.frequency", f.field.frequency)?,
            edge_correction: f.field.edge_correction,
        };
        let mut electrodes = f
            .electrodes
            .iter()
            .enumerate()
            .map(|(i, e)| self.electrode(&format!("electrodes[{i}]"), e, &domain, &field))
            .collect::<Res<Vec<_>>>()?;
        for (i, a) in f.electrode_arrays.iter().enumerate() {
            let strips =
                self.electrode_array(&format!("electrode_arrays[{i}]"), a, &domain, &field)?;
            // An array's strips may not overlap an electrode given before them.
            for (k, s) in strips.iter().enumerate() {
                if let Some(j) = electrodes.iter().position(|e| overlap(e, s)) {
                    let p = format!("electrode_arrays[{i}]");
                    return Err(fail(
                        &p,
                        format!(
                            "{p}: strip {k} ({} = [{}, {}] m) overlaps electrode {j} of the \
                             expansion (electrodes first, then the arrays in order) on wall {}; \
                             move the array or shorten it",
                            ["x", "y", "z"][array_axis(s, &strips)],
                            num(s.extent[array_axis(s, &strips)][0]),
                            num(s.extent[array_axis(s, &strips)][1]),
                            s.wall
                        ),
                    ));
                }
            }
            electrodes.extend(strips);
        }
        let particles = f
            .particles
            .iter()
            .enumerate()
            .map(|(i, p)| self.particle(&format!("particles[{i}]"), p, &fluid))
            .collect::<Res<Vec<_>>>()?;
        let mut walls: Vec<WallMotion> = Vec::new();
        for (i, w) in f.walls.iter().enumerate() {
            let wp = format!("walls[{i}].wall");
            let wall = self.wall(&wp, &w.wall)?;
            if let Some(j) = walls.iter().position(|m| m.wall == wall) {
                return Err(fail(
                    &wp,
                    format!(
                        "{wp} = \"{wall}\": wall {wall} is already listed in walls[{j}]; list \
                         each wall once"
                    ),
                ));
            }
            let vp = format!("walls[{i}].velocity");
            let velocity = self.vec3(
                &vp,
                w.velocity
                    .ok_or_else(|| super::missing(&vp, "3 numbers (m/s)"))?,
            )?;
            let k = wall.axis();
            if velocity[k] != 0.0 {
                return Err(fail(
                    &vp,
                    format!(
                        "{vp} = {}: the component normal to wall {wall} ({}) must be 0: the box \
                         is closed and the mesh does not move, so a wall may only slide in its \
                         plane",
                        arr(&velocity),
                        ["x", "y", "z"][k]
                    ),
                ));
            }
            walls.push(WallMotion { wall, velocity });
        }
        let inflow = match &f.inflow {
            None => None,
            Some(i) => Some(self.inflow(i, &domain, &electrodes, &walls)?),
        };
        let injections = f
            .injections
            .iter()
            .enumerate()
            .map(|(i, j)| self.injection(i, j, &fluid, inflow.is_some()))
            .collect::<Res<Vec<_>>>()?;
        let gravity = self.vec3("gravity.acceleration", f.gravity.acceleration)?;
        let dt = self.number("time.dt", f.time.dt)?;
        if dt < crate::limits::MIN_DT {
            return Err(fail(
                "time.dt",
                format!(
                    "time.dt = {}: must be >= {} s (a picosecond: below it the liquid is not a \
                     continuum)",
                    num(dt),
                    num(crate::limits::MIN_DT)
                ),
            ));
        }
        let end = self.number("time.end", f.time.end)?;
        if end < dt {
            return Err(fail(
                "time.end",
                format!(
                    "time.end = {}: must be >= time.dt = {} s (at least one step)",
                    num(end),
                    num(dt)
                ),
            ));
        }
        let s = &f.solver;
        let stokes = self.pick(
            "solver.stokes",
            &s.stokes,
            &[
                ("gmres", StokesChoice::Gmres),
                ("minres", StokesChoice::Minres),
                ("uzawa", StokesChoice::Uzawa),
                ("minres-plain", StokesChoice::MinresPlain),
                ("minres-f64", StokesChoice::MinresF64),
            ],
        )?;
        let force = self.pick(
            "solver.force",
            &s.force,
            &[
                ("mst", ForceModel::Mst),
                ("pd", ForceModel::Pd),
                ("none", ForceModel::None),
            ],
        )?;
        let mst = self.pick(
            "solver.mst",
            &s.mst,
            &[
                ("patch", MstChoice::Patch),
                ("shell", MstChoice::Shell),
                ("surface", MstChoice::Surface),
            ],
        )?;
        let stokes_rtol = match s.stokes_rtol {
            Some(r) => self.number("solver.stokes_rtol", r)?,
            None => default_stokes_rtol(stokes),
        };
        if !(1e-14..=1e-2).contains(&stokes_rtol) {
            return Err(fail(
                "solver.stokes_rtol",
                format!(
                    "solver.stokes_rtol = {}: must be in [1e-14, 1e-2] (default \
                     {DEFAULT_GMRES_RTOL:e} with gmres, {DEFAULT_STOKES_RTOL:e} with the other \
                     solvers)",
                    num(stokes_rtol)
                ),
            ));
        }
        let potential_rtol = match s.potential_rtol {
            Some(r) => {
                let r = self.number("solver.potential_rtol", r)?;
                if !(1e-14..=1e-4).contains(&r) {
                    return Err(fail(
                        "solver.potential_rtol",
                        format!(
                            "solver.potential_rtol = {}: must be in [1e-14, 1e-4] (omitted: \
                             1e-8 for a solve from scratch, {:e} for the time \
                             loop's warm re-solves)",
                            num(r),
                            crate::electrostatics::TIME_LOOP_WARM_RTOL
                        ),
                    ));
                }
                Some(r)
            }
            None => None,
        };
        let dlm_rtol = match s.dlm_rtol {
            Some(r) => self.number("solver.dlm_rtol", r)?,
            None => DEFAULT_DLM_RTOL,
        };
        if !(1e-15..=1e-6).contains(&dlm_rtol) {
            return Err(fail(
                "solver.dlm_rtol",
                format!(
                    "solver.dlm_rtol = {}: must be in [1e-15, 1e-6] (default \
                     {DEFAULT_DLM_RTOL:e})",
                    num(dlm_rtol)
                ),
            ));
        }
        let output = OutputConfig {
            every: self.integer("output.every", f.output.every)? as usize,
            checkpoint_every: self.integer("output.checkpoint_every", f.output.checkpoint_every)?
                as usize,
        };
        Ok(Scenario {
            title: f.title.clone(),
            domain,
            fluid,
            field,
            electrodes,
            particles,
            walls,
            inflow,
            injections,
            gravity,
            time: TimeConfig { dt, end },
            solver: SolverConfig {
                force,
                mst,
                stokes,
                stokes_rtol,
                potential_rtol,
                dlm_rtol,
            },
            output,
        })
    }

    /// `[inflow]`: the inlet wall, exactly one of mean_velocity and flow_rate; neither the
    /// inlet nor the outlet may carry an electrode or slide.
    fn inflow(
        &self,
        i: &InflowFile,
        domain: &Domain,
        electrodes: &[Electrode],
        walls: &[WallMotion],
    ) -> Res<Inflow> {
        let wall = self.wall("inflow.wall", &i.wall)?;
        let area = {
            let [t0, t1] = wall.tangential_axes();
            domain.size[t0] * domain.size[t1]
        };
        let mean_velocity = match (i.mean_velocity, i.flow_rate) {
            (Some(u), None) => self.number("inflow.mean_velocity", u)?,
            (None, Some(q)) => self.number("inflow.flow_rate", q)? / area,
            (Some(u), Some(q)) => {
                return Err(fail(
                    "inflow.flow_rate",
                    format!(
                        "inflow.flow_rate = {}: give either inflow.mean_velocity (m/s) or \
                         inflow.flow_rate (m^3/s), not both (mean_velocity = {} is given)",
                        self.shown("inflow.flow_rate", q),
                        self.shown("inflow.mean_velocity", u)
                    ),
                ))
            }
            (None, None) => {
                return Err(super::missing(
                    "inflow.mean_velocity",
                    "a number > 0 (m/s), or inflow.flow_rate (m^3/s) instead",
                ))
            }
        };
        let outlet = wall.opposite();
        for (j, e) in electrodes.iter().enumerate() {
            if e.wall == wall || e.wall == outlet {
                let what = if e.wall == wall { "inlet" } else { "outlet" };
                return Err(fail(
                    "inflow.wall",
                    format!(
                        "inflow.wall = \"{wall}\": electrode {j} of the expansion (electrodes \
                         first, then the arrays) lies on wall {}, the {what} (outlet = the wall \
                         opposite the inlet, {outlet}); electrodes are allowed on the four side \
                         walls only: the inlet and the outlet are open to the liquid",
                        e.wall
                    ),
                ));
            }
        }
        if let Some(j) = walls
            .iter()
            .position(|m| m.wall == wall || m.wall == outlet)
        {
            let w = walls[j].wall;
            let what = if w == wall { "inlet" } else { "outlet" };
            return Err(fail(
                &format!("walls[{j}].wall"),
                format!(
                    "walls[{j}].wall = \"{w}\": wall {w} is the {what} of inflow.wall = \
                     \"{wall}\" (outlet {outlet}); only the four side walls may slide"
                ),
            ));
        }
        Ok(Inflow {
            wall,
            mean_velocity,
        })
    }

    /// `[[injections]]` entry `i`: its template (the checks of a particle; where it may lie is
    /// checked with the whole scenario), the first time, and a stream's period and count.
    fn injection(
        &self,
        i: usize,
        j: &InjectionFile,
        fluid: &Fluid,
        inflow: bool,
    ) -> Res<Injection> {
        let p = format!("injections[{i}]");
        if !inflow {
            return Err(fail(
                &p,
                format!(
                    "{p}: particles enter through an inlet: injections need an [inflow] section \
                     (inflow.wall and inflow.mean_velocity or inflow.flow_rate)"
                ),
            ));
        }
        let template = j.particle.as_ref().ok_or_else(|| {
            super::missing(
                &format!("{p}.particle"),
                "an [injections.particle] table with the keys of a [[particles]] entry",
            )
        })?;
        let particle = self.particle(&format!("{p}.particle"), template, fluid)?;
        let tp = format!("{p}.time");
        let time = self.number(
            &tp,
            j.time
                .ok_or_else(|| super::missing(&tp, "a number >= 0 (s)"))?,
        )?;
        if time < 0.0 {
            return Err(fail(
                &tp,
                format!(
                    "{tp} = {}: must be >= 0 (s from the start of the run)",
                    self.shown(&tp, time)
                ),
            ));
        }
        let count = match j.count {
            Some(c) => self.integer(&format!("{p}.count"), c)? as usize,
            None => 1,
        };
        let period = match (j.period, count) {
            (Some(t), _) => self.number(&format!("{p}.period"), t)?,
            (None, 1) => 0.0,
            (None, _) => {
                return Err(super::missing(
                    &format!("{p}.period"),
                    &format!("a number > 0 (s) between the {count} entries of {p}.count"),
                ))
            }
        };
        Ok(Injection {
            particle,
            time,
            period,
            count,
        })
    }

    fn particle(&self, pp: &str, p: &ParticleFile, fluid: &Fluid) -> Res<Particle> {
        let key = |k: &str| format!("{pp}.{k}");
        let radius = self.number(
            &key("radius"),
            p.radius
                .ok_or_else(|| super::missing(&key("radius"), "a number > 0 (m)"))?,
        )?;
        let center = self.vec3(
            &key("center"),
            p.center
                .ok_or_else(|| super::missing(&key("center"), "3 numbers (m)"))?,
        )?;
        let density = match p.density {
            Some(d) => self.number(&key("density"), d)?,
            None => fluid.density,
        };
        let permittivity = self.number(
            &key("permittivity"),
            p.permittivity
                .ok_or_else(|| super::missing(&key("permittivity"), "a number > 0 (relative)"))?,
        )?;
        let conductivity = self.number(&key("conductivity"), p.conductivity)?;
        let external_force = self.vec3(&key("external_force"), p.external_force)?;
        let external_torque = self.vec3(&key("external_torque"), p.external_torque)?;
        let mut shells = Vec::with_capacity(p.shells.len());
        let mut total = 0.0;
        for (j, s) in p.shells.iter().enumerate() {
            let sp = |k: &str| format!("{pp}.shells[{j}].{k}");
            let thickness = self.number(
                &sp("thickness"),
                s.thickness
                    .ok_or_else(|| super::missing(&sp("thickness"), "a number > 0 (m)"))?,
            )?;
            total += thickness;
            if total >= radius {
                let tp = sp("thickness");
                return Err(fail(
                    &tp,
                    format!(
                        "{tp} = {}: the shells of {pp} are then {} m thick in all, not less \
                         than its radius {} m; the thicknesses must sum to less than the radius \
                         (outermost shell first, the core is what remains)",
                        num(thickness),
                        sig(total),
                        num(radius)
                    ),
                ));
            }
            shells.push(Shell {
                thickness,
                permittivity: self.number(
                    &sp("permittivity"),
                    s.permittivity.ok_or_else(|| {
                        super::missing(&sp("permittivity"), "a number > 0 (relative)")
                    })?,
                )?,
                conductivity: self.number(&sp("conductivity"), s.conductivity)?,
            });
        }
        let population = p.population.clone();
        if population.chars().count() > 64 || population.chars().any(char::is_control) {
            return Err(fail(
                &key("population"),
                format!(
                    "{} = {}: must be a label of at most 64 characters without control \
                     characters or line breaks",
                    key("population"),
                    show(&Value::String(population.clone()))
                ),
            ));
        }
        Ok(Particle {
            center,
            radius,
            density,
            permittivity,
            conductivity,
            shells,
            external_force,
            external_torque,
            population,
        })
    }

    /// An electrode's (or a strip's) extent `[lo, hi]` at key `p` along the tangential axis
    /// `k`: finite, 0 <= lo < hi <= domain.size[k]; the whole wall when not given.
    fn extent_on_wall(
        &self,
        p: &str,
        given: Option<[f64; 2]>,
        k: usize,
        domain: &Domain,
    ) -> Res<[f64; 2]> {
        let Some([lo, hi]) = given else {
            return Ok([0.0, domain.size[k]]);
        };
        self.bounded(&format!("{p}[0]"), lo, Bound::Finite, "m")?;
        self.bounded(&format!("{p}[1]"), hi, Bound::Finite, "m")?;
        let size = domain.size[k];
        if !(0.0 <= lo && lo < hi && hi <= size) {
            return Err(fail(
                p,
                format!(
                    "{p} = {}: must be [lo, hi] with 0 <= lo < hi <= {} m \
                     (domain.size[{k}]): the electrode must lie on its wall",
                    arr(&[lo, hi]),
                    num(size)
                ),
            ));
        }
        Ok([lo, hi])
    }

    /// The strips of one `[[electrode_arrays]]` entry, checked: the axis tangential to the
    /// wall, the strips inside the wall, at least two cells across each strip (cells of the
    /// uniform grid, domain.size / domain.cells), at least one voltage, each voltage within
    /// |V| <= MAX_VOLTAGE, phases only with an AC field.
    fn electrode_array(
        &self,
        ap: &str,
        a: &ElectrodeArrayFile,
        domain: &Domain,
        field: &FieldConfig,
    ) -> Res<Vec<Electrode>> {
        let key = |k: &str| format!("{ap}.{k}");
        let wall = self.wall(&key("wall"), &a.wall)?;
        let names = ["x", "y", "z"];
        let [t0, t1] = wall.tangential_axes();
        let tangential = format!(
            "\"{}\" or \"{}\" (tangential to wall {wall})",
            names[t0], names[t1]
        );
        let axp = key("axis");
        let ax_name = a
            .axis
            .as_deref()
            .ok_or_else(|| super::missing(&axp, &tangential))?;
        let axis = match names.iter().position(|n| *n == ax_name) {
            Some(k) if k != wall.axis() => k,
            _ => {
                return Err(fail(
                    &axp,
                    format!("{axp} = \"{ax_name}\": must be {tangential}"),
                ))
            }
        };
        let need = |k: &str, v: Option<f64>, what: &str| -> Res<f64> {
            let p = key(k);
            let x = v.ok_or_else(|| super::missing(&p, what))?;
            self.number(&p, x)
        };
        let first = need("first", a.first, "the first strip's lower edge (m)")?;
        let width = need("width", a.width, "each strip's width (m, > 0)")?;
        let gap = need("gap", a.gap, "the gap between strips (m, > 0)")?;
        let cp = key("count");
        let count = self.integer(
            &cp,
            a.count
                .ok_or_else(|| super::missing(&cp, "the number of strips (1..=10000)"))?,
        )? as usize;
        let len = domain.size[axis];
        let last = first + count as f64 * width + (count - 1) as f64 * gap;
        if first < 0.0 || last > len * (1.0 + 1e-12) {
            return Err(fail(
                ap,
                format!(
                    "{ap}: {count} strips of {} m with gaps of {} m from {} = {} m end at {} = {} m, \
                     outside the wall (0 to {} m, domain.size[{axis}]); lower count, width or gap",
                    num(width),
                    num(gap),
                    names[axis],
                    num(first),
                    names[axis],
                    num(last),
                    num(len)
                ),
            ));
        }
        let h = len / domain.cells[axis] as f64;
        if width < 2.0 * h * (1.0 - 1e-9) {
            return Err(fail(
                &key("width"),
                format!(
                    "{} = {}: {:.2} cells of {} m (domain.size[{axis}] / domain.cells[{axis}]) \
                     across each strip; at least 2 resolve its field: widen the strips or use \
                     at least {} cells along {}",
                    key("width"),
                    num(width),
                    width / h,
                    num(h),
                    (2.0 * len / width).ceil(),
                    names[axis]
                ),
            ));
        }
        let vp = key("voltages");
        if a.voltages.is_empty() {
            return Err(super::missing(
                &vp,
                "an array of voltages (V), cycled over the strips",
            ));
        }
        for (k, &v) in a.voltages.iter().enumerate() {
            let p = format!("{vp}[{k}]");
            self.bounded(&p, v, Bound::Finite, "V")?;
            if v.abs() > MAX_VOLTAGE {
                return Err(fail(
                    &p,
                    format!(
                        "{p} = {}: must satisfy |V| <= {} V",
                        num(v),
                        num(MAX_VOLTAGE)
                    ),
                ));
            }
        }
        let pp = key("phases");
        for (k, &ph) in a.phases.iter().enumerate() {
            let p = format!("{pp}[{k}]");
            self.bounded(&p, ph, Bound::Finite, "degrees")?;
            phase_needs_ac(&p, ph, field)?;
        }
        // The other tangential axis: as for an electrode.
        let other = if axis == t0 { t1 } else { t0 };
        let given = [a.x, a.y, a.z];
        for k in [wall.axis(), axis] {
            if given[k].is_some() {
                let p = key(names[k]);
                return Err(fail(
                    &p,
                    format!(
                        "{p}: the strips' extent along {} comes from first, width, gap and \
                         count{}; only {} = [lo, hi] may be given",
                        names[k],
                        if k == wall.axis() {
                            " (it is the wall's normal)"
                        } else {
                            ""
                        },
                        names[other]
                    ),
                ));
            }
        }
        let across = self.extent_on_wall(&key(names[other]), given[other], other, domain)?;
        let n = wall.axis();
        let wall_coord = if wall.is_upper() { domain.size[n] } else { 0.0 };
        Ok((0..count)
            .map(|k| {
                let lo = first + k as f64 * (width + gap);
                let mut extent = [[0.0; 2]; 3];
                extent[n] = [wall_coord, wall_coord];
                extent[axis] = [lo, (lo + width).min(len)];
                extent[other] = across;
                Electrode {
                    wall,
                    extent,
                    voltage: a.voltages[k % a.voltages.len()],
                    phase_deg: if a.phases.is_empty() {
                        0.0
                    } else {
                        a.phases[k % a.phases.len()]
                    },
                }
            })
            .collect())
    }

    fn electrode(
        &self,
        ep: &str,
        e: &ElectrodeFile,
        domain: &Domain,
        field: &FieldConfig,
    ) -> Res<Electrode> {
        let key = |k: &str| format!("{ep}.{k}");
        let wall = self.wall(&key("wall"), &e.wall)?;
        let names = ["x", "y", "z"];
        let given = [e.x, e.y, e.z];
        let n = wall.axis();
        let wall_coord = if wall.is_upper() { domain.size[n] } else { 0.0 };
        if given[n].is_some() {
            let p = key(names[n]);
            let [t0, t1] = wall.tangential_axes();
            let shown = lookup(self.table, &p).map(show).unwrap_or_default();
            return Err(fail(
                &p,
                format!(
                    "{p} = {shown}: the electrode on wall {wall} lies in the plane {} = {} m and \
                     takes only the two tangential keys {} and {}",
                    names[n],
                    num(wall_coord),
                    names[t0],
                    names[t1]
                ),
            ));
        }
        let mut extent = [[0.0; 2]; 3];
        extent[n] = [wall_coord, wall_coord];
        for k in wall.tangential_axes() {
            extent[k] = self.extent_on_wall(&key(names[k]), given[k], k, domain)?;
        }
        let vp = key("voltage");
        let voltage = self.number(
            &vp,
            e.voltage.ok_or_else(|| {
                super::missing(&vp, "a number of volts, |V| <= 1e6 (RMS when AC)")
            })?,
        )?;
        if voltage.abs() > MAX_VOLTAGE {
            return Err(fail(
                &vp,
                format!(
                    "{vp} = {}: must satisfy |V| <= {} V",
                    num(voltage),
                    num(MAX_VOLTAGE)
                ),
            ));
        }
        let pp = key("phase");
        let phase_deg = self.number(&pp, e.phase)?;
        phase_needs_ac(&pp, phase_deg, field)?;
        Ok(Electrode {
            wall,
            extent,
            voltage,
            phase_deg,
        })
    }
}

/// A phase other than 0 at key `p` needs an AC field (field.frequency > 0).
fn phase_needs_ac(p: &str, phase: f64, field: &FieldConfig) -> Res<()> {
    if phase == 0.0 || field.frequency != 0.0 {
        return Ok(());
    }
    Err(fail(
        p,
        format!(
            "{p} = {}: a phase needs an AC field, but field.frequency = 0 (DC); set \
             field.frequency > 0 or remove the phase",
            num(phase)
        ),
    ))
}

/// Whether two electrodes on the same wall share a patch of positive area.
fn overlap(a: &Electrode, b: &Electrode) -> bool {
    a.wall == b.wall
        && a.wall
            .tangential_axes()
            .iter()
            .all(|&k| a.extent[k][0] < b.extent[k][1] && b.extent[k][0] < a.extent[k][1])
}

/// The tangential axis along which an array's strips differ (the first one for a single
/// strip).
fn array_axis(s: &Electrode, strips: &[Electrode]) -> usize {
    let [t0, t1] = s.wall.tangential_axes();
    if strips.iter().any(|o| o.extent[t1] != s.extent[t1]) {
        t1
    } else {
        t0
    }
}

/// The file's table read into the schema, then checked into a scenario.
pub(super) fn read(table: Table) -> Res<Scenario> {
    let file: ScenarioFile = serde_path_to_error::deserialize(Value::Table(table.clone()))
        .map_err(|e| translate(&table, &e.path().to_string(), e.inner().message()))?;
    Checker { table: &table }.scenario(&file)
}

/// A scenario file given as a structure (for example from Python), checked as a TOML file is.
pub(super) fn read_file(file: &ScenarioFile) -> Res<Scenario> {
    let text = toml::to_string(file).map_err(|e| fail("", format!("scenario: {e}")))?;
    let table: Table = toml::from_str(&text).map_err(|e| fail("", format!("scenario: {e}")))?;
    Checker { table: &table }.scenario(file)
}

/// A TOML value, shown in one line and kept short.
pub(super) fn show(v: &Value) -> String {
    let s = match v {
        Value::Float(f) if f.is_finite() && f.fract() == 0.0 && f.abs() < 1e6 => format!("{f:.1}"),
        Value::Float(f) => num(*f),
        Value::Integer(i) => i.to_string(),
        Value::Boolean(b) => b.to_string(),
        Value::String(_) => v.to_string(),
        Value::Datetime(d) => d.to_string(),
        Value::Array(a) => {
            let parts: Vec<String> = a.iter().map(show).collect();
            format!("[{}]", parts.join(", "))
        }
        Value::Table(t) => {
            let parts: Vec<String> = t
                .iter()
                .map(|(k, v)| format!("{k} = {}", show(v)))
                .collect();
            format!("{{ {} }}", parts.join(", "))
        }
    };
    let s = s.replace('\n', " ");
    if s.chars().count() > 80 {
        let cut: String = s.chars().take(77).collect();
        format!("{cut}...")
    } else {
        s
    }
}

fn kind(v: &Value) -> String {
    match v {
        Value::String(_) => "a string".into(),
        Value::Integer(_) => "an integer".into(),
        Value::Float(_) => "a float".into(),
        Value::Boolean(_) => "a boolean".into(),
        Value::Datetime(_) => "a date-time".into(),
        Value::Array(a) => format!("an array of {}", a.len()),
        Value::Table(_) => "a table".into(),
    }
}

/// The allowed key closest to `key` by edit distance, if it is close enough to be a typo.
fn closest<'k>(key: &str, allowed: &[&'k str]) -> Option<&'k str> {
    allowed
        .iter()
        .map(|a| (levenshtein(key, a), *a))
        .filter(|&(d, a)| d <= 3 && d < key.chars().count().max(a.chars().count()).div_ceil(2) + 1)
        .min_by_key(|&(d, _)| d)
        .map(|(_, a)| a)
}

fn levenshtein(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, &cb) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(ca != cb);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn levenshtein_distances_and_the_closest_key() {
        assert_eq!(levenshtein("raduis", "radius"), 2);
        assert_eq!(levenshtein("", "abc"), 3);
        assert_eq!(levenshtein("kitten", "sitting"), 3);
        assert_eq!(closest("velocty", &["wall", "velocity"]), Some("velocity"));
        assert_eq!(closest("qqqqqq", &["wall", "velocity"]), None);
    }

    #[test]
    fn key_paths_become_patterns_and_find_their_values() {
        assert_eq!(
            pattern("particles[3].shells[10].thickness"),
            "particles[].shells[].thickness"
        );
        let t: Table =
            toml::from_str("[[particles]]\nradius = 1\n[[particles]]\ncenter = [1, 2.5, 3]")
                .unwrap();
        assert_eq!(lookup(&t, "particles[0].radius"), Some(&Value::Integer(1)));
        assert_eq!(
            lookup(&t, "particles[1].center[1]"),
            Some(&Value::Float(2.5))
        );
        assert_eq!(lookup(&t, "particles[2].radius"), None);
    }

    /// Every key a file can hold has its rule: the keys of a file that gives every value of
    /// a scenario with electrodes, shelled particles and a moving wall.
    #[test]
    fn every_key_of_the_schema_has_a_rule() {
        let mut sc =
            Scenario::from_toml_str(include_str!("../../../../scenarios/side_wall.toml")).unwrap();
        sc.particles[0].population = "beads".to_string();
        sc.particles[0].shells = vec![Shell {
            thickness: 1e-6,
            permittivity: 8.0,
            conductivity: 1e-8,
        }];
        sc.walls = vec![WallMotion {
            wall: Wall::ZPlus,
            velocity: [1e-4, 0.0, 0.0],
        }];
        sc.inflow = Some(Inflow {
            wall: Wall::YMinus,
            mean_velocity: 1e-4,
        });
        sc.injections = vec![Injection {
            particle: sc.particles[0].clone(),
            time: 0.0,
            period: 1e-3,
            count: 2,
        }];
        let text = toml::to_string(&ScenarioFile::from_scenario(&sc)).unwrap();
        let table: Table = toml::from_str(&text).unwrap();
        fn walk(t: &Table, prefix: &str, out: &mut Vec<String>) {
            for (k, v) in t {
                let p = if prefix.is_empty() {
                    k.clone()
                } else {
                    format!("{prefix}.{k}")
                };
                out.push(p.clone());
                match v {
                    Value::Table(t) => walk(t, &p, out),
                    Value::Array(a) => {
                        for (i, e) in a.iter().enumerate() {
                            if let Value::Table(t) = e {
                                walk(t, &format!("{p}[{i}]"), out);
                            }
                        }
                    }
                    _ => {}
                }
            }
        }
        let mut keys = vec![];
        walk(&table, "", &mut keys);
        assert!(keys.len() > 40, "{keys:?}");
        for k in keys {
            assert!(rule_of(&k).is_some(), "{k} has no rule");
        }
    }
}
