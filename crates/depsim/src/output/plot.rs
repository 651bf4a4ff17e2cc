//! PNG pictures of a slice of the device, e.g. the mid-plane y = Ly/2:
//!
//! * [`plot_isolines`]: a filled colour map (viridis) with black isolines,
//!   e.g. of log10|E| (the style of the paper's Figures 2a, 5a, 8);
//! * [`plot_arrows`]: a filled colour map with arrows, e.g. log10|grad|E|^2|
//!   with the direction of grad|E|^2 (Figures 2b, 5b).
//!
//! All coordinates are in metres; the axes are labelled in millimetres, with
//! the same number of millimetres per pixel in x and z. Electrodes are drawn
//! as thick bars on the box outline (red: positive voltage, blue: negative,
//! grey: zero) labelled with their voltage, particles as white circles with a
//! black edge at their true radius. The colour bar on the right carries the
//! caller's label. Areas without data (NaN) are light grey.
//!
//! Pictures are [`figure_size`] pixels (900 wide, about 800 high for a square
//! box) and are written whole (temporary file, then rename).

use std::io;
use std::path::Path;
use std::sync::Once;

use plotters::coord::combinators::WithKeyPoints;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, ValueFormatter};
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::{register_font, FontStyle, FontTransform};
use plotters_backend::{BackendColor, BackendCoord, BackendTextStyle, DrawingErrorKind};

use super::{invalid_input, write_atomically};

/// Values sampled on a rectilinear grid in the (x, z) plane, in metres.
///
/// `values[iz * xs.len() + ix]` is the value at `(xs[ix], zs[iz])`; `xs` and
/// `zs` must be strictly increasing. NaN means "no data" (drawn grey, no
/// isolines). The picture interpolates bilinearly between samples and
/// extends the edge samples by up to half a grid spacing (so cell-centred
/// samples fill the box).
#[derive(Clone, Debug, Default)]
pub struct Grid2 {
    /// Sample x coordinates (m), strictly increasing.
    pub xs: Vec<f64>,
    /// Sample z coordinates (m), strictly increasing.
    pub zs: Vec<f64>,
    /// Values, `values[iz * xs.len() + ix]` at `(xs[ix], zs[iz])`; NaN for no data.
    pub values: Vec<f64>,
}

/// An electrode: a segment `from`-`to` on the box outline, in (x, z) metres.
#[derive(Clone, Debug)]
pub struct ElectrodeMark {
    /// One end of the segment, (x, z) in metres.
    pub from: [f64; 2],
    /// The other end of the segment, (x, z) in metres.
    pub to: [f64; 2],
    /// Volts; drawn red if positive, blue if negative, grey if zero, and
    /// labelled e.g. "+518 V".
    pub voltage: f64,
}

/// A particle cut by the plane: centre (x, z) and radius in metres.
#[derive(Clone, Debug)]
pub struct ParticleMark {
    /// Centre (x, z) in metres.
    pub center: [f64; 2],
    /// Radius in metres.
    pub radius: f64,
    /// Optional direction (e.g. the force on the particle), drawn as an
    /// orange arrow from the centre, 1.5 radius long (only the direction is
    /// kept).
    pub arrow: Option<[f64; 2]>,
    /// Drawn as a disc of this colour (RGB) with a thin black edge instead of
    /// the white ring (trajectory pictures).
    pub fill: Option<(u8, u8, u8)>,
}

/// What is drawn over the colour map: the box [0, lx] x [0, lz] (metres),
/// its electrodes and the particles.
#[derive(Clone, Debug)]
pub struct Overlay {
    /// Box length along x (m).
    pub lx: f64,
    /// Box length along z (m).
    pub lz: f64,
    /// The electrodes on the box outline.
    pub electrodes: Vec<ElectrodeMark>,
    /// The particles cut by the plane.
    pub particles: Vec<ParticleMark>,
}

// ----------------------------------------------------------------------------
// Layout (pixels)

const FIG_WIDTH_TARGET: u32 = 900;
const MARGIN_LEFT: u32 = 12;
const Y_LABEL_AREA: u32 = 78;
const RIGHT_AREA: u32 = 176; // gap + colour bar + ticks + labels + bar label
const TOP_AREA: u32 = 64;
const X_LABEL_AREA: u32 = 64;
const PLOT_W_MAX: u32 = FIG_WIDTH_TARGET - MARGIN_LEFT - Y_LABEL_AREA - RIGHT_AREA;
const PLOT_H_MAX: u32 = 760;
const PLOT_H_MIN: u32 = 240; // the colour bar is at least this tall
const BAR_GAP: i32 = 30;
const BAR_WIDTH: i32 = 28;

const FONT: &str = "sans-serif";
const TITLE_PX: f64 = 24.0;
const DESC_PX: f64 = 20.0;
const TICK_PX: f64 = 16.0;
const LABEL_PX: f64 = 16.0;
const ISOLINE_WIDTH: f64 = 1.2;

static FONT_BYTES: &[u8] = include_bytes!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../assets/DejaVuSans.ttf"
));

fn register_bundled_font() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The bundled file is a valid TrueType font; failing here would be a
        // build problem, and plotters would then draw no text at all.
        register_font(FONT, FontStyle::Normal, FONT_BYTES)
            .unwrap_or_else(|_| panic!("bundled DejaVuSans.ttf is not a valid font"));
    });
}

/// Plot area size in pixels for a box of lx x lz metres.
fn plot_size(lx: f64, lz: f64) -> (u32, u32) {
    let s = (PLOT_W_MAX as f64 / lx).min(PLOT_H_MAX as f64 / lz);
    let w = ((lx * s).round() as u32).clamp(1, PLOT_W_MAX);
    let h = ((lz * s).round() as u32).clamp(1, PLOT_H_MAX);
    (w, h)
}

/// The size (width, height) in pixels of the pictures drawn for a box of
/// `lx` x `lz` metres: 900 x 762 for a square box; the width shrinks for a
/// tall box, the height for a flat one (never below 328).
pub fn figure_size(lx: f64, lz: f64) -> (u32, u32) {
    let (w, h) = plot_size(lx, lz);
    (
        MARGIN_LEFT + Y_LABEL_AREA + w + RIGHT_AREA,
        TOP_AREA + (h + X_LABEL_AREA).max(PLOT_H_MIN + 24),
    )
}

// ----------------------------------------------------------------------------
// Colours

/// Viridis, sampled at 0, 0.1, ..., 1 (interpolated linearly in between).
const VIRIDIS: [(u8, u8, u8); 11] = [
    (0x44, 0x01, 0x54),
    (0x48, 0x24, 0x75),
    (0x41, 0x44, 0x87),
    (0x35, 0x5f, 0x8d),
    (0x2a, 0x78, 0x8e),
    (0x21, 0x91, 0x8c),
    (0x22, 0xa8, 0x84),
    (0x44, 0xbf, 0x70),
    (0x7a, 0xd1, 0x51),
    (0xbd, 0xdf, 0x26),
    (0xfd, 0xe7, 0x25),
];
const NO_DATA: RGBColor = RGBColor(0xd4, 0xd4, 0xd4);
const POSITIVE: RGBColor = RGBColor(0xd6, 0x1f, 0x1f);
const NEGATIVE: RGBColor = RGBColor(0x1f, 0x4e, 0xd6);
const GROUNDED: RGBColor = RGBColor(0x80, 0x80, 0x80);
const PARTICLE_ARROW: RGBColor = RGBColor(0xff, 0x8c, 0x00);

fn viridis(t: f64) -> RGBColor {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    let mix = |p: u8, q: u8| (p as f64 + f * (q as f64 - p as f64)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

// ----------------------------------------------------------------------------
// Field sampling

impl Grid2 {
    fn check(&self, what: &str) -> io::Result<()> {
        let (nx, nz) = (self.xs.len(), self.zs.len());
        if nx < 2 || nz < 2 {
            return Err(invalid_input(format!(
                "{what}: grid needs at least 2 x 2 samples, got {nx} x {nz}"
            )));
        }
        if self.values.len() != nx * nz {
            return Err(invalid_input(format!(
                "{what}: grid has {} values, expected {nx} x {nz}",
                self.values.len()
            )));
        }
        let increasing = |v: &[f64]| v.windows(2).all(|w| w[0] < w[1]);
        if !increasing(&self.xs) || !increasing(&self.zs) {
            return Err(invalid_input(format!(
                "{what}: grid coordinates must be finite and strictly increasing"
            )));
        }
        Ok(())
    }

    fn at(&self, ix: usize, iz: usize) -> f64 {
        self.values[iz * self.xs.len() + ix]
    }

    /// Finite (min, max) of the values, widened if they are all equal.
    fn range(&self) -> Option<(f64, f64)> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &v in self.values.iter().filter(|v| v.is_finite()) {
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if lo > hi {
            return None;
        }
        if hi - lo <= 1e-12 * hi.abs().max(lo.abs()) {
            let d = if hi == 0.0 { 1.0 } else { 0.01 * hi.abs() };
            return Some((lo - d, hi + d));
        }
        Some((lo, hi))
    }

    /// Bilinear interpolation; NaN outside the grid (beyond half a spacing)
    /// and where the cell has no data. A cell with some NaN corners uses the
    /// nearest finite corner.
    fn sample(&self, x: f64, z: f64) -> f64 {
        let (Some((ix, fx)), Some((iz, fz))) = (locate(&self.xs, x), locate(&self.zs, z)) else {
            return f64::NAN;
        };
        let v = [
            self.at(ix, iz),
            self.at(ix + 1, iz),
            self.at(ix, iz + 1),
            self.at(ix + 1, iz + 1),
        ];
        let w = [
            (1.0 - fx) * (1.0 - fz),
            fx * (1.0 - fz),
            (1.0 - fx) * fz,
            fx * fz,
        ];
        if v.iter().all(|v| v.is_finite()) {
            return v.iter().zip(&w).map(|(v, w)| v * w).sum();
        }
        let mut best = (f64::NEG_INFINITY, f64::NAN);
        for (v, w) in v.iter().zip(&w) {
            if v.is_finite() && *w > best.0 {
                best = (*w, *v);
            }
        }
        best.1
    }
}

/// Index of the grid interval holding `x` and the fraction within it;
/// within half a spacing outside the ends, clamps to the end sample.
fn locate(xs: &[f64], x: f64) -> Option<(usize, f64)> {
    let n = xs.len();
    if !x.is_finite() {
        return None;
    }
    if x <= xs[0] {
        return (x >= xs[0] - 0.5 * (xs[1] - xs[0]) - 1e-12 * (xs[1] - xs[0])).then_some((0, 0.0));
    }
    if x >= xs[n - 1] {
        let d = xs[n - 1] - xs[n - 2];
        return (x <= xs[n - 1] + 0.5 * d + 1e-12 * d).then_some((n - 2, 1.0));
    }
    let i = xs.partition_point(|&v| v <= x).saturating_sub(1).min(n - 2);
    Some((i, (x - xs[i]) / (xs[i + 1] - xs[i])))
}

/// Isoline segments of `grid` at `level` by marching squares (saddles
/// resolved with the cell-centre average); cells with NaN are skipped.
fn marching_squares(grid: &Grid2, level: f64, out: &mut Vec<[[f64; 2]; 2]>) {
    let (nx, nz) = (grid.xs.len(), grid.zs.len());
    for iz in 0..nz - 1 {
        for ix in 0..nx - 1 {
            // corners a (ix,iz), b (ix+1,iz), c (ix+1,iz+1), d (ix,iz+1)
            let (x0, x1, z0, z1) = (grid.xs[ix], grid.xs[ix + 1], grid.zs[iz], grid.zs[iz + 1]);
            let a = grid.at(ix, iz);
            let b = grid.at(ix + 1, iz);
            let c = grid.at(ix + 1, iz + 1);
            let d = grid.at(ix, iz + 1);
            if !(a.is_finite() && b.is_finite() && c.is_finite() && d.is_finite()) {
                continue;
            }
            let case = (a > level) as u8
                | ((b > level) as u8) << 1
                | ((c > level) as u8) << 2
                | ((d > level) as u8) << 3;
            if case == 0 || case == 15 {
                continue;
            }
            let t = |p: f64, q: f64| ((level - p) / (q - p)).clamp(0.0, 1.0);
            // edges: 0 bottom a-b, 1 right b-c, 2 top d-c, 3 left a-d
            let edge = |e: u8| -> [f64; 2] {
                match e {
                    0 => [x0 + t(a, b) * (x1 - x0), z0],
                    1 => [x1, z0 + t(b, c) * (z1 - z0)],
                    2 => [x0 + t(d, c) * (x1 - x0), z1],
                    _ => [x0, z0 + t(a, d) * (z1 - z0)],
                }
            };
            let centre_high = 0.25 * (a + b + c + d) > level;
            let pairs: &[(u8, u8)] = match case {
                1 | 14 => &[(3, 0)],
                2 | 13 => &[(0, 1)],
                3 | 12 => &[(3, 1)],
                4 | 11 => &[(1, 2)],
                6 | 9 => &[(0, 2)],
                7 | 8 => &[(2, 3)],
                5 if centre_high => &[(0, 1), (2, 3)],
                5 => &[(3, 0), (1, 2)],
                10 if centre_high => &[(3, 0), (1, 2)],
                _ => &[(0, 1), (2, 3)],
            };
            for &(p, q) in pairs {
                out.push([edge(p), edge(q)]);
            }
        }
    }
}

// ----------------------------------------------------------------------------
// Text helpers

fn tick_label(v: f64, step: f64) -> String {
    if v == 0.0 || v.abs() < 1e-9 * step.abs() {
        return "0".to_string();
    }
    let a = v.abs().max(step.abs());
    if !(1e-3..1e5).contains(&a) {
        let s = format!("{v:.2e}");
        // 1.50e5 -> 1.5e5
        if let Some((m, e)) = s.split_once('e') {
            let m = if m.contains('.') {
                m.trim_end_matches('0').trim_end_matches('.')
            } else {
                m
            };
            return format!("{m}e{e}");
        }
        return s;
    }
    let decimals = (-step.abs().log10().floor()).max(0.0) as usize + 1;
    let s = format!("{v:.decimals$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" {
        "0".into()
    } else {
        s
    }
}

fn voltage_label(v: f64) -> String {
    if v == 0.0 {
        return "0 V".into();
    }
    let a = v.abs();
    let body = if a >= 100.0 {
        format!("{a:.0}")
    } else if a >= 1.0 {
        let s = format!("{a:.2}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        format!("{a:.3}")
            .trim_end_matches('0')
            .trim_end_matches('.')
            .to_string()
    };
    format!("{}{} V", if v > 0.0 { '+' } else { '-' }, body)
}

/// "Nice" tick values (steps of 1, 2 or 5 x 10^k) within [lo, hi].
fn nice_ticks(lo: f64, hi: f64, target: usize) -> (Vec<f64>, f64) {
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= 0.75 * raw)
        .unwrap_or(10.0 * mag);
    let mut ticks = Vec::new();
    let mut k = (lo / step).ceil();
    while k * step <= hi + 1e-9 * step {
        ticks.push(k * step);
        k += 1.0;
    }
    (ticks, step)
}

// ----------------------------------------------------------------------------
// Drawing

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// The bitmap backend's error type, named through the backend (plotters does not export it).
type BitmapError = <BitMapBackend<'static> as DrawingBackend>::ErrorType;

/// A drawing error as the line a user reads: the operating system's message where writing the
/// PNG failed ("No space left on device (os error 28)"), else plotters' own message.
fn plot_err(e: DrawingAreaErrorKind<BitmapError>) -> io::Error {
    match e {
        DrawingAreaErrorKind::BackendError(DrawingErrorKind::DrawingError(b)) => match b {
            BitmapError::IOError(io) => io,
            BitmapError::ImageError(img) => super::plain_io_error(&img, "writing the PNG file"),
            other => io::Error::other(format!("plotting failed: {other}")),
        },
        other => io::Error::other(format!("plotting failed: {other}")),
    }
}

/// Maps metres to absolute pixels of the plot area.
#[derive(Clone, Copy)]
struct Frame {
    x0: i32,
    y0: i32,
    w: i32,
    h: i32,
    lx: f64,
    lz: f64,
}

impl Frame {
    fn px(&self, p: [f64; 2]) -> (f64, f64) {
        (
            self.x0 as f64 + p[0] / self.lx * self.w as f64,
            self.y0 as f64 + (1.0 - p[1] / self.lz) * self.h as f64,
        )
    }
    fn pxi(&self, p: [f64; 2]) -> (i32, i32) {
        let (x, y) = self.px(p);
        (x.round() as i32, y.round() as i32)
    }
    /// Pixels per metre (equal in x and z up to rounding).
    fn scale(&self) -> f64 {
        0.5 * (self.w as f64 / self.lx + self.h as f64 / self.lz)
    }
}

fn check_overlay(what: &str, o: &Overlay) -> io::Result<()> {
    if !(o.lx.is_finite() && o.lz.is_finite() && o.lx > 0.0 && o.lz > 0.0) {
        return Err(invalid_input(format!(
            "{what}: box size {} x {} m is not positive",
            o.lx, o.lz
        )));
    }
    Ok(())
}

/// Horizontal metrics of the bundled font, read from its `hhea`, `hmtx` and
/// `cmap` tables. plotters' ab_glyph renderer draws every glyph's ink at the
/// pen position (dropping the left side bearing, so "0.8" looks like
/// "0. 8"); [`text`] therefore places each character itself.
struct FontMetrics {
    /// Pixels per font unit at a font size of 1 px (ab_glyph scales so that
    /// ascent - descent equals the font size).
    unit: f64,
    /// (advance, left side bearing) in font units, by character.
    glyphs: std::collections::HashMap<char, (f64, f64)>,
    fallback: (f64, f64),
}

fn font_metrics() -> &'static FontMetrics {
    static METRICS: std::sync::OnceLock<FontMetrics> = std::sync::OnceLock::new();
    METRICS.get_or_init(|| {
        parse_font_metrics(FONT_BYTES).unwrap_or(FontMetrics {
            unit: 1.0 / 2384.0,
            glyphs: Default::default(),
            fallback: (1303.0, 0.0),
        })
    })
}

fn parse_font_metrics(b: &[u8]) -> Option<FontMetrics> {
    let u16_at =
        |o: usize| -> Option<u16> { Some(u16::from_be_bytes([*b.get(o)?, *b.get(o + 1)?])) };
    let i16_at = |o: usize| u16_at(o).map(|v| v as i16);
    let u32_at = |o: usize| -> Option<u32> {
        Some(u32::from_be_bytes([
            *b.get(o)?,
            *b.get(o + 1)?,
            *b.get(o + 2)?,
            *b.get(o + 3)?,
        ]))
    };
    let num_tables = u16_at(4)? as usize;
    let table = |tag: &[u8; 4]| -> Option<usize> {
        (0..num_tables)
            .map(|i| 12 + 16 * i)
            .find(|&r| b.get(r..r + 4) == Some(&tag[..]))
            .and_then(|r| u32_at(r + 8).map(|o| o as usize))
    };
    let hhea = table(b"hhea")?;
    let ascent = i16_at(hhea + 4)? as f64;
    let descent = i16_at(hhea + 6)? as f64;
    let n_hmetrics = u16_at(hhea + 34)? as usize;
    let hmtx = table(b"hmtx")?;
    let metrics = |gid: usize| -> Option<(f64, f64)> {
        if gid < n_hmetrics {
            Some((
                u16_at(hmtx + 4 * gid)? as f64,
                i16_at(hmtx + 4 * gid + 2)? as f64,
            ))
        } else {
            let adv = u16_at(hmtx + 4 * (n_hmetrics - 1))? as f64;
            let lsb = i16_at(hmtx + 4 * n_hmetrics + 2 * (gid - n_hmetrics))? as f64;
            Some((adv, lsb))
        }
    };
    // cmap: a format 4 (BMP) subtable, Windows Unicode or Unicode platform.
    let cmap = table(b"cmap")?;
    let sub = (0..u16_at(cmap + 2)? as usize).find_map(|i| {
        let r = cmap + 4 + 8 * i;
        let (pid, eid) = (u16_at(r)?, u16_at(r + 2)?);
        let off = cmap + u32_at(r + 4)? as usize;
        ((pid == 3 && eid == 1 || pid == 0) && u16_at(off)? == 4).then_some(off)
    })?;
    let seg2 = u16_at(sub + 6)? as usize;
    let ends = sub + 14;
    let starts = ends + seg2 + 2;
    let deltas = starts + seg2;
    let ranges = deltas + seg2;
    let gid_of = |c: u32| -> Option<usize> {
        for k in (0..seg2).step_by(2) {
            let end = u16_at(ends + k)? as u32;
            if c > end {
                continue;
            }
            let start = u16_at(starts + k)? as u32;
            if c < start {
                return None;
            }
            let delta = u16_at(deltas + k)?;
            let ro = u16_at(ranges + k)? as usize;
            let g = if ro == 0 {
                (c as u16).wrapping_add(delta)
            } else {
                let g = u16_at(ranges + k + ro + 2 * (c - start) as usize)?;
                if g == 0 {
                    return None;
                }
                g.wrapping_add(delta)
            };
            return Some(g as usize);
        }
        None
    };
    let mut glyphs = std::collections::HashMap::new();
    for c in (0x20u32..0x250).chain(0x2000..0x2300) {
        if let (Some(ch), Some(g)) = (char::from_u32(c), gid_of(c)) {
            if let Some(m) = metrics(g) {
                glyphs.insert(ch, m);
            }
        }
    }
    let fallback = *glyphs.get(&'0')?;
    Some(FontMetrics {
        unit: 1.0 / (ascent - descent),
        glyphs,
        fallback,
    })
}

/// Pen positions (pixels, from the start) of every character and the total
/// advance width of `s` at size `px`.
fn layout(s: &str, px: f64) -> (Vec<(char, f64, f64)>, f64) {
    let m = font_metrics();
    let k = m.unit * px;
    let mut pen = 0.0;
    let mut out = Vec::new();
    for c in s.chars() {
        let (adv, lsb) = m.glyphs.get(&c).copied().unwrap_or(m.fallback);
        out.push((c, pen, (lsb * k).floor()));
        pen += adv * k;
    }
    (out, pen)
}

fn text_width(_root: &Area, s: &str, px: f64) -> io::Result<i32> {
    Ok(layout(s, px).1.round() as i32)
}

/// Where plotters' renderer must put each character of `s` (size `px`, drawn from its
/// top left corner, before any rotation) so that the glyphs keep their side bearings: along
/// the text aligned to the anchor by `h`, across it with the middle of the capitals `cap_mid`
/// pixels below the anchor. Spaces are left out.
fn glyph_offsets(s: &str, px: f64, h: HPos, cap_mid: f64) -> Vec<(char, i32, i32)> {
    // With plotters' ab_glyph renderer and a "Top" anchor, the baseline lies px/2 below the
    // anchor and DejaVu's capitals are 0.626 px tall: their middle is 0.187 px below it.
    let dy = (cap_mid - 0.187 * px).round() as i32;
    let (chars, width) = layout(s, px);
    let start = match h {
        HPos::Left => 0.0,
        HPos::Center => -0.5 * width,
        HPos::Right => -width,
    };
    chars
        .into_iter()
        .filter(|&(c, _, _)| c != ' ')
        .map(|(c, pen, lsb)| (c, (start + pen + lsb).round() as i32, dy))
        .collect()
}

/// Draws `s` with its visible glyphs (digits, capitals) aligned to `at`:
/// horizontally by `h`, vertically by `v` (Top: cap line, Center: middle of
/// the capitals, Bottom: baseline). `upwards` rotates the text to read
/// bottom to top (then `h` applies along the text and the column of text
/// is centred on `at.0`).
#[allow(clippy::too_many_arguments)]
fn text(
    root: &Area,
    s: &str,
    px: f64,
    colour: RGBColor,
    at: (i32, i32),
    h: HPos,
    v: VPos,
    upwards: bool,
) -> io::Result<()> {
    let cap_mid = match v {
        _ if upwards => 0.0,
        VPos::Top => 0.313 * px,
        VPos::Center => 0.0,
        VPos::Bottom => -0.313 * px,
    };
    let turn = if upwards {
        FontTransform::Rotate270
    } else {
        FontTransform::None
    };
    let style = TextStyle::from((FONT, px).into_font())
        .color(&colour)
        .pos(Pos::new(HPos::Left, VPos::Top))
        .transform(turn.clone());
    for (c, dx, dy) in glyph_offsets(s, px, h, cap_mid) {
        let (x, y) = turn.transform(dx, dy);
        root.draw_text(c.encode_utf8(&mut [0; 4]), &style, (at.0 + x, at.1 + y))
            .map_err(plot_err)?;
    }
    Ok(())
}

/// Antialiased straight line of `width` pixels from `a` to `b` (flat ends).
fn aa_line(
    root: &Area,
    a: (f64, f64),
    b: (f64, f64),
    colour: RGBColor,
    width: f64,
) -> io::Result<()> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = dx * dx + dy * dy;
    if len2 < 1e-12 {
        return Ok(());
    }
    let half = 0.5 * width;
    let pad = half + 1.0;
    let (x0, x1) = (a.0.min(b.0) - pad, a.0.max(b.0) + pad);
    let (y0, y1) = (a.1.min(b.1) - pad, a.1.max(b.1) + pad);
    for j in (y0.floor() as i32)..=(y1.ceil() as i32) {
        for i in (x0.floor() as i32)..=(x1.ceil() as i32) {
            let (px, py) = (i as f64 + 0.5, j as f64 + 0.5);
            let t = ((px - a.0) * dx + (py - a.1) * dy) / len2;
            if !(0.0..1.0).contains(&t) {
                continue;
            }
            let d = ((px - a.0) * dy - (py - a.1) * dx).abs() / len2.sqrt();
            let cover = (half + 0.5 - d).clamp(0.0, 1.0);
            if cover > 0.0 {
                root.draw_pixel((i, j), &colour.mix(cover))
                    .map_err(plot_err)?;
            }
        }
    }
    Ok(())
}

/// Everything common to both pictures: colour map, axes, box, colour bar,
/// title, electrodes, particles; `extra` draws between the colour map and
/// the overlay (isolines, arrows).
#[allow(clippy::too_many_arguments)]
fn draw_figure(
    path: &Path,
    what: &str,
    title: &str,
    field: &Grid2,
    bar_label: &str,
    bar_marks: &[f64],
    overlay: &Overlay,
    extra: &dyn Fn(&Area, &Frame) -> io::Result<()>,
) -> io::Result<()> {
    check_overlay(what, overlay)?;
    field.check(what)?;
    register_bundled_font();
    let (vmin, vmax) = field.range().unwrap_or((0.0, 1.0));
    let (fig_w, fig_h) = figure_size(overlay.lx, overlay.lz);
    let (plot_w, plot_h) = plot_size(overlay.lx, overlay.lz);
    let frame = Frame {
        x0: (MARGIN_LEFT + Y_LABEL_AREA) as i32,
        y0: TOP_AREA as i32,
        w: plot_w as i32,
        h: plot_h as i32,
        lx: overlay.lx,
        lz: overlay.lz,
    };

    write_atomically(path, true, |tmp| {
        let root = BitMapBackend::new(tmp, (fig_w, fig_h)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;

        // Colour map, pixel by pixel.
        let span = vmax - vmin;
        for j in 0..frame.h {
            let z = overlay.lz * (1.0 - (j as f64 + 0.5) / frame.h as f64);
            for i in 0..frame.w {
                let x = overlay.lx * (i as f64 + 0.5) / frame.w as f64;
                let v = field.sample(x, z);
                let c = if v.is_finite() {
                    viridis((v - vmin) / span)
                } else {
                    NO_DATA
                };
                root.draw_pixel((frame.x0 + i, frame.y0 + j), &c)
                    .map_err(plot_err)?;
            }
        }

        extra(&root, &frame)?;

        draw_axes(&root, &frame)?;
        draw_particles(&root, &frame, &overlay.particles)?;
        draw_electrodes(&root, &frame, &overlay.electrodes)?;
        draw_colour_bar(&root, &frame, vmin, vmax, bar_label, bar_marks)?;

        // Title, centred over the plot and colour bar.
        let cx = (frame.x0 + fig_w as i32 - 24) / 2;
        text(
            &root,
            title,
            TITLE_PX,
            BLACK,
            (cx, TOP_AREA as i32 / 2),
            HPos::Center,
            VPos::Center,
            false,
        )?;

        root.present().map_err(plot_err)?;
        Ok(())
    })
}

/// Box outline, ticks every 1, 2 or 5 x 10^k mm, tick labels and axis
/// titles.
fn draw_axes(root: &Area, f: &Frame) -> io::Result<()> {
    let (x0, y0, x1, y1) = (f.x0, f.y0, f.x0 + f.w, f.y0 + f.h);
    root.draw(&Rectangle::new([(x0 - 1, y0 - 1), (x1, y1)], BLACK))
        .map_err(plot_err)?;
    let (lx_mm, lz_mm) = (f.lx * 1e3, f.lz * 1e3);
    let (xt, xs) = nice_ticks(
        0.0,
        lx_mm,
        ((f.w as f64) / 75.0).round().clamp(2.0, 10.0) as usize,
    );
    for &t in &xt {
        let x = (x0 as f64 + t / lx_mm * f.w as f64).round() as i32;
        let x = x.min(x1 - 1);
        root.draw(&PathElement::new(vec![(x, y1), (x, y1 + 6)], BLACK))
            .map_err(plot_err)?;
        text(
            root,
            &tick_label(t, xs),
            TICK_PX,
            BLACK,
            (x, y1 + 11),
            HPos::Center,
            VPos::Top,
            false,
        )?;
    }
    let (zt, zs) = nice_ticks(
        0.0,
        lz_mm,
        ((f.h as f64) / 75.0).round().clamp(2.0, 10.0) as usize,
    );
    let mut widest = 0;
    for &t in &zt {
        let y = (y1 as f64 - t / lz_mm * f.h as f64).round() as i32;
        let y = y.max(y0 - 1);
        root.draw(&PathElement::new(vec![(x0 - 7, y), (x0 - 1, y)], BLACK))
            .map_err(plot_err)?;
        let s = tick_label(t, zs);
        widest = widest.max(text_width(root, &s, TICK_PX)?);
        text(
            root,
            &s,
            TICK_PX,
            BLACK,
            (x0 - 10, y),
            HPos::Right,
            VPos::Center,
            false,
        )?;
    }
    text(
        root,
        "x [mm]",
        DESC_PX,
        BLACK,
        ((x0 + x1) / 2, y1 + 11 + TICK_PX as i32 + 14),
        HPos::Center,
        VPos::Top,
        false,
    )?;
    text(
        root,
        "z [mm]",
        DESC_PX,
        BLACK,
        (x0 - 10 - widest - 12 - DESC_PX as i32 / 2, (y0 + y1) / 2),
        HPos::Center,
        VPos::Center,
        true,
    )
}

fn draw_colour_bar(
    root: &Area,
    f: &Frame,
    vmin: f64,
    vmax: f64,
    label: &str,
    marks: &[f64],
) -> io::Result<()> {
    let x0 = f.x0 + f.w + BAR_GAP;
    let x1 = x0 + BAR_WIDTH;
    let (y0, y1) = (f.y0, f.y0 + f.h.max(PLOT_H_MIN as i32));
    let h = y1 - y0;
    for j in 0..h {
        let t = 1.0 - (j as f64 + 0.5) / h as f64;
        root.draw(&Rectangle::new(
            [(x0, y0 + j), (x1, y0 + j + 1)],
            viridis(t).filled(),
        ))
        .map_err(plot_err)?;
    }
    let to_y = |v: f64| y1 as f64 - (v - vmin) / (vmax - vmin) * h as f64;
    for &m in marks {
        let y = to_y(m).round() as i32;
        root.draw(&PathElement::new(vec![(x0, y), (x1, y)], BLACK))
            .map_err(plot_err)?;
    }
    root.draw(&Rectangle::new([(x0 - 1, y0 - 1), (x1, y1)], BLACK))
        .map_err(plot_err)?;

    let target = ((h as f64) / 70.0).round().clamp(3.0, 10.0) as usize;
    let (ticks, step) = nice_ticks(vmin, vmax, target);
    let mut widest = 0;
    for &t in &ticks {
        let y = (to_y(t).round() as i32).clamp(y0 - 1, y1 - 1);
        root.draw(&PathElement::new(vec![(x1, y), (x1 + 6, y)], BLACK))
            .map_err(plot_err)?;
        let s = tick_label(t, step);
        widest = widest.max(text_width(root, &s, TICK_PX)?);
        text(
            root,
            &s,
            TICK_PX,
            BLACK,
            (x1 + 9, y),
            HPos::Left,
            VPos::Center,
            false,
        )?;
    }
    // Bar label, reading upwards, right of the tick labels.
    let lx = x1 + 9 + widest + 12 + (DESC_PX as i32) / 2;
    text(
        root,
        label,
        DESC_PX,
        BLACK,
        (lx, (y0 + y1) / 2),
        HPos::Center,
        VPos::Center,
        true,
    )
}

/// Antialiased ring of radius `r` (pixels, to the middle of the ring):
/// white, with black edges.
fn draw_ring(root: &Area, c: (f64, f64), r: f64) -> io::Result<()> {
    const WHITE_HALF: f64 = 1.1;
    const OUTER_HALF: f64 = 2.6;
    let pad = OUTER_HALF + 1.0;
    for j in ((c.1 - r - pad).floor() as i32)..=((c.1 + r + pad).ceil() as i32) {
        for i in ((c.0 - r - pad).floor() as i32)..=((c.0 + r + pad).ceil() as i32) {
            let d = ((i as f64 + 0.5 - c.0).hypot(j as f64 + 0.5 - c.1) - r).abs();
            let black = (OUTER_HALF + 0.5 - d).clamp(0.0, 1.0);
            if black <= 0.0 {
                continue;
            }
            root.draw_pixel((i, j), &BLACK.mix(black))
                .map_err(plot_err)?;
            let white = (WHITE_HALF + 0.5 - d).clamp(0.0, 1.0);
            if white > 0.0 {
                root.draw_pixel((i, j), &WHITE.mix(white))
                    .map_err(plot_err)?;
            }
        }
    }
    Ok(())
}

/// Antialiased filled disc of radius `r` (pixels) with a 1-pixel black edge.
fn draw_disc(root: &Area, c: (f64, f64), r: f64, colour: RGBColor) -> io::Result<()> {
    for j in ((c.1 - r - 2.0).floor() as i32)..=((c.1 + r + 2.0).ceil() as i32) {
        for i in ((c.0 - r - 2.0).floor() as i32)..=((c.0 + r + 2.0).ceil() as i32) {
            let d = (i as f64 + 0.5 - c.0).hypot(j as f64 + 0.5 - c.1) - r;
            let edge = (1.5 - d.abs()).clamp(0.0, 1.0);
            let inside = (0.5 - d).clamp(0.0, 1.0);
            if inside > 0.0 {
                root.draw_pixel((i, j), &colour.mix(inside))
                    .map_err(plot_err)?;
            }
            if edge > 0.0 {
                root.draw_pixel((i, j), &BLACK.mix(0.8 * edge))
                    .map_err(plot_err)?;
            }
        }
    }
    Ok(())
}

/// The paper's red-yellow-green-blue colour code of time: `t` in [0, 1] from start to end.
pub fn rygb(t: f64) -> (u8, u8, u8) {
    let stops = [
        (230.0, 20.0, 20.0),
        (240.0, 200.0, 0.0),
        (20.0, 170.0, 40.0),
        (30.0, 60.0, 230.0),
    ];
    let t = t.clamp(0.0, 1.0) * 3.0;
    let k = (t.floor() as usize).min(2);
    let u = t - k as f64;
    let (a, b) = (stops[k], stops[k + 1]);
    let m = |x: f64, y: f64| (x + u * (y - x)).round() as u8;
    (m(a.0, b.0), m(a.1, b.1), m(a.2, b.2))
}

fn draw_particles(root: &Area, f: &Frame, particles: &[ParticleMark]) -> io::Result<()> {
    let s = f.scale();
    for p in particles {
        if !(p.radius.is_finite() && p.center.iter().all(|c| c.is_finite())) {
            continue;
        }
        let c = f.px(p.center);
        let r = (p.radius * s).max(2.0);
        match p.fill {
            Some(rgb) => draw_disc(root, c, r, RGBColor(rgb.0, rgb.1, rgb.2))?,
            None => draw_ring(root, c, r)?,
        }
        if let Some(v) = p.arrow {
            let n = v[0].hypot(v[1]);
            if n.is_finite() && n > 0.0 {
                let len = 1.5 * r;
                let d = (v[0] / n * len, -v[1] / n * len);
                draw_arrow(root, c, d, PARTICLE_ARROW, 3.0, true)?;
            }
        }
    }
    Ok(())
}

/// Signed distance (pixels) from `p` to the triangle `t`; negative inside.
fn triangle_sd(p: (f64, f64), t: &[(f64, f64); 3]) -> f64 {
    let mut d = f64::INFINITY;
    let mut sign = 0i32;
    for k in 0..3 {
        let (a, b) = (t[k], t[(k + 1) % 3]);
        let (ex, ey) = (b.0 - a.0, b.1 - a.1);
        let (wx, wy) = (p.0 - a.0, p.1 - a.1);
        let h = ((wx * ex + wy * ey) / (ex * ex + ey * ey)).clamp(0.0, 1.0);
        d = d.min((wx - h * ex).hypot(wy - h * ey));
        sign += if ex * wy - ey * wx >= 0.0 { 1 } else { -1 };
    }
    if sign.abs() == 3 {
        -d
    } else {
        d
    }
}

/// Antialiased filled triangle, optionally with a black edge `edge` pixels
/// wide around it.
fn aa_triangle(root: &Area, t: [(f64, f64); 3], colour: RGBColor, edge: f64) -> io::Result<()> {
    let pad = edge + 1.0;
    let xs = t.iter().map(|p| p.0);
    let ys = t.iter().map(|p| p.1);
    let (x0, x1) = (
        xs.clone().fold(f64::INFINITY, f64::min),
        xs.fold(f64::NEG_INFINITY, f64::max),
    );
    let (y0, y1) = (
        ys.clone().fold(f64::INFINITY, f64::min),
        ys.fold(f64::NEG_INFINITY, f64::max),
    );
    for j in ((y0 - pad).floor() as i32)..=((y1 + pad).ceil() as i32) {
        for i in ((x0 - pad).floor() as i32)..=((x1 + pad).ceil() as i32) {
            let sd = triangle_sd((i as f64 + 0.5, j as f64 + 0.5), &t);
            if edge > 0.0 {
                let a = (edge + 0.5 - sd).clamp(0.0, 1.0);
                if a > 0.0 {
                    root.draw_pixel((i, j), &BLACK.mix(a)).map_err(plot_err)?;
                }
            }
            let a = (0.5 - sd).clamp(0.0, 1.0);
            if a > 0.0 {
                root.draw_pixel((i, j), &colour.mix(a)).map_err(plot_err)?;
            }
        }
    }
    Ok(())
}

/// An antialiased arrow from `tail` along `d` (pixels): a shaft `width`
/// pixels wide and a filled triangular head, optionally with a 1 pixel
/// black outline for contrast on any background.
fn draw_arrow(
    root: &Area,
    tail: (f64, f64),
    d: (f64, f64),
    colour: RGBColor,
    width: f64,
    outline: bool,
) -> io::Result<()> {
    let len = d.0.hypot(d.1);
    if len < 1.0 {
        return Ok(());
    }
    let (ux, uy) = (d.0 / len, d.1 / len);
    let head_len = (0.4 * len).clamp(3.0, 7.0 + 3.0 * width);
    let head_half = 0.5 * head_len.max(2.2 * width);
    let tip = (tail.0 + d.0, tail.1 + d.1);
    let base = (tip.0 - ux * head_len, tip.1 - uy * head_len);
    let head = [
        tip,
        (base.0 - uy * head_half, base.1 + ux * head_half),
        (base.0 + uy * head_half, base.1 - ux * head_half),
    ];
    // the shaft runs a little into the head so that they join cleanly
    let join = (base.0 + ux, base.1 + uy);
    let edge = if outline { 1.0 } else { 0.0 };
    if outline && head_len < len {
        aa_line(root, tail, join, BLACK, width + 2.0 * edge)?;
    }
    aa_triangle(root, head, colour, edge)?;
    if head_len < len {
        aa_line(root, tail, join, colour, width)?;
    }
    // redraw the head's fill over the shaft's end
    aa_triangle(root, head, colour, 0.0)
}

fn draw_electrodes(root: &Area, f: &Frame, electrodes: &[ElectrodeMark]) -> io::Result<()> {
    const THICK: f64 = 9.0;
    for e in electrodes {
        if !e.from.iter().chain(&e.to).all(|v| v.is_finite()) {
            continue;
        }
        let colour = if e.voltage > 0.0 {
            POSITIVE
        } else if e.voltage < 0.0 {
            NEGATIVE
        } else {
            GROUNDED
        };
        let a = f.px(e.from);
        let b = f.px(e.to);
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = dx.hypot(dy).max(1e-9);
        let (nx, ny) = (-dy / len * THICK / 2.0, dx / len * THICK / 2.0);
        let p = |x: f64, y: f64| (x.round() as i32, y.round() as i32);
        let bar = vec![
            p(a.0 + nx, a.1 + ny),
            p(b.0 + nx, b.1 + ny),
            p(b.0 - nx, b.1 - ny),
            p(a.0 - nx, a.1 - ny),
        ];
        root.draw(&Polygon::new(bar.clone(), colour.filled()))
            .map_err(plot_err)?;
        let mut closed = bar;
        closed.push(closed[0]);
        root.draw(&PathElement::new(closed, BLACK))
            .map_err(plot_err)?;

        // Label inside the box, next to the middle of the bar, on a white
        // background.
        let mid = [0.5 * (e.from[0] + e.to[0]), 0.5 * (e.from[1] + e.to[1])];
        let label = voltage_label(e.voltage);
        let (tw, th) = (
            text_width(root, &label, LABEL_PX)? + 10,
            (0.626 * LABEL_PX).round() as i32 + 10,
        );
        let (mx, my) = f.pxi(mid);
        let off = THICK as i32 / 2 + 6;
        // nearest wall: 0 left, 1 right, 2 bottom, 3 top
        let dists = [
            mid[0].abs() / f.lx,
            (f.lx - mid[0]).abs() / f.lx,
            mid[1].abs() / f.lz,
            (f.lz - mid[1]).abs() / f.lz,
        ];
        let wall = (0..4)
            .min_by(|&i, &j| dists[i].total_cmp(&dists[j]))
            .unwrap_or(0);
        let (bx, by) = match wall {
            0 => (mx + off, my - th / 2),
            1 => (mx - off - tw, my - th / 2),
            2 => (mx - tw / 2, my - off - th),
            _ => (mx - tw / 2, my + off),
        };
        // keep the label inside the plot area
        let bx = bx.clamp(f.x0 + 2, (f.x0 + f.w - tw - 2).max(f.x0 + 2));
        let by = by.clamp(f.y0 + 2, (f.y0 + f.h - th - 2).max(f.y0 + 2));
        root.draw(&Rectangle::new(
            [(bx, by), (bx + tw, by + th)],
            WHITE.mix(0.88).filled(),
        ))
        .map_err(plot_err)?;
        root.draw(&Rectangle::new([(bx, by), (bx + tw, by + th)], colour))
            .map_err(plot_err)?;
        text(
            root,
            &label,
            LABEL_PX,
            colour,
            (bx + tw / 2, by + th / 2),
            HPos::Center,
            VPos::Center,
            false,
        )?;
    }
    Ok(())
}

// ----------------------------------------------------------------------------
// Public pictures

/// Filled colour map of `field` (viridis, low = dark purple, high = yellow)
/// with black isolines at `levels` evenly spaced values strictly between the
/// field's minimum and maximum (`min + k (max - min) / (levels + 1)`,
/// k = 1..=levels), found by marching squares on the grid; the isoline
/// values are marked by black lines across the colour bar. The colour bar
/// is labelled `bar_label` (e.g. "log10 |E| [V/m]"). `levels = 0` draws no
/// isolines.
pub fn plot_isolines(
    path: &Path,
    title: &str,
    field: &Grid2,
    bar_label: &str,
    levels: usize,
    overlay: &Overlay,
) -> io::Result<()> {
    field.check("plot_isolines")?;
    let marks: Vec<f64> = match field.range() {
        Some((lo, hi)) => (1..=levels)
            .map(|k| lo + k as f64 * (hi - lo) / (levels + 1) as f64)
            .collect(),
        None => Vec::new(),
    };
    let draw_lines = |root: &Area, f: &Frame| -> io::Result<()> {
        let mut segs = Vec::new();
        for &level in &marks {
            segs.clear();
            marching_squares(field, level, &mut segs);
            for s in &segs {
                aa_line(root, f.px(s[0]), f.px(s[1]), BLACK, ISOLINE_WIDTH)?;
            }
        }
        Ok(())
    };
    draw_figure(
        path,
        "plot_isolines",
        title,
        field,
        bar_label,
        &marks,
        overlay,
        &draw_lines,
    )
}

/// Filled colour map of `magnitude` (pass log10 of |grad|E|^2| for a log
/// scale) with arrows: each `(position, vector)` (metres, any units for the
/// vector) is drawn as a white arrow with a black outline, **centred** on
/// its position. Arrow lengths are proportional to |vector|, scaled so that
/// the longest arrow is 0.9 times the typical spacing between arrow
/// positions (the median nearest-neighbour distance on screen); normalise
/// the vectors (unit length) to get arrows that all have that length and
/// show direction only. Zero, NaN and arrows shorter than 1 pixel are
/// skipped.
pub fn plot_arrows(
    path: &Path,
    title: &str,
    magnitude: &Grid2,
    bar_label: &str,
    arrows: &[([f64; 2], [f64; 2])],
    overlay: &Overlay,
) -> io::Result<()> {
    check_overlay("plot_arrows", overlay)?;
    let valid: Vec<([f64; 2], [f64; 2])> = arrows
        .iter()
        .copied()
        .filter(|(p, v)| p.iter().chain(v).all(|c| c.is_finite()))
        .collect();
    let draw = |root: &Area, f: &Frame| -> io::Result<()> {
        if valid.is_empty() {
            return Ok(());
        }
        let pts: Vec<(f64, f64)> = valid.iter().map(|(p, _)| f.px(*p)).collect();
        let spacing = typical_spacing(&pts, f);
        let vmax = valid
            .iter()
            .map(|(_, v)| v[0].hypot(v[1]))
            .fold(0.0, f64::max);
        if vmax <= 0.0 {
            return Ok(());
        }
        let k = 0.9 * spacing / vmax;
        for ((_, v), c) in valid.iter().zip(&pts) {
            // screen y points down
            let d = (v[0] * k, -v[1] * k);
            let tail = (c.0 - 0.5 * d.0, c.1 - 0.5 * d.1);
            draw_arrow(root, tail, d, WHITE, 1.6, true)?;
        }
        Ok(())
    };
    draw_figure(
        path,
        "plot_arrows",
        title,
        magnitude,
        bar_label,
        &[],
        overlay,
        &draw,
    )
}

/// Median nearest-neighbour distance between arrow positions (pixels).
fn typical_spacing(pts: &[(f64, f64)], f: &Frame) -> f64 {
    let fallback = ((f.w as f64 * f.h as f64) / pts.len().max(1) as f64).sqrt();
    if pts.len() < 2 || pts.len() > 4000 {
        return fallback.min(0.25 * f.w.min(f.h) as f64);
    }
    let mut nn: Vec<f64> = pts
        .iter()
        .enumerate()
        .map(|(i, a)| {
            pts.iter()
                .enumerate()
                .filter(|(j, b)| *j != i && (b.0 != a.0 || b.1 != a.1))
                .map(|(_, b)| (b.0 - a.0).hypot(b.1 - a.1))
                .fold(f64::INFINITY, f64::min)
        })
        .filter(|d| d.is_finite())
        .collect();
    if nn.is_empty() {
        return fallback;
    }
    nn.sort_by(f64::total_cmp);
    nn[nn.len() / 2].min(0.25 * f.w.min(f.h) as f64)
}

// ----------------------------------------------------------------------------
// Line plots (curves against a linear or logarithmic x axis)

/// One curve of a [`LinePlot`]: `ys[i]` at `xs[i]`, joined by straight
/// segments (non-finite points break the curve).
#[derive(Clone, Debug)]
pub struct Curve {
    /// The legend entry; empty for none.
    pub label: String,
    /// x values of the points.
    pub xs: Vec<f64>,
    /// y values of the points.
    pub ys: Vec<f64>,
    /// RGB.
    pub colour: (u8, u8, u8),
    /// Line width in pixels.
    pub width: f64,
    /// Draw the curve dashed.
    pub dashed: bool,
}

/// A vertical line across the plot at `x`, labelled at its top (e.g. a
/// crossover frequency).
#[derive(Clone, Debug)]
pub struct VMarker {
    /// Where the line crosses the x axis (in x-axis units).
    pub x: f64,
    /// The label at its top.
    pub label: String,
}

/// A line plot: axes, light grid, curves, legend, vertical markers.
#[derive(Clone, Debug)]
pub struct LinePlot {
    /// The title above the plot.
    pub title: String,
    /// A smaller line under the title (shrunk to fit the width); empty for
    /// none.
    pub subtitle: String,
    /// The x axis label.
    pub x_label: String,
    /// The y axis label.
    pub y_label: String,
    /// [lo, hi] shown along x (both > 0 when `log_x`).
    pub x_range: [f64; 2],
    /// [lo, hi] shown along y; curves are clipped to it.
    pub y_range: [f64; 2],
    /// Logarithmic x axis, ticks labelled at the decades (10², 10³, ...)
    /// with minor ticks at 2..9 times each.
    pub log_x: bool,
    /// The curves, drawn in order.
    pub curves: Vec<Curve>,
    /// The vertical markers.
    pub markers: Vec<VMarker>,
}

/// The size in pixels of the pictures [`plot_lines`] draws.
pub const LINE_FIGURE_SIZE: (u32, u32) = (900, 660);
/// Line plots are drawn `SS` times larger in each direction and averaged down: plotters'
/// bitmap lines have no antialiasing, this gives smooth curves, dashes and grid lines.
const SS: i32 = 3;
/// Layout of a line plot in pixels of the final picture: the title's band, the right margin,
/// the band of the x ticks' labels and axis title, the margin below it, the least width of
/// the y ticks' labels and axis title, and the length of a (major) tick.
const LINE_TITLE_BAND: i32 = 52;
const LINE_RIGHT_AREA: i32 = 36;
const LINE_X_AXIS_AREA: i32 = 60;
const LINE_BOTTOM_MARGIN: i32 = 16;
const LINE_Y_AXIS_AREA: i32 = 78;
const TICK_LEN: i32 = 6;
const GRID_GREY: RGBColor = RGBColor(0xe4, 0xe4, 0xe4);
const MINOR_GREY: RGBColor = RGBColor(0xf2, 0xf2, 0xf2);
const AXIS_GREY: RGBColor = RGBColor(0x70, 0x70, 0x70);
const MARKER_GREY: RGBColor = RGBColor(0x50, 0x50, 0x50);

/// `n` written with superscript digits, e.g. -3 -> "⁻³".
fn superscript(n: i32) -> String {
    const SUP: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let mut s = String::new();
    if n < 0 {
        s.push('⁻');
    }
    for c in n.unsigned_abs().to_string().chars() {
        s.push(SUP[c.to_digit(10).unwrap_or(0) as usize]);
    }
    s
}

/// Ticks of a logarithmic axis over [lo, hi]: the labelled ones (the decades, and 2 and 5
/// times them when fewer than two decades are in range) and the others (2..9 times the
/// decades).
fn log_ticks(lo: f64, hi: f64) -> (Vec<f64>, Vec<f64>) {
    let (k0, k1) = (lo.log10().floor() as i32, hi.log10().ceil() as i32);
    let decades = (k0..=k1)
        .filter(|&k| (lo..=hi).contains(&10f64.powi(k)))
        .count();
    let (mut major, mut minor) = (Vec::new(), Vec::new());
    for k in k0..=k1 {
        for m in 1..10 {
            let v = m as f64 * 10f64.powi(k);
            if v < lo * (1.0 - 1e-12) || v > hi * (1.0 + 1e-12) {
                continue;
            }
            if m == 1 || decades < 2 && (m == 2 || m == 5) {
                major.push(v);
            } else {
                minor.push(v);
            }
        }
    }
    (major, minor)
}

/// The label of a labelled log-axis tick: "10³", "2×10³".
fn log_label(v: f64) -> String {
    let k = (v.log10() + 1e-9).floor() as i32;
    match (v / 10f64.powi(k)).round() as i32 {
        1 => format!("10{}", superscript(k)),
        m => format!("{m}\u{d7}10{}", superscript(k)),
    }
}

fn check_line_plot(p: &LinePlot) -> io::Result<()> {
    let [x0, x1] = p.x_range;
    let [y0, y1] = p.y_range;
    let ok_x = x0.is_finite() && x1.is_finite() && x0 < x1 && (!p.log_x || x0 > 0.0);
    if !ok_x {
        return Err(invalid_input(format!(
            "plot_lines: x range [{x0}, {x1}] must be increasing{}",
            if p.log_x { " and > 0 (log axis)" } else { "" }
        )));
    }
    if !(y0.is_finite() && y1.is_finite() && y0 < y1) {
        return Err(invalid_input(format!(
            "plot_lines: y range [{y0}, {y1}] must be increasing"
        )));
    }
    for c in &p.curves {
        if c.xs.len() != c.ys.len() {
            return Err(invalid_input(format!(
                "plot_lines: curve {:?} has {} x and {} y values",
                c.label,
                c.xs.len(),
                c.ys.len()
            )));
        }
    }
    Ok(())
}

/// A straight segment between two points.
type Segment = ((f64, f64), (f64, f64));

/// The part of the segment `a`-`b` inside the rectangle `r` = [[x0, x1], [y0, y1]]
/// (Liang-Barsky); an end inside comes back unchanged.
fn clip_segment(a: (f64, f64), b: (f64, f64), r: [[f64; 2]; 2]) -> Option<Segment> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - r[0][0]),
        (dx, r[0][1] - a.0),
        (-dy, a.1 - r[1][0]),
        (dy, r[1][1] - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else if p < 0.0 {
            t0 = t0.max(q / p);
        } else {
            t1 = t1.min(q / p);
        }
    }
    let at = |t: f64| match t {
        0.0 => a,
        1.0 => b,
        _ => (a.0 + t * dx, a.1 + t * dy),
    };
    (t0 <= t1).then(|| (at(t0), at(t1)))
}

/// The polylines of a curve's points inside the rectangle `r`: broken at points that are not
/// finite and where the curve leaves `r`.
fn visible_parts(pts: impl Iterator<Item = (f64, f64)>, r: [[f64; 2]; 2]) -> Vec<Vec<(f64, f64)>> {
    let mut parts: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut prev: Option<(f64, f64)> = None;
    // whether the last part ends at `prev`
    let mut open = false;
    for p in pts {
        if !(p.0.is_finite() && p.1.is_finite()) {
            (prev, open) = (None, false);
            continue;
        }
        if let Some(q) = prev {
            open = match clip_segment(q, p, r) {
                Some((a, b)) => {
                    match parts.last_mut() {
                        Some(last) if open && a == q => last.push(b),
                        _ => parts.push(vec![a, b]),
                    }
                    b == p
                }
                None => false,
            };
        }
        prev = Some(p);
    }
    parts
}

/// An axis with the given ticks whose labels the chart's formatters write (plotters formats
/// the labels of a [`WithKeyPoints`] axis only where the axis inside has a default format).
struct Labelled<R: Ranged>(WithKeyPoints<R>);

impl<R: Ranged> Ranged for Labelled<R>
where
    R::ValueType: Clone,
{
    type FormatOption = DefaultFormatting;
    type ValueType = R::ValueType;
    fn map(&self, value: &R::ValueType, limit: (i32, i32)) -> i32 {
        self.0.map(value, limit)
    }
    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<R::ValueType> {
        self.0.key_points(hint)
    }
    fn range(&self) -> std::ops::Range<R::ValueType> {
        self.0.range()
    }
    fn axis_pixel_range(&self, limit: (i32, i32)) -> std::ops::Range<i32> {
        self.0.axis_pixel_range(limit)
    }
}

/// A bitmap backend that draws text glyph by glyph with their side bearings (plotters' own
/// renderer drops them, see [`FontMetrics`]) and with the capitals centred on plotters' text
/// box: plotters' charts lay out their ticks, axis titles and legend through it.
struct Typeset<'a>(BitMapBackend<'a>);

type LineArea<'a> = DrawingArea<Typeset<'a>, Shift>;

/// A text style as given, drawn from its top left corner (one glyph of [`Typeset`]).
struct LeftTop<'s, S>(&'s S);

impl<S: BackendTextStyle> BackendTextStyle for LeftTop<'_, S> {
    type FontError = S::FontError;
    fn color(&self) -> BackendColor {
        self.0.color()
    }
    fn size(&self) -> f64 {
        self.0.size()
    }
    fn transform(&self) -> FontTransform {
        self.0.transform()
    }
    fn style(&self) -> FontStyle {
        self.0.style()
    }
    fn anchor(&self) -> Pos {
        Pos::new(HPos::Left, VPos::Top)
    }
    fn family(&self) -> FontFamily<'_> {
        self.0.family()
    }
    fn layout_box(&self, text: &str) -> Result<((i32, i32), (i32, i32)), Self::FontError> {
        self.0.layout_box(text)
    }
    fn draw<E, F: FnMut(i32, i32, BackendColor) -> Result<(), E>>(
        &self,
        text: &str,
        pos: (i32, i32),
        draw: F,
    ) -> Result<Result<(), E>, Self::FontError> {
        self.0.draw(text, pos, draw)
    }
}

impl DrawingBackend for Typeset<'_> {
    type ErrorType = BitmapError;

    fn get_size(&self) -> (u32, u32) {
        self.0.get_size()
    }
    fn ensure_prepared(&mut self) -> Result<(), DrawingErrorKind<BitmapError>> {
        self.0.ensure_prepared()
    }
    fn present(&mut self) -> Result<(), DrawingErrorKind<BitmapError>> {
        self.0.present()
    }
    fn draw_pixel(
        &mut self,
        p: BackendCoord,
        c: BackendColor,
    ) -> Result<(), DrawingErrorKind<BitmapError>> {
        self.0.draw_pixel(p, c)
    }
    fn draw_line<S: plotters_backend::BackendStyle>(
        &mut self,
        from: BackendCoord,
        to: BackendCoord,
        style: &S,
    ) -> Result<(), DrawingErrorKind<BitmapError>> {
        self.0.draw_line(from, to, style)
    }
    fn draw_rect<S: plotters_backend::BackendStyle>(
        &mut self,
        a: BackendCoord,
        b: BackendCoord,
        style: &S,
        fill: bool,
    ) -> Result<(), DrawingErrorKind<BitmapError>> {
        self.0.draw_rect(a, b, style, fill)
    }
    fn fill_polygon<S: plotters_backend::BackendStyle, I: IntoIterator<Item = BackendCoord>>(
        &mut self,
        vert: I,
        style: &S,
    ) -> Result<(), DrawingErrorKind<BitmapError>> {
        self.0.fill_polygon(vert, style)
    }
    fn estimate_text_size<S: BackendTextStyle>(
        &self,
        text: &str,
        style: &S,
    ) -> Result<(u32, u32), DrawingErrorKind<BitmapError>> {
        let px = style.size();
        Ok((layout(text, px).1.round() as u32, (px / 1.24) as u32))
    }
    fn draw_text<S: BackendTextStyle>(
        &mut self,
        text: &str,
        style: &S,
        pos: BackendCoord,
    ) -> Result<(), DrawingErrorKind<BitmapError>> {
        // plotters' text box is px / 1.24 tall (its layout estimate): a Top anchor is its top
        let half = 0.5 * style.size() / 1.24;
        let anchor = style.anchor();
        let cap_mid = match anchor.v_pos {
            VPos::Top => half,
            VPos::Center => 0.0,
            VPos::Bottom => -half,
        };
        let turn = style.transform();
        let glyph = LeftTop(style);
        for (c, dx, dy) in glyph_offsets(text, style.size(), anchor.h_pos, cap_mid) {
            let (x, y) = turn.transform(dx, dy);
            self.0
                .draw_text(c.encode_utf8(&mut [0; 4]), &glyph, (pos.0 + x, pos.1 + y))?;
        }
        Ok(())
    }
}

/// The legend's box (left, top, width, height; pixels of the plotting area) at the first of
/// the corners, then the middles of the sides, then the centre, that the fewest of
/// `segments` (pixels of the plotting area) cross.
fn legend_place(
    size: (i32, i32),
    area: (i32, i32),
    inset: i32,
    segments: &[Segment],
) -> (i32, i32) {
    let (w, h) = size;
    let xs = [area.0 - w - inset, inset, (area.0 - w) / 2];
    let ys = [inset, area.1 - h - inset, (area.1 - h) / 2];
    let order = [
        (0, 0),
        (1, 0),
        (0, 1),
        (1, 1),
        (2, 0),
        (2, 1),
        (0, 2),
        (1, 2),
        (2, 2),
    ];
    let crossing = |&(i, j): &(usize, usize)| {
        let (x, y) = (xs[i] as f64, ys[j] as f64);
        let r = [[x, x + w as f64], [y, y + h as f64]];
        segments
            .iter()
            .filter(|(a, b)| clip_segment(*a, *b, r).is_some())
            .count()
    };
    let (i, j) = order
        .iter()
        .min_by_key(|p| crossing(p))
        .copied()
        .unwrap_or((0, 0));
    (xs[i], ys[j])
}

/// The picture `big`, `SS` times `size` in each direction (RGB), averaged down to `size`.
fn downsample(big: &[u8], size: (u32, u32)) -> Vec<u8> {
    let (w, h, s) = (size.0 as usize, size.1 as usize, SS as usize);
    let mut out = vec![0u8; w * h * 3];
    for j in 0..h {
        for i in 0..w {
            for c in 0..3 {
                let sum: u32 = (0..s)
                    .flat_map(|dj| (0..s).map(move |di| (dj, di)))
                    .map(|(dj, di)| big[(((j * s + dj) * w * s) + i * s + di) * 3 + c] as u32)
                    .sum();
                let n = (s * s) as u32;
                out[(j * w + i) * 3 + c] = ((sum + n / 2) / n) as u8;
            }
        }
    }
    out
}

/// A line plot (see [`LinePlot`]), [`LINE_FIGURE_SIZE`] pixels, written
/// whole (temporary file, then rename). Curves are drawn in order, clipped to
/// the ranges; a light grid marks the major ticks (and, on a log axis, a
/// fainter one the minor ticks) and a grey line y = 0 when it is in range.
/// Markers are dashed vertical lines with their label in a white box just
/// above the plot (a label that would overlap another goes inside, near the
/// top). The legend is a box inside the plot in the corner (or the middle of
/// a side) that the fewest curve segments cross.
pub fn plot_lines(path: &Path, plot: &LinePlot) -> io::Result<()> {
    let rgb = render_lines(plot)?;
    let size = LINE_FIGURE_SIZE;
    let backend_err = |e| plot_err(DrawingAreaErrorKind::BackendError(e));
    write_atomically(path, true, |tmp| {
        let mut png = BitMapBackend::new(tmp, size);
        png.blit_bitmap((0, 0), size, &rgb).map_err(backend_err)?;
        png.present().map_err(backend_err)
    })
}

/// The pixels (RGB, rows from the top) of the line plot [`plot_lines`] writes.
fn render_lines(plot: &LinePlot) -> io::Result<Vec<u8>> {
    check_line_plot(plot)?;
    register_bundled_font();
    let (w, h) = LINE_FIGURE_SIZE;
    let big_size = (w * SS as u32, h * SS as u32);
    let mut big = vec![255u8; (big_size.0 * big_size.1 * 3) as usize];
    {
        let root = Typeset(BitMapBackend::with_buffer(&mut big, big_size)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_err)?;
        let [lo, hi] = plot.x_range;
        if plot.log_x {
            let (major, minor) = log_ticks(lo, hi);
            let axis = (lo..hi)
                .log_scale()
                .with_key_points(major)
                .with_light_points(minor.clone());
            draw_line_chart(&root, plot, Labelled(axis), &|v| log_label(*v), &minor)?;
        } else {
            let target = ((w as f64 - 126.0) / 90.0).round().clamp(2.0, 10.0) as usize;
            let (ticks, step) = nice_ticks(lo, hi, target);
            let axis = Labelled((lo..hi).with_key_points(ticks));
            draw_line_chart(&root, plot, axis, &|v| tick_label(*v, step), &[])?;
        }
        root.present().map_err(plot_err)?;
    }
    Ok(downsample(&big, LINE_FIGURE_SIZE))
}

/// Draws `plot` on `root` (`SS` times [`LINE_FIGURE_SIZE`]) with the x axis `x_axis`: its
/// key points are the labelled ticks (`x_label` writes them), its light points `x_minor`
/// get short ticks.
fn draw_line_chart<X>(
    root: &LineArea,
    plot: &LinePlot,
    x_axis: X,
    x_label: &dyn Fn(&f64) -> String,
    x_minor: &[f64],
) -> io::Result<()>
where
    X: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    let s = SS;
    let font = |px: f64| (FONT, px * s as f64).into_font();
    let (fig_w, fig_h) = (LINE_FIGURE_SIZE.0 as i32, LINE_FIGURE_SIZE.1 as i32);
    let [y_lo, y_hi] = plot.y_range;
    let in_x = |x: f64| x.is_finite() && x >= plot.x_range[0] && x <= plot.x_range[1];
    let markers: Vec<&VMarker> = plot.markers.iter().filter(|m| in_x(m.x)).collect();
    let top = LINE_TITLE_BAND
        + if plot.subtitle.is_empty() { 0 } else { 24 }
        + if markers.is_empty() { 0 } else { 28 };
    let plot_h = fig_h - top - LINE_X_AXIS_AREA - LINE_BOTTOM_MARGIN;
    let target = ((plot_h as f64) / 85.0).round().clamp(3.0, 10.0) as usize;
    let (y_ticks, y_step) = nice_ticks(y_lo, y_hi, target);
    let widest = y_ticks
        .iter()
        .map(|&v| layout(&tick_label(v, y_step), TICK_PX).1.ceil() as i32)
        .max()
        .unwrap_or(0);
    // tick, gap, labels, gap, the axis title turned upwards
    let y_area = (2 * TICK_LEN + widest + 12 + DESC_PX as i32).max(LINE_Y_AXIS_AREA);
    let left = (MARGIN_LEFT as i32 + LINE_Y_AXIS_AREA - y_area).max(4);
    // plotters centres its axis lines (s px wide) on the pixel next to the plotting area;
    // these offsets put them, and the frame drawn over them, on whole pixels of the picture
    let mut chart = ChartBuilder::on(root)
        .margin_top(top * s + 2)
        .margin_left(left * s)
        .margin_right(LINE_RIGHT_AREA * s - 1)
        .margin_bottom(LINE_BOTTOM_MARGIN * s - 1)
        .x_label_area_size(LINE_X_AXIS_AREA * s)
        .y_label_area_size(y_area * s + 2)
        .build_cartesian_2d(x_axis, Labelled((y_lo..y_hi).with_key_points(y_ticks)))
        .map_err(plot_err)?;
    let y_label = |v: &f64| tick_label(*v, y_step);
    chart
        .configure_mesh()
        .bold_line_style(GRID_GREY.stroke_width(s as u32))
        .light_line_style(MINOR_GREY.stroke_width(s as u32))
        .axis_style(BLACK.stroke_width(2))
        .set_all_tick_mark_size(TICK_LEN * s)
        .x_label_style(font(TICK_PX))
        .y_label_style(font(TICK_PX))
        .axis_desc_style(font(DESC_PX))
        .x_label_formatter(x_label)
        .y_label_formatter(&y_label)
        .x_desc(plot.x_label.as_str())
        .y_desc(plot.y_label.as_str())
        .draw()
        .map_err(plot_err)?;

    let (xs, ys) = chart.plotting_area().get_pixel_range();
    let (x0, y0, x1, y1) = (xs.start, ys.start, xs.end, ys.end);
    let [x_lo, x_hi] = plot.x_range;
    if y_lo < 0.0 && y_hi > 0.0 {
        chart
            .draw_series(LineSeries::new(
                [(x_lo, 0.0), (x_hi, 0.0)],
                AXIS_GREY.stroke_width(s as u32),
            ))
            .map_err(plot_err)?;
    }
    for &x in x_minor {
        let (px, _) = chart.backend_coord(&(x, y_lo));
        root.draw(&PathElement::new(
            [(px, y1), (px, y1 + TICK_LEN * s / 2)],
            BLACK.stroke_width(s as u32),
        ))
        .map_err(plot_err)?;
    }

    let marker_style = MARKER_GREY.stroke_width((1.3 * s as f64).round() as u32);
    for m in &markers {
        chart
            .draw_series(std::iter::once(DashedPathElement::new(
                [(m.x, y_lo), (m.x, y_hi)],
                6 * s,
                4 * s,
                marker_style,
            )))
            .map_err(plot_err)?;
    }

    // Curves, clipped in the axes' own scale (ln x on a log axis).
    let to_axis = |x: f64| if plot.log_x { x.ln() } else { x };
    let from_axis = |u: f64| if plot.log_x { u.exp() } else { u };
    let window = [[to_axis(x_lo), to_axis(x_hi)], [y_lo, y_hi]];
    let mut crossing = Vec::new(); // the drawn segments in pixels, for the legend's place
    for c in &plot.curves {
        let style = RGBColor(c.colour.0, c.colour.1, c.colour.2)
            .stroke_width(((c.width * s as f64).round() as u32).max(1));
        let dashed = c.dashed;
        if !c.label.is_empty() {
            chart
                .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())
                .map_err(plot_err)?
                .label(c.label.as_str())
                .legend(move |(x, y)| {
                    let sample = [(x, y), (x + 36 * s, y)];
                    if dashed {
                        DashedPathElement::new(sample, 10 * s, 6 * s, style).into_dyn()
                    } else {
                        PathElement::new(sample, style).into_dyn()
                    }
                });
        }
        let pts = c.xs.iter().zip(&c.ys).map(|(&x, &y)| {
            let u = if plot.log_x && x <= 0.0 {
                f64::NAN
            } else {
                to_axis(x)
            };
            (u, y)
        });
        for part in visible_parts(pts, window) {
            let part: Vec<(f64, f64)> = part.into_iter().map(|(u, y)| (from_axis(u), y)).collect();
            let px: Vec<(f64, f64)> = part
                .iter()
                .map(|p| {
                    let (a, b) = chart.backend_coord(p);
                    ((a - x0) as f64, (b - y0) as f64)
                })
                .collect();
            crossing.extend(px.windows(2).map(|w| (w[0], w[1])));
            if dashed {
                chart.draw_series(std::iter::once(DashedPathElement::new(
                    part,
                    10 * s,
                    6 * s,
                    style,
                )))
            } else {
                chart.draw_series(std::iter::once(PathElement::new(part, style)))
            }
            .map_err(plot_err)?;
        }
    }

    // Marker labels in white boxes right of their line (left of it near the right edge): in
    // the row just above the frame; a label that would overlap one already placed goes one
    // row lower, inside the frame.
    let (pad, th) = (5 * s, ((0.626 * LABEL_PX).round() as i32 + 10) * s);
    let mut placed: Vec<(i32, i32, i32)> = Vec::new(); // (left, right, row)
    for m in &markers {
        let tw = layout(&m.label, LABEL_PX * s as f64).1.round() as i32 + 2 * pad;
        let (x, _) = chart.backend_coord(&(m.x, y_lo));
        crossing.push((((x - x0) as f64, 0.0), ((x - x0) as f64, (y1 - y0) as f64)));
        let l = if x + 4 * s + tw <= x1 {
            x + 4 * s
        } else {
            x - 4 * s - tw
        };
        let r = l + tw;
        let mut row = 0;
        while placed
            .iter()
            .any(|&(pl, pr, rw)| rw == row && pl < r + 4 * s && l < pr + 4 * s)
        {
            row += 1;
        }
        placed.push((l, r, row));
        let t = if row == 0 {
            y0 - 4 * s - th
        } else {
            y0 + (6 + (row - 1) * 4) * s + (row - 1) * th
        };
        if row == 0 {
            // the marker's line continues up to its label
            root.draw(&PathElement::new([(x, t + th), (x, y0)], marker_style))
                .map_err(plot_err)?;
        }
        root.draw(&Rectangle::new(
            [(l, t), (r, t + th)],
            WHITE.mix(0.9).filled(),
        ))
        .map_err(plot_err)?;
        root.draw(&Rectangle::new(
            [(l, t), (r, t + th)],
            MARKER_GREY.stroke_width(s as u32),
        ))
        .map_err(plot_err)?;
        let style = TextStyle::from(font(LABEL_PX)).pos(Pos::new(HPos::Center, VPos::Center));
        root.draw_text(&m.label, &style, ((l + r) / 2, t + th / 2))
            .map_err(plot_err)?;
    }

    // The legend, where it crosses the fewest curves.
    let labels: Vec<&str> = plot
        .curves
        .iter()
        .filter(|c| !c.label.is_empty())
        .map(|c| c.label.as_str())
        .collect();
    if !labels.is_empty() {
        let (margin, sample) = (8 * s, 44 * s);
        let px = LABEL_PX * s as f64;
        let text_w = labels
            .iter()
            .map(|l| layout(l, px).1.ceil() as i32)
            .max()
            .unwrap_or(0);
        // plotters' legend: rows 1.25 px apart, each px / 1.24 tall
        let size = (
            text_w + sample + 2 * margin,
            ((labels.len() - 1) as f64 * 1.25 * px + px / 1.24) as i32 + 2 * margin,
        );
        let at = legend_place(size, (x1 - x0, y1 - y0), 10 * s, &crossing);
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::Coordinate(at.0, at.1))
            .margin(margin)
            .legend_area_size(sample)
            .label_font(font(LABEL_PX))
            .background_style(WHITE.mix(0.9))
            .border_style(MARKER_GREY.stroke_width(s as u32))
            .draw()
            .map_err(plot_err)?;
    }

    // The frame: the pixels of the picture that hold the plotting area's edges, black over
    // plotters' axis lines (which lie on the same pixels).
    let (fl, ft, fr, fb) = ((x0 - 2) / s, (y0 - 2) / s, (x1 - 1) / s, (y1 - 1) / s);
    for (c0, r0, c1, r1) in [
        (fl, ft, fr, ft),
        (fl, fb, fr, fb),
        (fl, ft, fl, fb),
        (fr, ft, fr, fb),
    ] {
        let rect = [(c0 * s, r0 * s), (c1 * s + s, r1 * s + s)];
        root.draw(&Rectangle::new(rect, BLACK.filled()))
            .map_err(plot_err)?;
    }

    // Title and subtitle, centred over the plot.
    let cx = (x0 + x1) / 2;
    let centred = |px: f64| TextStyle::from(font(px)).pos(Pos::new(HPos::Center, VPos::Center));
    root.draw_text(&plot.title, &centred(TITLE_PX), (cx, 26 * s))
        .map_err(plot_err)?;
    if !plot.subtitle.is_empty() {
        let room = (fig_w - 24) as f64;
        let natural = layout(&plot.subtitle, LABEL_PX).1;
        let px = (LABEL_PX * (room / natural).min(1.0)).max(10.0);
        let style = centred(px).color(&RGBColor(0x30, 0x30, 0x30));
        root.draw_text(&plot.subtitle, &style, (fig_w * s / 2, 58 * s))
            .map_err(plot_err)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    fn test_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("depsim-plot-{}-{name}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    /// Width and height from the PNG signature and IHDR chunk.
    fn png_size(path: &Path) -> (u32, u32) {
        let b = std::fs::read(path).unwrap();
        assert!(b.len() > 33, "PNG too short");
        assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "not a PNG");
        assert_eq!(&b[12..16], b"IHDR");
        let be = |s: &[u8]| u32::from_be_bytes([s[0], s[1], s[2], s[3]]);
        (be(&b[16..20]), be(&b[20..24]))
    }

    type Arrows = Vec<([f64; 2], [f64; 2])>;

    /// Two electrodes on the left wall of a 1 mm box (like the paper's
    /// Figure 2): two opposite line charges just behind the wall.
    fn synthetic(lx: f64, lz: f64, n: usize) -> (Grid2, Grid2, Arrows, Overlay) {
        let charges = [
            ([-0.03 * lx, 0.7 * lz], 1.0),
            ([-0.03 * lx, 0.3 * lz], -1.0),
        ];
        let e_at = |x: f64, z: f64| -> [f64; 2] {
            let mut e = [0.0, 0.0];
            for (c, q) in charges {
                let (dx, dz) = (x - c[0], z - c[1]);
                let r2 = dx * dx + dz * dz;
                e[0] += 5.0 * q * dx / r2;
                e[1] += 5.0 * q * dz / r2;
            }
            e
        };
        let e2 = |x: f64, z: f64| {
            let e = e_at(x, z);
            e[0] * e[0] + e[1] * e[1]
        };
        let nz = (n as f64 * lz / lx).round() as usize;
        let xs: Vec<f64> = (0..n).map(|i| lx * i as f64 / (n - 1) as f64).collect();
        let zs: Vec<f64> = (0..nz).map(|i| lz * i as f64 / (nz - 1) as f64).collect();
        let mut log_e = Vec::new();
        let mut log_g = Vec::new();
        let h = 1e-3 * lx;
        let grad = |x: f64, z: f64| {
            [
                (e2(x + h, z) - e2(x - h, z)) / (2.0 * h),
                (e2(x, z + h) - e2(x, z - h)) / (2.0 * h),
            ]
        };
        for &z in &zs {
            for &x in &xs {
                let e = e_at(x, z);
                log_e.push(e[0].hypot(e[1]).log10());
                let g = grad(x, z);
                log_g.push(g[0].hypot(g[1]).log10());
            }
        }
        let mut arrows = Vec::new();
        let na = 18;
        for j in 0..na {
            for i in 0..na {
                let p = [
                    lx * (i as f64 + 0.5) / na as f64,
                    lz * (j as f64 + 0.5) / na as f64,
                ];
                let g = grad(p[0], p[1]);
                let m = g[0].hypot(g[1]);
                arrows.push((p, [g[0] / m, g[1] / m]));
            }
        }
        let overlay = Overlay {
            lx,
            lz,
            electrodes: vec![
                ElectrodeMark {
                    from: [0.0, 0.6 * lz],
                    to: [0.0, 0.8 * lz],
                    voltage: 518.0,
                },
                ElectrodeMark {
                    from: [0.0, 0.2 * lz],
                    to: [0.0, 0.4 * lz],
                    voltage: -518.0,
                },
            ],
            particles: vec![ParticleMark {
                center: [0.35 * lx, 0.62 * lz],
                radius: 0.05 * lx,
                arrow: Some([-1.0, 0.4]),
                fill: None,
            }],
        };
        (
            Grid2 {
                xs: xs.clone(),
                zs: zs.clone(),
                values: log_e,
            },
            Grid2 {
                xs,
                zs,
                values: log_g,
            },
            arrows,
            overlay,
        )
    }

    /// Where to keep example pictures: $DEPSIM_PLOT_EXAMPLES if set.
    fn keep(path: &Path) {
        if let Ok(dir) = std::env::var("DEPSIM_PLOT_EXAMPLES") {
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::copy(path, Path::new(&dir).join(path.file_name().unwrap())).unwrap();
        }
    }

    #[test]
    fn isolines_png_has_expected_size() {
        let dir = test_dir("iso");
        let (log_e, _, _, overlay) = synthetic(1e-3, 1e-3, 121);
        let path = dir.join("log_e.png");
        plot_isolines(
            &path,
            "log₁₀|E| on the mid-plane y = Ly/2",
            &log_e,
            "log₁₀ |E|  [V/m]",
            12,
            &overlay,
        )
        .unwrap();
        let size = png_size(&path);
        assert_eq!(size, figure_size(1e-3, 1e-3));
        assert_eq!(size, (900, 762));
        keep(&path);
        // only the picture, no temporary file
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn arrows_png_has_expected_size() {
        let dir = test_dir("arrows");
        let (_, log_g, arrows, overlay) = synthetic(1e-3, 1e-3, 121);
        let path = dir.join("grad_e2.png");
        plot_arrows(
            &path,
            "Direction of ∇|E|² on the mid-plane y = Ly/2",
            &log_g,
            "log₁₀ |∇|E|²|  [V²/m³]",
            &arrows,
            &overlay,
        )
        .unwrap();
        assert_eq!(png_size(&path), (900, 762));
        keep(&path);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn flat_box_and_raw_arrows() {
        // A 2 mm x 0.5 mm box, arrows proportional to the raw vectors, a NaN
        // hole in the field, a grounded electrode on the bottom wall.
        let dir = test_dir("flat");
        let (lx, lz) = (2e-3, 0.5e-3);
        let (mut log_e, _, mut arrows, mut overlay) = synthetic(lx, lz, 81);
        let nx = log_e.xs.len();
        for iz in 5..9 {
            for ix in 30..40 {
                log_e.values[iz * nx + ix] = f64::NAN;
            }
        }
        for (k, a) in arrows.iter_mut().enumerate() {
            a.1 = [
                a.1[0] * (1.0 + k as f64 % 5.0),
                a.1[1] * (1.0 + k as f64 % 5.0),
            ];
        }
        overlay.electrodes.push(ElectrodeMark {
            from: [0.8e-3, 0.0],
            to: [1.2e-3, 0.0],
            voltage: 0.0,
        });
        let p1 = dir.join("flat_iso.png");
        plot_isolines(&p1, "flat box", &log_e, "log10 |E| [V/m]", 6, &overlay).unwrap();
        let p2 = dir.join("flat_arrows.png");
        plot_arrows(
            &p2,
            "flat box, raw arrows",
            &log_e,
            "log10 |E| [V/m]",
            &arrows,
            &overlay,
        )
        .unwrap();
        let want = figure_size(lx, lz);
        assert_eq!(want.0, 900);
        assert!(want.1 < 762);
        assert_eq!(png_size(&p1), want);
        assert_eq!(png_size(&p2), want);
        keep(&p1);
        keep(&p2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A DEP cage (paper's Figure 5) in a tall 0.5 mm x 1 mm box: four
    /// electrodes in the middle of the walls, opposite ones at the same
    /// voltage; also exercises the tall-box layout.
    #[test]
    fn cage_in_tall_box() {
        let dir = test_dir("cage");
        let (lx, lz) = (0.5e-3, 1e-3);
        let charges = [
            ([-0.05 * lx, 0.5 * lz], 1.0),
            ([1.05 * lx, 0.5 * lz], 1.0),
            ([0.5 * lx, -0.05 * lz], -1.0),
            ([0.5 * lx, 1.05 * lz], -1.0),
        ];
        let phi = |x: f64, z: f64| -> f64 {
            charges
                .iter()
                .map(|(c, q)| -q * ((x - c[0]).powi(2) + (z - c[1]).powi(2)).ln())
                .sum::<f64>()
        };
        let h = 1e-7;
        let e = |x: f64, z: f64| {
            let ex = (phi(x + h, z) - phi(x - h, z)) / (2.0 * h);
            let ez = (phi(x, z + h) - phi(x, z - h)) / (2.0 * h);
            ex * ex + ez * ez
        };
        let (nx, nz) = (61, 121);
        let xs: Vec<f64> = (0..nx).map(|i| lx * (i as f64 + 0.5) / nx as f64).collect();
        let zs: Vec<f64> = (0..nz).map(|i| lz * (i as f64 + 0.5) / nz as f64).collect();
        let mut values = Vec::new();
        for &z in &zs {
            for &x in &xs {
                values.push(0.5 * e(x, z).log10() + 2.0);
            }
        }
        let g = 2e-6;
        let mut arrows = Vec::new();
        for j in 0..20 {
            for i in 0..10 {
                let p = [lx * (i as f64 + 0.5) / 10.0, lz * (j as f64 + 0.5) / 20.0];
                let v = [
                    e(p[0] + g, p[1]) - e(p[0] - g, p[1]),
                    e(p[0], p[1] + g) - e(p[0], p[1] - g),
                ];
                let m = v[0].hypot(v[1]);
                arrows.push((p, [v[0] / m, v[1] / m]));
            }
        }
        let el = |from: [f64; 2], to: [f64; 2], voltage: f64| ElectrodeMark { from, to, voltage };
        let overlay = Overlay {
            lx,
            lz,
            electrodes: vec![
                el([0.0, 0.35 * lz], [0.0, 0.65 * lz], 10.0),
                el([lx, 0.35 * lz], [lx, 0.65 * lz], 10.0),
                el([0.3 * lx, 0.0], [0.7 * lx, 0.0], -10.0),
                el([0.3 * lx, lz], [0.7 * lx, lz], -10.0),
            ],
            particles: vec![ParticleMark {
                center: [0.35 * lx, 0.4 * lz],
                radius: 0.05 * lz,
                arrow: None,
                fill: None,
            }],
        };
        let grid = Grid2 { xs, zs, values };
        let p1 = dir.join("cage_iso.png");
        plot_isolines(
            &p1,
            "DEP cage: log\u{2081}\u{2080}|E|",
            &grid,
            "log\u{2081}\u{2080} |E|  [V/m]",
            15,
            &overlay,
        )
        .unwrap();
        let p2 = dir.join("cage_arrows.png");
        plot_arrows(
            &p2,
            "DEP cage: \u{2207}|E|\u{b2} direction",
            &grid,
            "log\u{2081}\u{2080} |E|  [V/m]",
            &arrows,
            &overlay,
        )
        .unwrap();
        let want = figure_size(lx, lz);
        assert!(want.0 < 900);
        assert_eq!(png_size(&p1), want);
        assert_eq!(png_size(&p2), want);
        keep(&p1);
        keep(&p2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn rejects_bad_grid() {
        let dir = test_dir("bad");
        let (mut g, _, _, overlay) = synthetic(1e-3, 1e-3, 21);
        g.values.pop();
        let err = plot_isolines(&dir.join("x.png"), "t", &g, "b", 5, &overlay).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn marching_squares_finds_a_circle() {
        let n = 41;
        let xs: Vec<f64> = (0..n).map(|i| i as f64 / (n - 1) as f64).collect();
        let mut values = Vec::new();
        for &z in &xs {
            for &x in &xs {
                values.push(((x - 0.5f64).powi(2) + (z - 0.5f64).powi(2)).sqrt());
            }
        }
        let g = Grid2 {
            xs: xs.clone(),
            zs: xs,
            values,
        };
        let mut segs = Vec::new();
        marching_squares(&g, 0.3, &mut segs);
        assert!(segs.len() > 40);
        for s in &segs {
            for p in s {
                let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2)).sqrt();
                assert!((r - 0.3).abs() < 2e-3, "r = {r}");
            }
        }
        assert!((g.sample(0.5, 0.5) - 0.0).abs() < 1e-12);
        assert!(g.sample(2.0, 0.5).is_nan());
    }

    #[test]
    fn line_plot_png_has_expected_size_and_refuses_bad_ranges() {
        let dir = test_dir("lines");
        let xs: Vec<f64> = (0..200)
            .map(|i| 10f64.powf(2.0 + 8.0 * i as f64 / 199.0))
            .collect();
        // a Debye relaxation from 1 to -0.5 at 1 MHz
        let k = |f: f64| {
            let w = f / 1e6;
            (-0.5 + 1.5 / (1.0 + w * w), -1.5 * w / (1.0 + w * w))
        };
        let plot = LinePlot {
            title: "Debye relaxation".into(),
            subtitle: "K = -0.5 + 1.5 / (1 + j f / 1 MHz), a subtitle long enough that it has to be shrunk to fit the width of the picture".into(),
            x_label: "frequency f [Hz]".into(),
            y_label: "K".into(),
            x_range: [1e2, 1e10],
            y_range: [-0.75, 1.0],
            log_x: true,
            curves: vec![
                Curve {
                    label: "Re K".into(),
                    xs: xs.clone(),
                    ys: xs.iter().map(|&f| k(f).0).collect(),
                    colour: (0x1f, 0x4e, 0xd6),
                    width: 2.4,
                    dashed: false,
                },
                Curve {
                    label: "Im K".into(),
                    xs: xs.clone(),
                    ys: xs.iter().map(|&f| k(f).1).collect(),
                    colour: (0xd6, 0x6a, 0x1f),
                    width: 2.0,
                    dashed: true,
                },
            ],
            markers: vec![
                VMarker {
                    x: 1.414e6,
                    label: "1.41 MHz".into(),
                },
                VMarker {
                    x: 1.6e6,
                    label: "1.6 MHz".into(),
                },
            ],
        };
        let path = dir.join("lines.png");
        plot_lines(&path, &plot).unwrap();
        assert_eq!(png_size(&path), LINE_FIGURE_SIZE);
        keep(&path);
        let bad = LinePlot {
            x_range: [0.0, 1e10],
            ..plot.clone()
        };
        let err = plot_lines(&dir.join("bad.png"), &bad).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidInput);
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn log_axis_ticks_are_decades() {
        let (major, minor) = log_ticks(1e2, 1e10);
        let labels: Vec<String> = major.iter().map(|&v| log_label(v)).collect();
        assert_eq!(
            labels,
            ["10²", "10³", "10⁴", "10⁵", "10⁶", "10⁷", "10⁸", "10⁹", "10¹⁰"]
        );
        assert_eq!(minor.len(), 8 * 8);
        // less than two decades: 2 and 5 times them are labelled too
        let (major, minor) = log_ticks(150.0, 9e3);
        let labels: Vec<String> = major.iter().map(|&v| log_label(v)).collect();
        assert_eq!(labels, ["2×10²", "5×10²", "10³", "2×10³", "5×10³"]);
        assert_eq!(minor.len(), 12);
        assert_eq!(superscript(-12), "⁻¹²");
    }

    #[test]
    fn clipping_keeps_the_inside_and_breaks_at_gaps() {
        let r = [[0.0, 1.0], [0.0, 1.0]];
        assert_eq!(
            clip_segment((-1.0, 0.5), (0.5, 0.5), r),
            Some(((0.0, 0.5), (0.5, 0.5)))
        );
        assert_eq!(clip_segment((2.0, 2.0), (3.0, 0.5), r), None);
        // in, out through the top, back in, a gap, in again
        let pts = [
            (0.1, 0.5),
            (0.5, 2.0),
            (0.9, 0.5),
            (f64::NAN, 0.5),
            (0.2, 0.2),
            (0.3, 0.3),
        ];
        let parts = visible_parts(pts.into_iter(), r);
        assert_eq!(parts.len(), 3);
        assert_eq!(parts[0][0], (0.1, 0.5));
        assert!((parts[0][1].1 - 1.0).abs() < 1e-12);
        assert_eq!(parts[1].last(), Some(&(0.9, 0.5)));
        assert_eq!(parts[2], vec![(0.2, 0.2), (0.3, 0.3)]);
    }

    #[test]
    fn log_plot_shows_every_curve_and_its_legend() {
        let xs: Vec<f64> = (0..100)
            .map(|i| 10f64.powf(1.0 + 4.0 * i as f64 / 99.0))
            .collect();
        let colours = [(0xd6, 0x1f, 0x1f), (0x1f, 0xa0, 0x3c)];
        let curve = |k: usize, dashed| Curve {
            label: format!("curve {k}"),
            xs: xs.clone(),
            ys: xs
                .iter()
                .map(|x| x.log10() / 5.0 + 0.3 * k as f64)
                .collect(),
            colour: colours[k],
            width: 2.0,
            dashed,
        };
        let plot = LinePlot {
            title: "two curves".into(),
            subtitle: String::new(),
            x_label: "f [Hz]".into(),
            y_label: "y".into(),
            x_range: [10.0, 1e5],
            y_range: [0.0, 1.5],
            log_x: true,
            curves: vec![curve(0, false), curve(1, true)],
            markers: Vec::new(),
        };
        let (w, h) = LINE_FIGURE_SIZE;
        let px = render_lines(&plot).unwrap();
        assert_eq!(px.len(), (w * h * 3) as usize);
        let rows_with = |c: (u8, u8, u8)| -> Vec<usize> {
            let mut rows: Vec<usize> = px
                .chunks(3)
                .enumerate()
                .filter(|(_, p)| {
                    p.iter()
                        .zip([c.0, c.1, c.2])
                        .all(|(&a, b)| a.abs_diff(b) <= 8)
                })
                .map(|(k, _)| k / w as usize)
                .collect();
            rows.dedup();
            rows
        };
        for c in colours {
            let rows = rows_with(c);
            // the curve climbs across the plot, and its legend sample is drawn too
            assert!(rows.len() > 100, "{c:?}: {} rows", rows.len());
        }
        let dir = test_dir("log-legend");
        let path = dir.join("log.png");
        plot_lines(&path, &plot).unwrap();
        assert_eq!(png_size(&path), LINE_FIGURE_SIZE);
        keep(&path);
        // without labels there is no legend: fewer pixels of the curves' colours
        let bare = LinePlot {
            curves: plot
                .curves
                .iter()
                .map(|c| Curve {
                    label: String::new(),
                    ..c.clone()
                })
                .collect(),
            ..plot.clone()
        };
        let count = |px: &[u8], c: (u8, u8, u8)| {
            px.chunks(3)
                .filter(|p| p[0] == c.0 && p[1] == c.1 && p[2] == c.2)
                .count()
        };
        let bare_px = render_lines(&bare).unwrap();
        for c in colours {
            assert!(
                count(&px, c) > count(&bare_px, c),
                "{c:?}: no legend sample"
            );
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn labels() {
        assert_eq!(voltage_label(518.0), "+518 V");
        assert_eq!(voltage_label(-518.0), "-518 V");
        assert_eq!(voltage_label(0.0), "0 V");
        assert_eq!(voltage_label(2.5), "+2.5 V");
        assert_eq!(tick_label(0.30000000000000004, 0.1), "0.3");
        assert_eq!(tick_label(5.0, 0.5), "5");
        assert_eq!(tick_label(2e6, 5e5), "2e6");
        let (t, s) = nice_ticks(4.13, 6.87, 6);
        assert_eq!(s, 0.5);
        assert_eq!(t.first().copied(), Some(4.5));
    }
}
