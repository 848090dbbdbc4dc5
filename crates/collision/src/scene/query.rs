//! The queries over the obstacles, dispatched once.
//!
//! `Scene::walk` visits every pair the rules of the scene call for, in one fixed order:
//! the non-adjacent part pairs first (exact and cheap), then per part the gantry, the
//! table and the part's patient group. A query is a `Visitor`: what it computes at each
//! kind of pair and whether the walk goes on.
//!
//! - `Hits` into an `Option` ([`Scene::check`]) stops at the first pair below the
//!   margin, testing the patient on the distance field's bounds first;
//! - `Hits` into a `Vec` ([`Scene::collisions`]) lists every pair below the margin with
//!   exact queries;
//! - `Nearest` ([`Scene::min_distance`]) keeps the nearest thing per part, every search
//!   capped by the best distance found so far;
//! - `Both` ([`Scene::gate_query`]) runs the first two of them in one walk: the nearest
//!   things and the first pair below the margin, as [`Scene::min_distance`] and
//!   [`Scene::check`] find them, with the needle's state from the same placement.

use super::bound::{MIN_LEN, Seg, Spans, num_gradient, seg_check, seg_min};
use super::{NeedleState, PatientGroup, Scene, arr};
use crate::math::{Vector3, closest_segment_segment};
use crate::robot::{Capsule, N_PARTS, PartId};
use kinematics::JointVector;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::ops::ControlFlow;

#[path = "near.rs"]
mod near;
pub use near::{NEAR_CAPACITY, NearPairs};

/// A static obstacle.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Obstacle {
    /// The CT gantry (bore wall and faces).
    Bore,
    /// The table.
    Table,
    /// A patient structure (index into [`Scene::structures`]).
    Structure(usize),
}

/// What a part collides with or is nearest to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Other {
    /// A static obstacle.
    Obstacle(Obstacle),
    /// Another robot part (self-collision).
    Part(PartId),
}

/// A robot part and what it touches or is nearest to: `Copy`, no allocation, cheap to
/// pass every cycle. Its text ("link 4 - skin") needs the scene for the structure names:
/// [`ContactPair::display`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ContactPair {
    /// The robot part.
    pub part: PartId,
    /// What it touches or is nearest to.
    pub other: Other,
}

impl ContactPair {
    /// The part's name.
    pub fn part_name(&self) -> &'static str {
        self.part.name()
    }

    /// The other's name in `scene` ("bore", "table", a structure's or a part's name).
    pub fn other_name<'s>(&self, scene: &'s Scene) -> &'s str {
        scene.name_of(self.other)
    }

    /// The pair as text, `"part - other"` (e.g. `link 4 - skin`), without allocating.
    pub fn display(self, scene: &Scene) -> PairDisplay<'_> {
        PairDisplay { pair: self, scene }
    }
}

/// [`ContactPair`] with the scene that names it; `Display` writes `"part - other"`.
#[derive(Clone, Copy)]
pub struct PairDisplay<'s> {
    pair: ContactPair,
    scene: &'s Scene,
}

impl fmt::Display for PairDisplay<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{} - {}",
            self.pair.part_name(),
            self.pair.other_name(self.scene)
        )
    }
}

/// A collision (or a clearance below the margin).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Collision {
    /// The robot part.
    pub part: PartId,
    /// What it hits.
    pub other: Other,
    /// The clearance (m) found: below the margin; 0 or negative when touching or inside
    /// (negative values are a depth estimate).
    pub distance: f64,
}

/// The nearest obstacle or part of one robot part.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PartDistance {
    /// The robot part.
    pub part: PartId,
    /// The nearest thing.
    pub other: Other,
    /// Clearance (m), negative when penetrating.
    pub distance: f64,
    /// Witness point on the part's surface (m, scene frame).
    pub on_part: [f64; 3],
    /// Witness point on the other (m, scene frame).
    pub on_other: [f64; 3],
}

impl Collision {
    /// The colliding pair.
    pub fn pair(&self) -> ContactPair {
        ContactPair {
            part: self.part,
            other: self.other,
        }
    }
}

impl PartDistance {
    /// The part and its nearest thing; `None` when nothing is in the scene for it
    /// (infinite distance).
    pub fn pair(&self) -> Option<ContactPair> {
        self.distance.is_finite().then_some(ContactPair {
            part: self.part,
            other: self.other,
        })
    }
}

/// Result of [`Scene::min_distance`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MinDistances {
    /// Per part (index = [`PartId::index`]).
    pub parts: [PartDistance; N_PARTS],
    /// The smallest of them.
    pub nearest: PartDistance,
}

/// Result of [`Scene::gate_query`]: what [`Scene::min_distance`], [`Scene::check`] and
/// [`Scene::needle_state`] give for the same configuration, from one placement and one
/// walk.
#[derive(Clone, Debug, PartialEq)]
pub struct GateAnswer {
    /// As [`Scene::min_distance`].
    pub distances: MinDistances,
    /// The first pair below the margin, as [`Scene::check`]'s `Err`; `None` when clear.
    pub hit: Option<Collision>,
    /// As [`Scene::needle_state`].
    pub needle: NeedleState,
}

/// Two non-adjacent parts at their closest axis points.
struct PartPair<'a> {
    a: PartId,
    b: PartId,
    ca: &'a Capsule,
    cb: &'a Capsule,
    pa: Vector3,
    pb: Vector3,
    /// Clearance (m), negative when overlapping.
    distance: f64,
}

/// What one query does at each kind of pair of [`Scene::walk`]; `Break` ends the walk.
trait Visitor {
    /// Two non-adjacent robot parts.
    fn part_pair(&mut self, pair: &PartPair<'_>) -> ControlFlow<()>;
    /// A part and an obstacle with an exact analytic signed distance `sdf`.
    fn analytic(
        &mut self,
        part: PartId,
        c: &Capsule,
        obstacle: Obstacle,
        sdf: &impl Fn(&Vector3) -> f64,
    ) -> ControlFlow<()>;
    /// A part and the patient structures it may not enter.
    fn patient(&mut self, part: PartId, c: &Capsule, group: &PatientGroup) -> ControlFlow<()>;
}

fn structure(s: usize) -> Other {
    Other::Obstacle(Obstacle::Structure(s))
}

/// The clearance (m) of a capsule below `margin` from an exact analytic obstacle, if any.
/// Refined to [`MIN_LEN`]; an undecided interval counts as touching at the margin.
fn analytic_contact(c: &Capsule, sdf: &impl Fn(&Vector3) -> f64, margin: f64) -> Option<f64> {
    match seg_check(sdf, sdf, c, c.radius + margin, MIN_LEN, &mut Spans::new()) {
        Seg::Clear => None,
        Seg::Hit(v) => Some(v - c.radius),
        Seg::Unsure => Some(margin),
    }
}

/// Where [`Hits`] puts the pairs below the margin, and whether the walk goes on.
trait Sink {
    /// Whether only the first pair is wanted ([`Scene::check`]): the patient is then
    /// first tested on the distance field's bounds.
    const FIRST: bool;
    /// Takes one pair.
    fn put(&mut self, c: Collision) -> ControlFlow<()>;
}

/// [`Scene::check`]: the first pair, then stop.
impl Sink for Option<Collision> {
    const FIRST: bool = true;
    fn put(&mut self, c: Collision) -> ControlFlow<()> {
        *self = Some(c);
        ControlFlow::Break(())
    }
}

/// [`Scene::collisions`]: every pair, exact for the patient.
impl Sink for Vec<Collision> {
    const FIRST: bool = false;
    fn put(&mut self, c: Collision) -> ControlFlow<()> {
        self.push(c);
        ControlFlow::Continue(())
    }
}

/// The pairs with a clearance below the margin ([`Scene::check`], [`Scene::collisions`]).
struct Hits<'s, S> {
    scene: &'s Scene,
    margin: f64,
    /// With [`Sink::FIRST`]: name the structure of a group whose bound proved the
    /// contact by exact queries.
    identify: bool,
    sink: S,
}

impl<S: Sink> Hits<'_, S> {
    fn put(&mut self, part: PartId, other: Other, distance: f64) -> ControlFlow<()> {
        self.sink.put(Collision {
            part,
            other,
            distance,
        })
    }
}

impl<S: Sink> Visitor for Hits<'_, S> {
    fn part_pair(&mut self, p: &PartPair<'_>) -> ControlFlow<()> {
        if p.distance < self.margin {
            return self.put(p.a, Other::Part(p.b), p.distance);
        }
        ControlFlow::Continue(())
    }

    fn analytic(
        &mut self,
        part: PartId,
        c: &Capsule,
        obstacle: Obstacle,
        sdf: &impl Fn(&Vector3) -> f64,
    ) -> ControlFlow<()> {
        match analytic_contact(c, sdf, self.margin) {
            Some(d) => self.put(part, Other::Obstacle(obstacle), d),
            None => ControlFlow::Continue(()),
        }
    }

    fn patient(&mut self, part: PartId, c: &Capsule, g: &PatientGroup) -> ControlFlow<()> {
        let first = g.ids[0];
        let mut bound_hit = None;
        let mut spans = Spans::new();
        if S::FIRST {
            let grid = &g.grid;
            let res = seg_check(
                &|p: &Vector3| grid.lower_bound(p),
                &|p: &Vector3| grid.upper_bound(p),
                c,
                c.radius + self.margin,
                0.5 * grid.delta(),
                &mut spans,
            );
            bound_hit = match res {
                Seg::Clear => return ControlFlow::Continue(()),
                Seg::Hit(v) => Some(v - c.radius),
                Seg::Unsure => None,
            };
            if let Some(d) = bound_hit
                && (!self.identify || g.ids.len() == 1)
            {
                return self.put(part, structure(first), d);
            }
        }
        // Undecided by the bounds: the exact test on the parts of the axis they left
        // open (every point below the threshold lies in one of them; a short piece has a
        // tight box, so the mesh search visits few triangles), else on the whole axis.
        let undecided = S::FIRST && bound_hit.is_none();
        for &s in &g.ids {
            let exact = |c: &Capsule| {
                self.scene
                    .exact_capsule_structure(c, s, self.margin + 1e-6)
                    .0
            };
            let d = if undecided {
                // A piece whose box, grown by the threshold, misses the structure's box
                // is farther than the threshold (and not inside it).
                let reach = c.radius + self.margin + 1e-6;
                let (lo, hi) = &self.scene.boxes[s];
                let d = spans
                    .iter()
                    .map(|(t0, t1)| Capsule {
                        a: c.at(t0),
                        b: c.at(t1),
                        radius: c.radius,
                    })
                    .filter(|p| {
                        (0..3).all(|k| {
                            p.a[k].min(p.b[k]) - reach <= hi[k]
                                && p.a[k].max(p.b[k]) + reach >= lo[k]
                        })
                    })
                    .map(|p| exact(&p))
                    .fold(f64::INFINITY, f64::min);
                // A contact is measured on the whole axis, so the clearance reported is
                // the one `collisions` reports (a piece's end may lie inside where the
                // axis's does not).
                if d < self.margin { exact(c) } else { d }
            } else {
                exact(c)
            };
            if d < self.margin {
                self.put(part, structure(s), d)?;
            }
        }
        match bound_hit {
            // The bound proves contact; f32 rounding in the exact query missed it.
            Some(d) => self.put(part, structure(first), d),
            None => ControlFlow::Continue(()),
        }
    }
}

/// Below this estimated clearance (m) of a part to the patient, [`Scene::min_distance`]
/// measures it exactly (the margins and safety distances are a few millimetres).
const REFINE_BELOW: f64 = 0.01;

/// [`Scene::min_distance`]: the nearest thing per part with witness points.
struct Nearest<'s> {
    scene: &'s Scene,
    /// Exact parry queries against the patient instead of the field's estimate.
    exact: bool,
    parts: [PartDistance; N_PARTS],
}

impl Nearest<'_> {
    /// The per-part results and the smallest of them.
    fn finish(self) -> MinDistances {
        let parts = self.parts;
        let nearest = *parts
            .iter()
            .min_by(|a, b| a.distance.total_cmp(&b.distance))
            .unwrap_or(&parts[0]);
        MinDistances { parts, nearest }
    }

    fn best(&self, part: PartId) -> f64 {
        self.parts[part.index()].distance
    }

    fn consider(&mut self, pd: PartDistance) {
        let slot = &mut self.parts[pd.part.index()];
        if pd.distance < slot.distance {
            *slot = pd;
        }
    }
}

/// The pair at a field minimum `v` at axis point `p` with outward unit normal `n` there.
fn field_pair(
    part: PartId,
    c: &Capsule,
    other: Other,
    v: f64,
    p: Vector3,
    n: Vector3,
) -> PartDistance {
    PartDistance {
        part,
        other,
        distance: v - c.radius,
        on_part: arr(&(p - n * c.radius)),
        on_other: arr(&(p - n * v)),
    }
}

impl Visitor for Nearest<'_> {
    fn part_pair(&mut self, p: &PartPair<'_>) -> ControlFlow<()> {
        let dir = (p.pb - p.pa).try_normalize(1e-15).unwrap_or(Vector3::x());
        let (wa, wb) = (
            arr(&(p.pa + dir * p.ca.radius)),
            arr(&(p.pb - dir * p.cb.radius)),
        );
        self.consider(PartDistance {
            part: p.a,
            other: Other::Part(p.b),
            distance: p.distance,
            on_part: wa,
            on_other: wb,
        });
        self.consider(PartDistance {
            part: p.b,
            other: Other::Part(p.a),
            distance: p.distance,
            on_part: wb,
            on_other: wa,
        });
        ControlFlow::Continue(())
    }

    fn analytic(
        &mut self,
        part: PartId,
        c: &Capsule,
        obstacle: Obstacle,
        sdf: &impl Fn(&Vector3) -> f64,
    ) -> ControlFlow<()> {
        let (v, t) = seg_min(sdf, 1.0, c, 1e-4, self.best(part) + c.radius);
        if v - c.radius < self.best(part) {
            let p = c.at(t);
            let n = num_gradient(sdf, &p, 1e-5);
            self.consider(field_pair(part, c, Other::Obstacle(obstacle), v, p, n));
        }
        ControlFlow::Continue(())
    }

    fn patient(&mut self, part: PartId, c: &Capsule, g: &PatientGroup) -> ControlFlow<()> {
        if self.exact {
            for &s in &g.ids {
                let pd = self.exact_pair(part, c, s, 1.0);
                self.consider(pd);
            }
            return ControlFlow::Continue(());
        }
        let grid = &g.grid;
        let f = |p: &Vector3| grid.estimate(p);
        // The estimate may be above the clearance by up to a quarter step (more at a
        // thin structure's edge): search a step beyond the best so far.
        let slack = grid.step();
        let (v, t) = seg_min(
            &f,
            3f64.sqrt(),
            c,
            0.25 * grid.step(),
            self.best(part) + c.radius + slack,
        );
        let estimate = v - c.radius;
        // Near the patient the clearance is measured exactly (as `collisions` measures
        // it), when it is within a step of the estimate.
        let exact = (estimate < REFINE_BELOW && estimate < self.best(part) + slack)
            .then(|| {
                g.ids
                    .iter()
                    .map(|&s| self.exact_pair(part, c, s, estimate + slack))
                    .min_by(|a, b| a.distance.total_cmp(&b.distance))
            })
            .flatten()
            .filter(|pd| pd.distance.is_finite());
        if let Some(pd) = exact
            && pd.distance >= 0.0
        {
            self.consider(pd);
            return ControlFlow::Continue(());
        }
        let p = c.at(t);
        // Which structure of the group: the one whose bounding box is nearest.
        let s = if g.ids.len() == 1 {
            g.ids[0]
        } else {
            *g.ids
                .iter()
                .min_by(|&&a, &&b| {
                    self.scene
                        .box_dist(a, &p)
                        .total_cmp(&self.scene.box_dist(b, &p))
                })
                .unwrap_or(&g.ids[0])
        };
        let n = grid.gradient(&p);
        let mut pd = field_pair(part, c, structure(s), v, p, n);
        if let Some(e) = exact {
            // Penetrating: the field's witness direction, the smaller of the two depths.
            pd.other = e.other;
            pd.distance = pd.distance.min(e.distance);
        }
        self.consider(pd);
        ControlFlow::Continue(())
    }
}

impl Nearest<'_> {
    /// The exact clearance of `part` to structure `s` with witness points (infinite
    /// beyond `max_dist`, m).
    fn exact_pair(&self, part: PartId, c: &Capsule, s: usize, max_dist: f64) -> PartDistance {
        let (d, p1, p2) = self.scene.exact_capsule_structure(c, s, max_dist);
        PartDistance {
            part,
            other: structure(s),
            distance: d,
            on_part: arr(&p1),
            on_other: arr(&p2),
        }
    }
}

/// [`Scene::gate_query`]: [`Hits`] into an `Option` until the first pair below the
/// margin, and [`Nearest`] over every pair, in one walk (which never stops early).
struct Both<'s> {
    hits: Hits<'s, Option<Collision>>,
    nearest: Nearest<'s>,
}

impl Visitor for Both<'_> {
    fn part_pair(&mut self, p: &PartPair<'_>) -> ControlFlow<()> {
        if self.hits.sink.is_none() {
            let _ = self.hits.part_pair(p);
        }
        self.nearest.part_pair(p)
    }

    fn analytic(
        &mut self,
        part: PartId,
        c: &Capsule,
        obstacle: Obstacle,
        sdf: &impl Fn(&Vector3) -> f64,
    ) -> ControlFlow<()> {
        if self.hits.sink.is_none() {
            let _ = self.hits.analytic(part, c, obstacle, sdf);
        }
        self.nearest.analytic(part, c, obstacle, sdf)
    }

    fn patient(&mut self, part: PartId, c: &Capsule, g: &PatientGroup) -> ControlFlow<()> {
        if self.hits.sink.is_none() {
            let _ = self.hits.patient(part, c, g);
        }
        self.nearest.patient(part, c, g)
    }
}

impl Scene {
    /// Visits every pair of the rules in their fixed order (see the module).
    fn walk(&self, caps: &[Capsule; N_PARTS], v: &mut impl Visitor) -> ControlFlow<()> {
        for &(a, b) in &self.pairs {
            let (ca, cb) = (&caps[a.index()], &caps[b.index()]);
            let (s, t) = closest_segment_segment(&ca.a, &ca.b, &cb.a, &cb.b);
            let (pa, pb) = (ca.at(s), cb.at(t));
            let distance = (pa - pb).norm() - ca.radius - cb.radius;
            v.part_pair(&PartPair {
                a,
                b,
                ca,
                cb,
                pa,
                pb,
                distance,
            })?;
        }
        for part in PartId::ALL {
            let c = &caps[part.index()];
            if self.cfg.bore.enabled {
                v.analytic(part, c, Obstacle::Bore, &|p: &Vector3| self.bore_sdf(p))?;
            }
            if self.cfg.table.enabled {
                v.analytic(part, c, Obstacle::Table, &|p: &Vector3| self.table_sdf(p))?;
            }
            if let Some(g) = self.group(part) {
                v.patient(part, c, g)?;
            }
        }
        ControlFlow::Continue(())
    }

    /// Boolean check with a safety margin (m) of a whole configuration: every part
    /// against the bore, the table, the patient (by the rules of the scene) and every
    /// non-adjacent part. `Err` names the first pair found with a clearance below
    /// `margin`. Joint limits are not checked here (see `RobotModel::within_limits`).
    pub fn check(&self, q: &JointVector, margin: f64) -> Result<(), Collision> {
        let (caps, _) = self.place(q);
        self.check_placed(&caps, margin)
    }

    /// [`Scene::check`] for already placed capsules.
    pub fn check_placed(&self, caps: &[Capsule; N_PARTS], margin: f64) -> Result<(), Collision> {
        self.first_hit(caps, margin, true)
    }

    /// Like [`Scene::check_placed`], but a patient collision proven by the distance
    /// field's upper bound is not attributed to a single structure of its group by an
    /// exact query (`other` names the group's first structure). Same free/colliding
    /// answer as [`Scene::check_placed`]; used by the workspace analysis.
    pub fn check_placed_fast(
        &self,
        caps: &[Capsule; N_PARTS],
        margin: f64,
    ) -> Result<(), Collision> {
        self.first_hit(caps, margin, false)
    }

    fn first_hit(
        &self,
        caps: &[Capsule; N_PARTS],
        margin: f64,
        identify: bool,
    ) -> Result<(), Collision> {
        let mut v = self.hits(margin, identify);
        let _ = self.walk(caps, &mut v);
        v.sink.map_or(Ok(()), Err)
    }

    fn hits(&self, margin: f64, identify: bool) -> Hits<'_, Option<Collision>> {
        Hits {
            scene: self,
            margin: margin.max(0.0),
            identify,
            sink: None,
        }
    }

    /// The three answers the teleoperation gate needs for one configuration, from one
    /// placement and one walk over the obstacles: the nearest things
    /// ([`Scene::min_distance`]), the first pair below `margin` ([`Scene::check`]) and
    /// the needle's state ([`Scene::needle_state`]); each is what its own query gives.
    pub fn gate_query(&self, q: &JointVector, margin: f64) -> GateAnswer {
        let (caps, tip) = self.place(q);
        let mut v = Both {
            hits: self.hits(margin, true),
            nearest: self.nearest_visitor(false),
        };
        let _ = self.walk(&caps, &mut v);
        GateAnswer {
            distances: v.nearest.finish(),
            hit: v.hits.sink,
            needle: self.needle_state_at(&tip),
        }
    }

    /// Every colliding pair (clearance below `margin`), for reports; slower than
    /// [`Scene::check`], which stops at the first.
    pub fn collisions(&self, q: &JointVector, margin: f64) -> Vec<Collision> {
        let (caps, _) = self.place(q);
        self.collisions_placed(&caps, margin)
    }

    /// [`Scene::collisions`] for already placed capsules (exact queries for every pair).
    pub fn collisions_placed(&self, caps: &[Capsule; N_PARTS], margin: f64) -> Vec<Collision> {
        let mut v = Hits {
            scene: self,
            margin,
            identify: true,
            sink: Vec::new(),
        };
        let _ = self.walk(caps, &mut v);
        v.sink
    }

    /// Minimum distance per part with witness points (for velocity scaling): the patient
    /// from its distance field, measured exactly ([`Scene::exact_capsule_structure`],
    /// what [`Scene::collisions`] measures) where the field puts a part within 10 mm
    /// and the exact clearance is within a grid step of it (a penetrating part keeps
    /// the field's witness direction with the deeper of the two values); farther, the
    /// grid's estimate ([`crate::SdfGrid::estimate`]). Bore, table and self: exact to
    /// 0.1 mm.
    pub fn min_distance(&self, q: &JointVector) -> MinDistances {
        self.nearest(q, false)
    }

    /// Like [`Scene::min_distance`] but with exact parry queries against the patient
    /// meshes (slower: tens to hundreds of microseconds).
    pub fn min_distance_exact(&self, q: &JointVector) -> MinDistances {
        self.nearest(q, true)
    }

    fn nearest(&self, q: &JointVector, exact: bool) -> MinDistances {
        let (caps, _) = self.place(q);
        let mut v = self.nearest_visitor(exact);
        let _ = self.walk(&caps, &mut v);
        v.finish()
    }

    fn nearest_visitor(&self, exact: bool) -> Nearest<'_> {
        Nearest {
            scene: self,
            exact,
            parts: core::array::from_fn(|i| PartDistance {
                part: PartId::ALL[i],
                other: Other::Obstacle(Obstacle::Bore),
                distance: f64::INFINITY,
                on_part: [0.0; 3],
                on_other: [0.0; 3],
            }),
        }
    }
}
