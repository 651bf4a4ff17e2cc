//! Where each particle of a simulation ended up, in words a user reads in the summary and as
//! a typed value a program reads: at a wall (and the electrode edge there), at the centre of
//! the device's xz-plane, at rest elsewhere, still moving, or out through a through-flow's
//! outlet.

use crate::linalg::vec3::norm;
use crate::particles::RigidBody;
use crate::scenario::{Scenario, Wall};
use serde::Serialize;
use std::fmt;

/// Which end of an electrode's extent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// The lower end of the extent.
    Lower,
    /// The upper end of the extent.
    Upper,
}

/// The electrode edge nearest a particle at a wall.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EdgeNear {
    /// Index in the scenario's `electrodes`.
    pub electrode: usize,
    /// Which end of the electrode's extent the edge is.
    pub side: Side,
    /// The axis along which the edge bounds the electrode ("x", "y" or "z").
    pub axis: &'static str,
    /// Where the edge lies on that axis \[m\].
    pub at: f64,
}

/// Where a particle is at the end of a run.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Fate {
    /// Within two collision-barrier ranges of a wall; the electrode edge on that wall within
    /// two radii, if any.
    AtWall {
        /// The wall.
        wall: Wall,
        /// The nearest electrode edge on that wall, within two radii.
        edge: Option<EdgeNear>,
    },
    /// At rest within a tenth of the box of the centre of the xz-plane.
    AtCentre,
    /// At rest elsewhere (held beside another particle, for example), this far from the
    /// centre of the xz-plane \[m\].
    AtRest {
        /// Distance from the centre of the xz-plane \[m\].
        distance_from_centre: f64,
    },
    /// Still moving at the end of the run.
    StillMoving,
    /// Carried out of the box through a through-flow's outlet (its centre crossed the
    /// wall's plane) at `time`; it left the computation then.
    Left {
        /// The outlet wall.
        wall: Wall,
        /// Simulated time of the step after which the centre lay past the outlet \[s\].
        time: f64,
    },
}

impl fmt::Display for Fate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Fate::AtWall { wall, edge: None } => write!(f, "at wall {}", wall.name()),
            Fate::AtWall {
                wall,
                edge: Some(e),
            } => {
                let side = match e.side {
                    Side::Lower => "lower",
                    Side::Upper => "upper",
                };
                write!(
                    f,
                    "at wall {}, electrodes[{}] {side} {axis} edge ({axis} = {:e} m)",
                    wall.name(),
                    e.electrode,
                    e.at,
                    axis = e.axis
                )
            }
            Fate::AtCentre => f.write_str("at the centre (xz)"),
            Fate::AtRest {
                distance_from_centre: d,
            } => write!(f, "at rest, {d:.2e} m from the centre (xz)"),
            Fate::StillMoving => f.write_str("still moving"),
            Fate::Left { wall, time } => {
                write!(f, "left through {} at t = {time:.6e} s", wall.name())
            }
        }
    }
}

/// The speed against which [`fate`] calls a particle at rest: the larger of the fastest
/// particle's speed and the scenario's largest DEP velocity scale U* (`params`; zero without a
/// field). With the particles' own speeds alone a symmetric pair creeping together towards its
/// resting place (fig. 7a: 6 um/s, 0.6 % of U*, after 0.5 s) would never be at rest.
pub fn speed_scale(groups: &[crate::params::Groups], bodies: &[RigidBody]) -> f64 {
    let u_star = groups.iter().map(|g| g.u_star).fold(0.0, f64::max);
    bodies
        .iter()
        .map(|b| norm(b.velocity))
        .fold(u_star.max(1e-30), f64::max)
}

/// Whether a particle moving at `velocity` is at rest against [`speed_scale`]: slower than 5 %
/// of it.
pub fn at_rest(velocity: [f64; 3], speed_scale: f64) -> bool {
    norm(velocity) < 0.05 * speed_scale
}

/// Where particle `b` is: at a wall when within two barrier ranges `range` of it (and the
/// electrode edge there within two radii), at the centre or at rest elsewhere when slower than
/// 5 % of `speed_scale`, or still moving.
pub fn fate(sc: &Scenario, b: &RigidBody, range: f64, speed_scale: f64) -> Fate {
    let size = sc.domain.size;
    let mut best: Option<(f64, usize, bool)> = None;
    for k in 0..3 {
        for upper in [false, true] {
            let gap = if upper {
                size[k] - b.center[k] - b.radius
            } else {
                b.center[k] - b.radius
            };
            if gap < 2.0 * range && best.is_none_or(|(g, _, _)| gap < g) {
                best = Some((gap, k, upper));
            }
        }
    }
    if let Some((_, k, upper)) = best {
        let wall = Wall::ALL
            .iter()
            .copied()
            .find(|w| w.axis() == k && w.is_upper() == upper)
            .expect("six walls");
        // The nearest electrode edge on that wall.
        let mut edge: Option<(f64, EdgeNear)> = None;
        for (ei, e) in sc.electrodes.iter().enumerate() {
            if e.wall != wall {
                continue;
            }
            for t in wall.tangential_axes() {
                if e.extent[t][0] <= 0.0 && e.extent[t][1] >= size[t] {
                    continue; // full extent: no edge along this axis
                }
                for (side, x) in [(Side::Lower, e.extent[t][0]), (Side::Upper, e.extent[t][1])] {
                    let d = (b.center[t] - x).abs();
                    if edge.as_ref().is_none_or(|(dd, _)| d < *dd) {
                        let near = EdgeNear {
                            electrode: ei,
                            side,
                            axis: ["x", "y", "z"][t],
                            at: x,
                        };
                        edge = Some((d, near));
                    }
                }
            }
        }
        let edge = edge.filter(|(d, _)| *d < 2.0 * b.radius).map(|(_, e)| e);
        return Fate::AtWall { wall, edge };
    }
    let centre = [size[0] / 2.0, size[1] / 2.0, size[2] / 2.0];
    let d = norm([b.center[0] - centre[0], 0.0, b.center[2] - centre[2]]);
    if at_rest(b.velocity, speed_scale) {
        if d < 0.1 * size[0].min(size[2]) {
            return Fate::AtCentre;
        }
        // At rest elsewhere: e.g. held beside another particle (fig. 11's nDEP pair side by
        // side at the centre, figs. 6c/6d's chain on the mid-plane).
        return Fate::AtRest {
            distance_from_centre: d,
        };
    }
    Fate::StillMoving
}

/// What a device did with one population (`[[particles]] population`): of its particles, how
/// many are held at electrodes (at rest against a wall within two radii of an electrode edge
/// there), how many left through the outlet and how many are still in the channel (anywhere
/// else, moving past an electrode included).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct PopulationTally {
    /// The label ("" for particles without one).
    pub population: String,
    /// Its particles.
    pub particles: usize,
    /// Held at an electrode edge ([`Fate::AtWall`] with an edge, at rest).
    pub held_at_electrodes: usize,
    /// Carried out through the outlet ([`Fate::Left`]).
    pub left_through_outlet: usize,
    /// Anywhere else in the box.
    pub in_channel: usize,
}

impl fmt::Display for PopulationTally {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{}: {} particle{}, {} held at electrodes, {} left through the outlet, {} in the channel",
            if self.population.is_empty() {
                "(no population)"
            } else {
                &self.population
            },
            self.particles,
            if self.particles == 1 { "" } else { "s" },
            self.held_at_electrodes,
            self.left_through_outlet,
            self.in_channel
        )
    }
}

/// The tally of each population among `(population, fate, at rest)` triples (at rest as
/// [`at_rest`] says), in the order the populations first appear.
pub fn tally<'a>(
    items: impl IntoIterator<Item = (&'a str, &'a Fate, bool)>,
) -> Vec<PopulationTally> {
    let mut out: Vec<PopulationTally> = Vec::new();
    for (pop, fate, at_rest) in items {
        let i = match out.iter().position(|t| t.population == pop) {
            Some(i) => i,
            None => {
                out.push(PopulationTally {
                    population: pop.to_string(),
                    particles: 0,
                    held_at_electrodes: 0,
                    left_through_outlet: 0,
                    in_channel: 0,
                });
                out.len() - 1
            }
        };
        let t = &mut out[i];
        t.particles += 1;
        match fate {
            Fate::AtWall { edge: Some(_), .. } if at_rest => t.held_at_electrodes += 1,
            Fate::Left { .. } => t.left_through_outlet += 1,
            _ => t.in_channel += 1,
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tally_counts_each_population_by_fate() {
        let edge = EdgeNear {
            electrode: 1,
            side: Side::Upper,
            axis: "x",
            at: 1e-4,
        };
        let held = Fate::AtWall {
            wall: Wall::ZMinus,
            edge: Some(edge),
        };
        let floor = Fate::AtWall {
            wall: Wall::ZMinus,
            edge: None,
        };
        let left = Fate::Left {
            wall: Wall::XPlus,
            time: 0.5,
        };
        // The second "live" one passes the edge: not held.
        let items = [
            ("live", &held, true),
            ("dead", &left, false),
            ("live", &held, false),
            ("dead", &Fate::StillMoving, false),
            ("live", &floor, true),
            ("dead", &left, false),
            ("live", &held, true),
        ];
        let t = tally(items);
        assert_eq!(t.len(), 2);
        assert_eq!(
            (
                t[0].population.as_str(),
                t[0].particles,
                t[0].held_at_electrodes
            ),
            ("live", 4, 2)
        );
        assert_eq!((t[0].left_through_outlet, t[0].in_channel), (0, 2));
        assert_eq!(
            (
                t[1].population.as_str(),
                t[1].particles,
                t[1].held_at_electrodes
            ),
            ("dead", 3, 0)
        );
        assert_eq!((t[1].left_through_outlet, t[1].in_channel), (2, 1));
        assert_eq!(
            t[1].to_string(),
            "dead: 3 particles, 0 held at electrodes, 2 left through the outlet, 1 in the channel"
        );
    }

    #[test]
    fn fates_name_an_edge_the_centre_rest_or_motion() {
        let sc = Scenario::from_toml_str(include_str!("../../../scenarios/cage.toml")).unwrap();
        let (range, scale) = (3e-5, 1e-3);
        let mut b = RigidBody::new([0.5e-3, 0.25e-3, 0.5e-3], 0.05e-3, 1000.0);
        assert_eq!(
            fate(&sc, &b, range, scale).to_string(),
            "at the centre (xz)"
        );
        // fig. 11's pair: at rest side by side, 0.108 mm from the centre
        b.center = [0.6077e-3, 0.25e-3, 0.5e-3];
        b.radius = 0.1e-3;
        assert_eq!(
            fate(&sc, &b, range, scale).to_string(),
            "at rest, 1.08e-4 m from the centre (xz)"
        );
        b.velocity = [1e-4, 0.0, 0.0];
        assert_eq!(fate(&sc, &b, range, scale).to_string(), "still moving");
        // A symmetric pair creeping towards the centre at 0.6 % of U* (fig. 7a at 0.5 s): the
        // scale is U*, not the pair's own (equal) speed.
        let mut pair = [b.clone(), b.clone()];
        for (p, x) in pair.iter_mut().zip([0.4423e-3, 0.5577e-3]) {
            p.center = [x, 0.25e-3, 0.5014e-3];
            p.radius = 0.05e-3;
            p.velocity = [0.0, 0.0, -6.3e-6];
        }
        let groups = crate::params::groups(&sc).2;
        let u_star = groups[0].u_star;
        assert!(u_star > 1e-4, "{u_star}");
        assert_eq!(speed_scale(&groups, &pair), u_star);
        assert_eq!(
            fate(&sc, &pair[0], range, speed_scale(&groups, &pair)).to_string(),
            "at the centre (xz)"
        );
        // Without the U* scale it would be "still moving".
        assert_eq!(
            fate(&sc, &pair[0], range, 6.3e-6).to_string(),
            "still moving"
        );
        // against wall x- at the upper edge (z = 0.75 mm) of the electrode there
        b.center = [0.1e-3 + 1e-5, 0.25e-3, 0.749e-3];
        let f = fate(&sc, &b, range, scale);
        match &f {
            Fate::AtWall {
                wall: Wall::XMinus,
                edge: Some(e),
            } => assert_eq!(
                (e.electrode, e.side, e.axis, e.at),
                (0, Side::Upper, "z", 0.75e-3)
            ),
            other => panic!("{other:?}"),
        }
        let f = f.to_string();
        assert!(
            f.starts_with("at wall x-, electrodes[0] upper z edge"),
            "{f}"
        );
    }
}
