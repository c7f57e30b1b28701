//! The ideal track (docs/conventions.md section 2, thesis 2.2 and 5.2.3): the centre line from a
//! horizontal table (s_start, curvature, cant) and a vertical table (s_vertex,
//! transition radius, slope); position, heading, curvature, cant and roll, slope,
//! the track frame at any s, and the closest point on the centre line of any point.
//!
//! s is the horizontal arc length. Heading is the integral of curvature, which is
//! piecewise linear in s, so heading is piecewise quadratic and x, y are integrals of
//! its cosine and sine: evaluated by Gauss-Legendre quadrature over pieces of at most
//! `NODE_SPACING_M`, exact to rounding for these smooth integrands.

use crate::math;
use nalgebra::{Matrix3, Vector3};

/// One row of the horizontal table: the curvature and the cant at `s_m`. From there a
/// section begins whose curvature and cant run linearly to the next row's
/// (docs/conventions.md, section 2). A row of zero curvature carries cant only where a
/// curve's cant runs out beside it (the cant then raises that curve's outer rail).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HorizontalRow {
    pub s_m: f64,
    pub curvature_1_m: f64,
    pub cant_mm: f64,
}

/// One row of the vertical table: from `s_m` a section of constant `slope_rad`
/// begins, entered through a parabolic transition of radius `radius_m` (signed as the
/// slope change: sag > 0, crest < 0; 0 means a slope break).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VerticalRow {
    pub s_m: f64,
    pub radius_m: f64,
    pub slope_rad: f64,
}

impl HorizontalRow {
    /// Rows from (s_m, curvature_1_m, cant_mm), each value the one at its s.
    pub fn table(rows: &[(f64, f64, f64)]) -> Vec<HorizontalRow> {
        rows.iter()
            .map(|&(s_m, curvature_1_m, cant_mm)| HorizontalRow {
                s_m,
                curvature_1_m,
                cant_mm,
            })
            .collect()
    }

    /// Rows as the thesis's Tables 2.2, 2.4 and 2.5 print them. Each printed value is
    /// the one at its row, with one exception that the thesis's own example defines
    /// (Table 2.2 and its text: "a 10 m long constant curvature section and 0.001 m
    /// cant height, followed by a 10 m long transition"): a cant printed 0 on the row
    /// that ends a circular section, where the exit transition begins, means that the
    /// circle's cant holds to that row and the transition ramps it down from there.
    /// Read literally, that 0 would make the cant fall along the whole circle, against
    /// Table 5.1 (no twist on circular sections) and the measured mean of 0.5 deg in
    /// the first curve (thesis 2.4.2). A non-zero printed cant is always the value at
    /// its row: so the second curve of Table 2.5 has 0 at 59.473 m and 5.18 mm at
    /// 62.239 m.
    pub fn thesis_print(rows: &[(f64, f64, f64)]) -> Vec<HorizontalRow> {
        let mut table = HorizontalRow::table(rows);
        for i in 1..table.len() {
            let (before, row) = (table[i - 1], table[i]);
            let ends_circle = before.curvature_1_m != 0.0 && row.curvature_1_m == before.curvature_1_m;
            let ramps_out = table.get(i + 1).is_some_and(|next| next.curvature_1_m != row.curvature_1_m);
            if ends_circle && ramps_out && row.cant_mm == 0.0 {
                table[i].cant_mm = before.cant_mm;
            }
        }
        table
    }
}

impl VerticalRow {
    /// Rows from (s_m, radius_m, slope_rad), as the thesis's tables print them.
    pub fn table(rows: &[(f64, f64, f64)]) -> Vec<VerticalRow> {
        rows.iter()
            .map(|&(s_m, radius_m, slope_rad)| VerticalRow { s_m, radius_m, slope_rad })
            .collect()
    }
}

/// Table 2.5 of the thesis (optimised horizontal profile) as printed: s_m,
/// curvature_1_m, cant_mm. The second curve is a clothoid, a short circle of R 5.9 m
/// (59.473-62.239) and a clothoid.
pub const THESIS_TABLE_2_5: [(f64, f64, f64); 10] = [
    (0.0, 0.0, 0.0),
    (21.235, 0.0, 0.0),
    (22.593, -0.0419, 1.3),
    (47.732, -0.0419, 0.0),
    (54.990, 0.0, 0.0),
    (59.473, 0.169, 0.0),
    (62.239, 0.169, 5.18),
    (73.228, 0.0, 0.0),
    (75.397, 0.0, 0.0),
    (89.957, 0.0, 0.0),
];

/// Table 2.7 of the thesis (optimised vertical profile) as printed: s_m, radius_m,
/// slope_rad.
pub const THESIS_TABLE_2_7: [(f64, f64, f64); 8] = [
    (0.0, 0.0, 0.0),
    (20.9, 10.0, 0.00035),
    (36.1, 0.0, 0.0),
    (77.0, 10.4, 0.032),
    (81.7, -10.0, 0.0),
    (83.7, -10.5, -0.047),
    (86.9, 10.0, 0.0),
    (87.5, 0.0, 0.0),
];

/// Table 2.5 as the project reads it (docs/conventions.md, section 2): the printed rows
/// by the thesis's own format (`HorizontalRow::thesis_print`), with the second curve's
/// cant as the inclinometer measured it (2.4.2: a mean of 2.2 deg over s 60-75 m,
/// which no linear reading of the printed column gives: 1.04 deg). By Table 2.2's
/// format, and as in the first curve, the circle's cant belongs on the circle's first
/// row (printed one row late, at 62.239 m); it holds along the exit transition, as the
/// measured tilt does to 75 m, and runs out over the tangent to the row at 75.397 m, a
/// row that the plan alone never needs (two tangents in a row). That gives 2.21 deg
/// over 60-75 m and keeps every curvature row.
pub fn thesis_optimised_horizontal() -> Vec<HorizontalRow> {
    let mut rows = HorizontalRow::thesis_print(&THESIS_TABLE_2_5);
    apply_second_curve_cant_reading(&mut rows);
    rows
}

/// The second curve's cant as the inclinometer gives it (`thesis_optimised_horizontal`),
/// for Table 2.5 and for Table 2.4, which share its rows: the cant printed on the
/// circle's end row stands from the circle's first row (the row of the largest
/// curvature that the curve reaches first), holds to the end of the exit transition
/// (the next row of zero curvature) and runs out at the row after that.
pub fn apply_second_curve_cant_reading(rows: &mut [HorizontalRow]) {
    let Some(start) = rows.iter().position(|r| r.curvature_1_m > 0.0) else {
        return;
    };
    let Some(circle_end) = (start + 1..rows.len()).find(|&i| rows[i].curvature_1_m == rows[start].curvature_1_m && rows[i].cant_mm > 0.0)
    else {
        return;
    };
    let Some(exit_end) = (circle_end + 1..rows.len()).find(|&i| rows[i].curvature_1_m == 0.0) else {
        return;
    };
    if exit_end + 1 >= rows.len() || rows[exit_end + 1].curvature_1_m != 0.0 {
        return;
    }
    let cant = rows[circle_end].cant_mm;
    for row in &mut rows[start..=exit_end] {
        row.cant_mm = cant;
    }
    rows[exit_end + 1].cant_mm = 0.0;
}

pub fn thesis_optimised_vertical() -> Vec<VerticalRow> {
    VerticalRow::table(&THESIS_TABLE_2_7)
}

/// The inclinometer's mean cant over the two curves (thesis 2.4.2): from s, to s, and
/// the mean in degrees.
pub const INCLINOMETER_MEAN_CANT_DEG: [(f64, f64, f64); 2] = [(21.0, 50.0, 0.5), (60.0, 75.0, 2.2)];

impl Track {
    /// The mean cant angle |roll| (deg) over s from `from_m` to `to_m`, sampled every
    /// 5 mm: what the inclinometer's mean over that stretch reads of the ideal track.
    pub fn mean_cant_deg(&self, from_m: f64, to_m: f64) -> f64 {
        let n = ((to_m - from_m) / 0.005).ceil().max(1.0) as usize;
        (0..=n)
            .map(|i| self.roll(from_m + (to_m - from_m) * i as f64 / n as f64).abs().to_degrees())
            .sum::<f64>()
            / (n + 1) as f64
    }
}

/// Design gauge of the 1:10 track (thesis 2.1).
pub const DESIGN_GAUGE_M: f64 = 0.127;

const NODE_SPACING_M: f64 = 0.5;
const COARSE_SPACING_M: f64 = 0.25;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SectionKind {
    Tangent,
    Circular,
    Transition,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TrackError {
    #[error("horizontal table: at least two rows needed (a start and an end)")]
    TooFewRows,
    #[error("{table} table, row {row}: s = {s} m does not increase on the row before")]
    NotIncreasing { table: &'static str, row: usize, s: f64 },
    #[error("{table} table, row {row}: {message}")]
    BadRow { table: &'static str, row: usize, message: String },
}

#[derive(Debug, Clone, Copy)]
struct Section {
    s0: f64,
    length: f64,
    k0: f64,
    k1: f64,
    cant0_mm: f64,
    cant1_mm: f64,
    /// The side its cant raises: -1 the left rail (a right-hand curve), +1 the right
    /// one, 0 where it carries none.
    side: f64,
    kind: SectionKind,
}

impl Section {
    fn curvature(&self, u: f64) -> f64 {
        if self.length > 0.0 {
            self.k0 + (self.k1 - self.k0) * u / self.length
        } else {
            self.k0
        }
    }
    /// The plan's move from local abscissa u0 to u1 within one node piece, h0 the
    /// heading at the section start: Gauss-Legendre on the unit tangent.
    fn plan_offset(&self, h0: f64, u0: f64, u1: f64) -> (f64, f64) {
        gauss_legendre6(u0, u1, |u| {
            let (sin, cos) = math::sin_cos(h0 + self.heading_gain(u));
            (cos, sin)
        })
    }

    /// Heading change from the section start to local abscissa u.
    fn heading_gain(&self, u: f64) -> f64 {
        let dk = if self.length > 0.0 {
            (self.k1 - self.k0) / self.length
        } else {
            0.0
        };
        self.k0 * u + 0.5 * dk * u * u
    }
}

/// A point of the centre line in plan, and the sine and cosine of its heading.
#[derive(Debug, Clone, Copy)]
struct PlanPoint {
    x_m: f64,
    y_m: f64,
    sin: f64,
    cos: f64,
}

#[derive(Debug, Clone, Copy)]
struct Node {
    s: f64,
    section: usize,
    x: f64,
    y: f64,
    heading: f64,
}

#[derive(Debug, Clone, Copy)]
struct VerticalSection {
    s0: f64,
    z0: f64,
    slope_before: f64,
    slope_after: f64,
    transition_length: f64,
    radius: f64,
}

/// The closest point on the centre line of a point P, and P in the track frame there.
#[derive(Debug, Clone, Copy)]
pub struct Projection {
    pub s_m: f64,
    pub point: Vector3<f64>,
    /// (R_P - R_Q) in the track frame at Q: x along, y left, z up (Eq. 2.12-2.13).
    pub local: Vector3<f64>,
}

/// The ideal track: horizontal and vertical alignment, cant, and the frames built on them.
#[derive(Debug, Clone)]
pub struct Track {
    horizontal: Vec<HorizontalRow>,
    vertical: Vec<VerticalRow>,
    sections: Vec<Section>,
    nodes: Vec<Node>,
    profile: VerticalProfile,
    gauge_m: f64,
    /// Centre-line samples for projections without a hint, built on first use.
    coarse: std::sync::OnceLock<Vec<(f64, Vector3<f64>)>>,
}

// 10-point Gauss-Legendre on [-1, 1].
const GL_X: [f64; 5] = [
    0.148_874_338_981_631_2,
    0.433_395_394_129_247_2,
    0.679_409_568_299_024_4,
    0.865_063_366_688_984_5,
    0.973_906_528_517_171_7,
];
const GL_W: [f64; 5] = [
    0.295_524_224_714_752_9,
    0.269_266_719_309_996_4,
    0.219_086_362_515_982,
    0.149_451_349_150_580_6,
    0.066_671_344_308_688_1,
];

// 6-point Gauss-Legendre on [-1, 1]: exact to degree 11, enough within one node
// piece (heading changes there by at most 0.1 rad: error below 1e-12 m).
const GL6_X: [f64; 3] = [0.238_619_186_083_196_9, 0.661_209_386_466_264_5, 0.932_469_514_203_152];
const GL6_W: [f64; 3] = [0.467_913_934_572_691, 0.360_761_573_048_138_6, 0.171_324_492_379_170_3];

fn gauss_legendre6(a: f64, b: f64, f: impl Fn(f64) -> (f64, f64)) -> (f64, f64) {
    let half = 0.5 * (b - a);
    let mid = 0.5 * (a + b);
    let (mut sx, mut sy) = (0.0, 0.0);
    for (x, w) in GL6_X.iter().zip(GL6_W) {
        for sign in [-1.0, 1.0] {
            let (fx, fy) = f(mid + sign * half * x);
            sx += w * fx;
            sy += w * fy;
        }
    }
    (sx * half, sy * half)
}

fn gauss_legendre(a: f64, b: f64, f: impl Fn(f64) -> (f64, f64)) -> (f64, f64) {
    let half = 0.5 * (b - a);
    let mid = 0.5 * (a + b);
    let (mut sx, mut sy) = (0.0, 0.0);
    for (x, w) in GL_X.iter().zip(GL_W) {
        for sign in [-1.0, 1.0] {
            let (fx, fy) = f(mid + sign * half * x);
            sx += w * fx;
            sy += w * fy;
        }
    }
    (sx * half, sy * half)
}

impl Track {
    /// Builds the track. `gauge_m` sets the roll angle from the cant height.
    pub fn new(horizontal: &[HorizontalRow], vertical: &[VerticalRow], gauge_m: f64) -> Result<Track, TrackError> {
        if horizontal.len() < 2 {
            return Err(TrackError::TooFewRows);
        }
        check_rows("horizontal", horizontal.iter().map(|r| (r.s_m, [r.curvature_1_m, r.cant_mm])))?;
        check_vertical(vertical)?;
        if gauge_m.is_nan() || gauge_m <= 0.0 {
            return Err(TrackError::BadRow {
                table: "horizontal",
                row: 0,
                message: format!("gauge {gauge_m} m must be positive"),
            });
        }
        let kinds: Vec<SectionKind> = horizontal
            .windows(2)
            .map(|w| {
                let (k0, k1) = (w[0].curvature_1_m, w[1].curvature_1_m);
                if k0 == 0.0 && k1 == 0.0 {
                    SectionKind::Tangent
                } else if k0 == k1 {
                    SectionKind::Circular
                } else {
                    SectionKind::Transition
                }
            })
            .collect();
        for (i, row) in horizontal.iter().enumerate() {
            if row.cant_mm < 0.0 || row.cant_mm * 1e-3 >= gauge_m {
                return Err(TrackError::BadRow {
                    table: "horizontal",
                    row: i,
                    message: format!("cant must lie in [0, gauge): got {} mm", row.cant_mm),
                });
            }
        }
        let sides = cant_sides(horizontal)?;
        let sections: Vec<Section> = kinds
            .iter()
            .zip(horizontal.windows(2))
            .zip(sides)
            .map(|((&kind, w), side)| Section {
                s0: w[0].s_m,
                length: w[1].s_m - w[0].s_m,
                k0: w[0].curvature_1_m,
                k1: w[1].curvature_1_m,
                cant0_mm: w[0].cant_mm,
                cant1_mm: w[1].cant_mm,
                side,
                kind,
            })
            .collect();
        let mut nodes = Vec::new();
        let (mut x, mut y, mut heading) = (0.0, 0.0, 0.0);
        for (i, sec) in sections.iter().enumerate() {
            let pieces = (sec.length / NODE_SPACING_M).ceil().max(1.0) as usize;
            for p in 0..pieces {
                let u0 = sec.length * p as f64 / pieces as f64;
                let u1 = sec.length * (p + 1) as f64 / pieces as f64;
                nodes.push(Node {
                    s: sec.s0 + u0,
                    section: i,
                    x,
                    y,
                    heading,
                });
                let h0 = heading - sec.heading_gain(u0);
                let (dx, dy) = gauss_legendre(u0, u1, |u| {
                    let h = h0 + sec.heading_gain(u);
                    (math::cos(h), math::sin(h))
                });
                x += dx;
                y += dy;
                heading = h0 + sec.heading_gain(u1);
            }
        }
        let last = sections.len() - 1;
        nodes.push(Node {
            s: horizontal[last + 1].s_m,
            section: last,
            x,
            y,
            heading,
        });

        let profile = VerticalProfile {
            sections: vertical_sections(vertical)?,
        };

        Ok(Track {
            horizontal: horizontal.to_vec(),
            vertical: vertical.to_vec(),
            sections,
            nodes,
            profile,
            gauge_m,
            coarse: std::sync::OnceLock::new(),
        })
    }

    fn coarse(&self) -> &[(f64, Vector3<f64>)] {
        self.coarse.get_or_init(|| {
            let n = (self.length_m() / COARSE_SPACING_M).ceil() as usize;
            (0..=n)
                .map(|i| {
                    let s = self.s_start() + self.length_m() * i as f64 / n as f64;
                    (s, self.position(s))
                })
                .collect()
        })
    }

    /// The closest point in plan (x, y only) of a plan point: (s, signed lateral
    /// distance, > 0 left of the centre line). Newton on (P - C(s)) . t(s) = 0 with one
    /// heading evaluation per step; `hint` a nearby s.
    pub fn project_plan(&self, x: f64, y: f64, hint: Option<f64>) -> (f64, f64) {
        let guess = hint.unwrap_or_else(|| self.nearest_sample(|q| (q.x - x).powi(2) + (q.y - y).powi(2)));
        let along = |s: f64| {
            let PlanPoint {
                x_m: cx,
                y_m: cy,
                sin: sh,
                cos: ch,
                ..
            } = self.plan_point(s);
            let (dx, dy) = (x - cx, y - cy);
            let lateral = -dx * sh + dy * ch;
            let k = if s < self.s_start() || s > self.s_end() {
                0.0
            } else {
                self.curvature(s)
            };
            (dx * ch + dy * sh, -1.0 + lateral * k)
        };
        let (s, at_edge) = bracketed_newton(guess, 1e-10, along);
        if hint.is_some() && at_edge {
            return self.project_plan(x, y, None);
        }
        let at = self.plan_point(s);
        (s, -(x - at.x_m) * at.sin + (y - at.y_m) * at.cos)
    }

    /// s of the coarse centre-line sample nearest by `distance2`.
    fn nearest_sample(&self, distance2: impl Fn(&Vector3<f64>) -> f64) -> f64 {
        self.coarse()
            .iter()
            .min_by(|a, b| distance2(&a.1).total_cmp(&distance2(&b.1)))
            .map(|c| c.0)
            .unwrap_or(self.s_start())
    }

    pub fn horizontal(&self) -> &[HorizontalRow] {
        &self.horizontal
    }
    pub fn vertical(&self) -> &[VerticalRow] {
        &self.vertical
    }
    pub fn gauge_m(&self) -> f64 {
        self.gauge_m
    }
    pub fn s_start(&self) -> f64 {
        self.horizontal[0].s_m
    }
    pub fn s_end(&self) -> f64 {
        self.horizontal[self.horizontal.len() - 1].s_m
    }
    pub fn length_m(&self) -> f64 {
        self.s_end() - self.s_start()
    }

    fn section_index(&self, s: f64) -> usize {
        let i = self.sections.partition_point(|sec| sec.s0 <= s);
        i.saturating_sub(1).min(self.sections.len() - 1)
    }

    pub fn section_kind(&self, s: f64) -> SectionKind {
        self.sections[self.section_index(s)].kind
    }

    /// Horizontal curvature (1/m, > 0 turning left).
    pub fn curvature(&self, s: f64) -> f64 {
        let sec = &self.sections[self.section_index(s)];
        sec.curvature((s - sec.s0).clamp(0.0, sec.length))
    }

    /// Heading of the tangent from the global X axis (rad).
    pub fn heading(&self, s: f64) -> f64 {
        self.plan(s).2
    }

    /// (x, y, heading) of the centre line at s; beyond the ends the track is extended
    /// along its end tangents so that projections near the ends stay well defined.
    fn plan(&self, s: f64) -> (f64, f64, f64) {
        let (x, y, heading, _) = self.plan_and_free_direction(s);
        (x, y, heading)
    }

    /// The node piece s lies in (the first before the start).
    fn node_index(&self, s: f64) -> usize {
        self.nodes.partition_point(|n| n.s <= s).saturating_sub(1)
    }

    /// `plan`, with the sine and cosine of the heading: what a closest-point search
    /// needs at every Newton step.
    fn plan_point(&self, s: f64) -> PlanPoint {
        let (x_m, y_m, heading_rad, direction) = self.plan_and_free_direction(s);
        let (sin, cos) = direction.unwrap_or_else(|| math::sin_cos(heading_rad));
        PlanPoint { x_m, y_m, sin, cos }
    }

    /// `plan`, and (sin, cos) of the heading where they came with it: on a tangent, and
    /// beyond the ends, where the heading is one angle along the whole piece.
    fn plan_and_free_direction(&self, s: f64) -> (f64, f64, f64, Option<(f64, f64)>) {
        let first = &self.nodes[0];
        let last = &self.nodes[self.nodes.len() - 1];
        if s <= first.s || s >= last.s {
            let end = if s <= first.s { first } else { last };
            let d = s - end.s;
            let (sin, cos) = math::sin_cos(end.heading);
            return (end.x + d * cos, end.y + d * sin, end.heading, Some((sin, cos)));
        }
        let node = &self.nodes[self.node_index(s)];
        let sec = &self.sections[node.section];
        let u0 = node.s - sec.s0;
        let u1 = s - sec.s0;
        let h0 = node.heading - sec.heading_gain(u0);
        let heading = h0 + sec.heading_gain(u1);
        if sec.kind == SectionKind::Tangent {
            // a tangent (k0 = k1 = 0): its heading gain is +0 at every u (0 u is a signed zero, and
            // adding 0.5 dk u^2 = +0 makes it +0), so every quadrature node's angle has
            // the bits of `heading`: one sin_cos, and the same sum as taking six
            let (sin, cos) = math::sin_cos(heading);
            let (dx, dy) = gauss_legendre6(u0, u1, |_| (cos, sin));
            return (node.x + dx, node.y + dy, heading, Some((sin, cos)));
        }
        let (dx, dy) = sec.plan_offset(h0, u0, u1);
        (node.x + dx, node.y + dy, heading, None)
    }

    /// What the derivatives of the plan with respect to the horizontal table need,
    /// computed once per track (`PlanDerivatives::at` then costs a few plan
    /// evaluations per point).
    pub fn plan_derivatives(&self) -> PlanDerivatives<'_> {
        let mut before = Vec::with_capacity(self.nodes.len());
        let mut full = vec![([0.0; 2], [0.0; 2]); self.sections.len()];
        let mut sum = ([0.0; 2], [0.0; 2]);
        for (i, node) in self.nodes.iter().enumerate() {
            if i > 0 && self.nodes[i - 1].section != node.section {
                full[self.nodes[i - 1].section] = sum;
                sum = ([0.0; 2], [0.0; 2]);
            }
            before.push(sum);
            if let Some(next) = self.nodes.get(i + 1) {
                let piece = self.plan_moments(node.section, node.s, next.s);
                sum = (add2(sum.0, piece.0), add2(sum.1, piece.1));
            }
        }
        if let Some(last) = self.nodes.last() {
            full[last.section] = sum;
        }
        PlanDerivatives { track: self, before, full }
    }

    /// (int C ds, int (s - s0) C ds) over [a, b] inside section `section` (s0 its
    /// start), C the plan position: Gauss-Legendre on the plan, exact to rounding over
    /// one node piece.
    fn plan_moments(&self, section: usize, a: f64, b: f64) -> ([f64; 2], [f64; 2]) {
        let s0 = self.sections[section].s0;
        let half = 0.5 * (b - a);
        let mid = 0.5 * (a + b);
        let (mut m0, mut m1) = ([0.0; 2], [0.0; 2]);
        for (x, w) in GL6_X.iter().zip(GL6_W) {
            for sign in [-1.0, 1.0] {
                let s = mid + sign * half * x;
                let (cx, cy, _) = self.plan(s);
                let tau = s - s0;
                m0 = [m0[0] + w * cx, m0[1] + w * cy];
                m1 = [m1[0] + w * tau * cx, m1[1] + w * tau * cy];
            }
        }
        ([m0[0] * half, m0[1] * half], [m1[0] * half, m1[1] * half])
    }

    fn vsection(&self, s: f64) -> &VerticalSection {
        self.profile.section(s)
    }

    /// Elevation of the centre line (m).
    pub fn elevation(&self, s: f64) -> f64 {
        self.vsection(s).elevation(s)
    }

    /// Vertical slope dz/ds (> 0 ascending).
    pub fn slope(&self, s: f64) -> f64 {
        self.vsection(s).slope(s)
    }

    /// Vertical curvature d2z/ds2 (1/m).
    pub fn vertical_curvature(&self, s: f64) -> f64 {
        self.vsection(s).curvature(s)
    }

    /// Cant height (mm, >= 0, raising the outer rail).
    pub fn cant_mm(&self, s: f64) -> f64 {
        let sec = &self.sections[self.section_index(s)];
        let u = ((s - sec.s0) / sec.length).clamp(0.0, 1.0);
        sec.cant0_mm + (sec.cant1_mm - sec.cant0_mm) * u
    }

    /// Track roll angle (rad), positive lifting the left rail:
    /// phi = -sign(kappa) asin(h / d). On a transition the sign is that of the curve
    /// it leads into or out of, on a tangent that of the curve whose cant runs out there.
    pub fn roll(&self, s: f64) -> f64 {
        let sec = &self.sections[self.section_index(s)];
        let h = self.cant_mm(s) * 1e-3;
        if h == 0.0 || sec.side == 0.0 {
            0.0
        } else {
            -sec.side * math::asin(h / self.gauge_m)
        }
    }

    /// Centre-line point in the global frame.
    pub fn position(&self, s: f64) -> Vector3<f64> {
        let (x, y, _) = self.plan(s);
        Vector3::new(x, y, self.elevation(s))
    }

    /// Rotation from the track frame at s to the global frame: columns are the
    /// tangent, the lateral (left) and the normal (up) vectors.
    pub fn frame(&self, s: f64) -> Matrix3<f64> {
        frame_of(self.heading(s), self.slope(s), self.roll(s))
    }

    /// What `position`, `heading`, `slope` and `roll` give at s, from one evaluation of
    /// the plan (each of them integrates it afresh).
    pub fn placement(&self, s: f64) -> Placement {
        let (x, y, heading_rad) = self.plan(s);
        Placement {
            position: Vector3::new(x, y, self.elevation(s)),
            heading_rad,
            slope: self.slope(s),
            roll_rad: self.roll(s),
        }
    }

    /// R, dR/ds and d2R/ds2 of the centre line (s is the horizontal arc length), from
    /// one evaluation of the plan.
    fn position_and_derivatives(&self, s: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let PlanPoint { x_m, y_m, sin, cos } = self.plan_point(s);
        let k = if s < self.s_start() || s > self.s_end() {
            0.0
        } else {
            self.curvature(s)
        };
        let d1 = Vector3::new(cos, sin, self.slope(s));
        let d2 = Vector3::new(-sin * k, cos * k, self.vertical_curvature(s));
        (Vector3::new(x_m, y_m, self.elevation(s)), d1, d2)
    }

    /// The closest point Q on the centre line of P: (R_P - R_Q) . R'(s_Q) = 0, found by a
    /// coarse scan then safeguarded Newton. `hint` (a nearby s) skips the scan.
    pub fn project(&self, p: &Vector3<f64>, hint: Option<f64>) -> Projection {
        let guess = hint.unwrap_or_else(|| self.nearest_sample(|q| (q - p).norm_squared()));
        let along = |s: f64| {
            let (position, d1, d2) = self.position_and_derivatives(s);
            let r = p - position;
            (r.dot(&d1), -d1.norm_squared() + r.dot(&d2))
        };
        let (s, at_edge) = bracketed_newton(guess, 1e-13, along);
        // a hint too far off leaves the root outside its bracket: scan instead
        if hint.is_some() && at_edge {
            return self.project(p, None);
        }
        let point = self.position(s);
        let local = self.frame(s).transpose() * (p - point);
        Projection { s_m: s, point, local }
    }
}

/// The vertical sections of a vertical table (its rows checked by the caller).
fn vertical_sections(vertical: &[VerticalRow]) -> Result<Vec<VerticalSection>, TrackError> {
    let mut vsections = Vec::with_capacity(vertical.len());
    let mut z = 0.0;
    let mut slope_before = vertical[0].slope_rad;
    for (i, row) in vertical.iter().enumerate() {
        let change = row.slope_rad - slope_before;
        let length = if i == 0 || row.radius_m == 0.0 {
            0.0
        } else {
            (row.radius_m * change).abs()
        };
        if i > 0 && row.radius_m != 0.0 && change != 0.0 && row.radius_m.signum() != change.signum() {
            return Err(TrackError::BadRow {
                table: "vertical",
                row: i,
                message: format!(
                    "transition radius {} m has the opposite sign of the slope change {change:+}",
                    row.radius_m
                ),
            });
        }
        if let Some(next) = vertical.get(i + 1) {
            if row.s_m + length > next.s_m + 1e-12 {
                return Err(TrackError::BadRow {
                    table: "vertical",
                    row: i,
                    message: format!("transition of {length:.3} m overruns the next vertex at {} m", next.s_m),
                });
            }
        }
        let sec = VerticalSection {
            s0: row.s_m,
            z0: z,
            slope_before,
            slope_after: row.slope_rad,
            transition_length: length,
            radius: row.radius_m,
        };
        if let Some(next) = vertical.get(i + 1) {
            z = sec.elevation(next.s_m);
        }
        slope_before = row.slope_rad;
        vsections.push(sec);
    }
    Ok(vsections)
}

/// The elevation profile alone: what a fit of the vertical table evaluates many times
/// over a fixed plan, without building the plan again each time.
#[derive(Debug, Clone)]
pub struct VerticalProfile {
    sections: Vec<VerticalSection>,
}

impl VerticalProfile {
    pub fn new(vertical: &[VerticalRow]) -> Result<VerticalProfile, TrackError> {
        check_vertical(vertical)?;
        Ok(VerticalProfile {
            sections: vertical_sections(vertical)?,
        })
    }

    /// Elevation (m) at s, as `Track::elevation`.
    pub fn elevation(&self, s: f64) -> f64 {
        self.section(s).elevation(s)
    }

    fn section(&self, s: f64) -> &VerticalSection {
        let i = self.sections.partition_point(|v| v.s0 <= s).saturating_sub(1);
        &self.sections[i]
    }
}

fn check_vertical(vertical: &[VerticalRow]) -> Result<(), TrackError> {
    check_rows("vertical", vertical.iter().map(|r| (r.s_m, [r.radius_m, r.slope_rad])))?;
    if vertical.is_empty() {
        return Err(TrackError::BadRow {
            table: "vertical",
            row: 0,
            message: "no rows".into(),
        });
    }
    Ok(())
}

impl VerticalSection {
    /// Before the section (only before the track's first vertex) the slope it is
    /// entered with continues.
    fn elevation(&self, s: f64) -> f64 {
        let u = s - self.s0;
        let l = self.transition_length;
        if u <= 0.0 {
            self.z0 + self.slope_before * u
        } else if u <= l {
            self.z0 + self.slope_before * u + 0.5 * u * u / self.radius
        } else {
            let z_end = self.z0 + self.slope_before * l + if l > 0.0 { 0.5 * l * l / self.radius } else { 0.0 };
            z_end + self.slope_after * (u - l)
        }
    }
    fn slope(&self, s: f64) -> f64 {
        let u = s - self.s0;
        if u < 0.0 {
            self.slope_before
        } else if u < self.transition_length {
            self.slope_before + u / self.radius
        } else {
            self.slope_after
        }
    }
    fn curvature(&self, s: f64) -> f64 {
        let u = s - self.s0;
        if u >= 0.0 && u < self.transition_length {
            1.0 / self.radius
        } else {
            0.0
        }
    }
}

fn add2(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}

/// The plan centre line at one s and its derivatives with respect to every row of the
/// horizontal table, s held fixed.
#[derive(Debug, Clone)]
pub struct PlanAt {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_rad: f64,
    /// Per row: d(x, y)/d(row's s) and d(x, y)/d(row's curvature).
    pub rows: Vec<RowDerivative>,
}

#[derive(Debug, Clone, Copy, Default)]
pub struct RowDerivative {
    pub d_ds: [f64; 2],
    pub d_dcurvature: [f64; 2],
}

/// The derivatives of the plan centre line C(s) with respect to the horizontal table
/// (thesis 2.3.1's unknowns: each row's s and curvature), in closed form up to the
/// quadrature of C. A change dk(u) of the curvature at u turns all of the line beyond u
/// about C(u), so dC(s) = J int_0^s dk(u) (C(s) - C(u)) du, J the quarter turn to the
/// left. The curvature is linear between rows: d k/d k_j is row j's hat function phi_j,
/// and d k/d s_j = -k' phi_j (k' the section's curvature slope), both linear on each
/// section, so the integral needs only int C and int (u - s0) C over whole sections
/// (once per track) and over the part of the one section s ends in.
pub struct PlanDerivatives<'a> {
    track: &'a Track,
    /// Per node: the moments of its section from the section start to the node.
    before: Vec<([f64; 2], [f64; 2])>,
    /// Per section: its whole moments.
    full: Vec<([f64; 2], [f64; 2])>,
}

impl PlanDerivatives<'_> {
    pub fn at(&self, s: f64) -> PlanAt {
        let track = self.track;
        let (x, y, heading) = track.plan(s);
        let rows = track.horizontal.len();
        let mut out = PlanAt {
            x_m: x,
            y_m: y,
            heading_rad: heading,
            rows: vec![RowDerivative::default(); rows],
        };
        if s <= track.s_start() {
            return out;
        }
        // the sections s has passed whole, and the one it ends in (none past the end)
        let (whole, partial) = if s >= track.s_end() {
            (track.sections.len(), None)
        } else {
            let i = track.node_index(s);
            let node = &track.nodes[i];
            let piece = track.plan_moments(node.section, node.s, s);
            let b = self.before[i];
            let sec = &track.sections[node.section];
            (
                node.section,
                Some((node.section, s - sec.s0, (add2(b.0, piece.0), add2(b.1, piece.1)))),
            )
        };
        let passed = (0..whole).map(|m| (m, track.sections[m].length, self.full[m]));
        for (m, u, (m0, m1)) in passed.chain(partial) {
            let sec = &track.sections[m];
            let l = sec.length;
            let slope = if l > 0.0 { (sec.k1 - sec.k0) / l } else { 0.0 };
            // row m's hat falls over the section (1 - tau/L), row m + 1's rises (tau/L):
            // int phi du and int phi C du from the section start to u
            let falling = (u - u * u / (2.0 * l), [m0[0] - m1[0] / l, m0[1] - m1[1] / l]);
            let rising = (u * u / (2.0 * l), [m1[0] / l, m1[1] / l]);
            for (row, (a, b)) in [(m, falling), (m + 1, rising)] {
                // int phi (C(s) - C(u)) du, turned a quarter to the left
                let v = [a * x - b[0], a * y - b[1]];
                let turned = [-v[1], v[0]];
                let d = &mut out.rows[row];
                d.d_dcurvature = add2(d.d_dcurvature, turned);
                d.d_ds = add2(d.d_ds, [-slope * turned[0], -slope * turned[1]]);
            }
        }
        out
    }
}

/// The root of f(s) = 0 near `guess` for a closest-point condition f (decreasing
/// through its root, f > 0 before it), by Newton safeguarded with bisection inside
/// guess +- 1.5 coarse spacings. `f_and_slope` returns (f, df/ds). Stops when a step
/// is below `tolerance`; also says whether s ended on the bracket's edge (the root lies
/// outside it).
fn bracketed_newton(guess: f64, tolerance: f64, f_and_slope: impl Fn(f64) -> (f64, f64)) -> (f64, bool) {
    let (lo0, hi0) = (guess - COARSE_SPACING_M * 1.5, guess + COARSE_SPACING_M * 1.5);
    let (mut lo, mut hi) = (lo0, hi0);
    let mut s = guess;
    for _ in 0..60 {
        let (f, slope) = f_and_slope(s);
        if f > 0.0 {
            lo = s
        } else {
            hi = s
        }
        let mut next = if slope < 0.0 { s - f / slope } else { f64::NAN };
        // closed: a Newton step that lands on the root sits on the bracket end
        if !(next >= lo && next <= hi) {
            next = 0.5 * (lo + hi);
        }
        let step = (next - s).abs();
        s = next;
        if step < tolerance {
            break;
        }
    }
    (s, (s - lo0).abs() < 1e-9 || (s - hi0).abs() < 1e-9)
}

/// The side each section's cant raises (see `Section::side`): a curved section's own; a
/// tangent's that of the curve whose cant runs out across it, before or after. A
/// tangent that carries cant beside no curve, or a row whose cant the curves on both
/// sides would raise on opposite rails, is refused: the roll would have no side, or
/// would jump from one rail to the other.
fn cant_sides(rows: &[HorizontalRow]) -> Result<Vec<f64>, TrackError> {
    let n = rows.len() - 1;
    let side_of = |k: f64| {
        if k > 0.0 {
            1.0
        } else if k < 0.0 {
            -1.0
        } else {
            0.0
        }
    };
    let mut sides: Vec<f64> = rows.windows(2).map(|w| side_of(w[0].curvature_1_m + w[1].curvature_1_m)).collect();
    let carries = |i: usize| rows[i].cant_mm != 0.0 || rows[i + 1].cant_mm != 0.0;
    // a run-out inherits its side along the cant it carries: forwards from its start
    // row, then backwards from its end row
    for i in 1..n {
        if sides[i] == 0.0 && rows[i].cant_mm != 0.0 {
            sides[i] = sides[i - 1];
        }
    }
    for i in (0..n.saturating_sub(1)).rev() {
        if sides[i] == 0.0 && rows[i + 1].cant_mm != 0.0 {
            sides[i] = sides[i + 1];
        }
    }
    for i in 0..n {
        if carries(i) && sides[i] == 0.0 {
            let row = if rows[i].cant_mm != 0.0 { i } else { i + 1 };
            return Err(TrackError::BadRow {
                table: "horizontal",
                row,
                message: format!(
                    "cant {} mm on a straight beside no curve: a cant on a row of zero curvature must run out from a curve",
                    rows[row].cant_mm
                ),
            });
        }
        if i > 0 && rows[i].cant_mm != 0.0 && sides[i - 1] * sides[i] < 0.0 {
            return Err(TrackError::BadRow {
                table: "horizontal",
                row: i,
                message: format!(
                    "cant {} mm where the curve changes hand: the roll would change side there",
                    rows[i].cant_mm
                ),
            });
        }
    }
    for (i, side) in sides.iter_mut().enumerate() {
        if !carries(i) {
            *side = 0.0;
        }
    }
    Ok(sides)
}

fn check_rows(table: &'static str, rows: impl Iterator<Item = (f64, [f64; 2])>) -> Result<(), TrackError> {
    let mut prev = f64::NEG_INFINITY;
    for (row, (s, values)) in rows.enumerate() {
        if !s.is_finite() || values.iter().any(|v| !v.is_finite()) {
            return Err(TrackError::BadRow {
                table,
                row,
                message: "value is not finite".into(),
            });
        }
        if s <= prev {
            return Err(TrackError::NotIncreasing { table, row, s });
        }
        prev = s;
    }
    Ok(())
}

/// A track frame from its angles: A_t = R_z(heading) R_y(-atan(slope)) R_x(roll).
pub fn frame_of(heading_rad: f64, slope: f64, roll_rad: f64) -> Matrix3<f64> {
    rot_z(heading_rad) * rot_y(-math::atan(slope)) * rot_x(roll_rad)
}

/// The centre line at one s (`Track::placement`): its point in the global frame and
/// the angles of its frame.
#[derive(Debug, Clone, Copy)]
pub struct Placement {
    pub position: Vector3<f64>,
    pub heading_rad: f64,
    /// dz/ds.
    pub slope: f64,
    pub roll_rad: f64,
}

impl Placement {
    /// `Track::frame` at this s.
    pub fn frame(&self) -> Matrix3<f64> {
        frame_of(self.heading_rad, self.slope, self.roll_rad)
    }
}

pub fn rot_x(a: f64) -> Matrix3<f64> {
    rot_x_of(math::sin_cos(a))
}
/// `rot_x` from the angle's sine and cosine, for a caller that needs them too.
pub fn rot_x_of((s, c): (f64, f64)) -> Matrix3<f64> {
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}
pub fn rot_y(a: f64) -> Matrix3<f64> {
    let (s, c) = math::sin_cos(a);
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}
pub fn rot_z(a: f64) -> Matrix3<f64> {
    let (s, c) = math::sin_cos(a);
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tangent_plan_from_one_sin_cos_has_the_bits_of_the_six_node_quadrature() {
        let track = layout();
        let mut tangent_points = 0;
        for i in 0..=4000 {
            let s = -1.0 + 42.0 * i as f64 / 4000.0;
            let (x, y, heading, direction) = track.plan_and_free_direction(s);
            let Some((sin, cos)) = direction else { continue };
            assert_eq!(
                (sin.to_bits(), cos.to_bits()),
                (math::sin(heading).to_bits(), math::cos(heading).to_bits()),
                "s = {s}"
            );
            if s <= track.nodes[0].s || s >= track.nodes[track.nodes.len() - 1].s {
                continue;
            }
            tangent_points += 1;
            let node = &track.nodes[track.node_index(s)];
            let sec = &track.sections[node.section];
            assert_eq!(sec.kind, SectionKind::Tangent, "s = {s}");
            let h0 = node.heading - sec.heading_gain(node.s - sec.s0);
            let (dx, dy) = sec.plan_offset(h0, node.s - sec.s0, s - sec.s0);
            let general = (node.x + dx, node.y + dy, h0 + sec.heading_gain(s - sec.s0));
            assert_eq!(
                (x.to_bits(), y.to_bits(), heading.to_bits()),
                (general.0.to_bits(), general.1.to_bits(), general.2.to_bits()),
                "s = {s}"
            );
        }
        // both tangents, the one after the curve at a heading of 0.75 rad
        assert!(tangent_points > 1500, "{tangent_points} tangent points");
    }

    /// straight 10 m, clothoid 5 m to R 20 m (left), circle 10 m, clothoid 5 m back, straight.
    fn layout() -> Track {
        let k = 0.05;
        let h = [
            HorizontalRow {
                s_m: 0.0,
                curvature_1_m: 0.0,
                cant_mm: 0.0,
            },
            HorizontalRow {
                s_m: 10.0,
                curvature_1_m: 0.0,
                cant_mm: 0.0,
            },
            HorizontalRow {
                s_m: 15.0,
                curvature_1_m: k,
                cant_mm: 4.0,
            },
            HorizontalRow {
                s_m: 25.0,
                curvature_1_m: k,
                cant_mm: 4.0,
            },
            HorizontalRow {
                s_m: 30.0,
                curvature_1_m: 0.0,
                cant_mm: 0.0,
            },
            HorizontalRow {
                s_m: 40.0,
                curvature_1_m: 0.0,
                cant_mm: 0.0,
            },
        ];
        let v = [
            VerticalRow {
                s_m: 0.0,
                radius_m: 0.0,
                slope_rad: 0.0,
            },
            VerticalRow {
                s_m: 12.0,
                radius_m: 100.0,
                slope_rad: 0.01,
            },
            VerticalRow {
                s_m: 30.0,
                radius_m: -50.0,
                slope_rad: 0.0,
            },
        ];
        Track::new(&h, &v, DESIGN_GAUGE_M).unwrap()
    }

    /// Clothoid of length L from curvature 0 to k: x, y by series of the Fresnel integrals.
    fn clothoid_series(l: f64, k: f64, u: f64) -> (f64, f64) {
        // heading = a u^2 with a = k / (2 L)
        let a = k / (2.0 * l);
        let (mut x, mut y) = (0.0, 0.0);
        for n in 0..20 {
            let p = (4 * n + 1) as f64;
            let sign = if n % 2 == 0 { 1.0 } else { -1.0 };
            x += sign * a.powi(2 * n as i32) * math::powf(u, p) / (p * fact(2 * n));
            y += sign * a.powi(2 * n as i32 + 1) * math::powf(u, p + 2.0) / ((p + 2.0) * fact(2 * n + 1));
        }
        (x, y)
    }
    fn fact(n: usize) -> f64 {
        (1..=n).map(|i| i as f64).product()
    }

    #[test]
    fn straight_then_clothoid_then_circle_match_analytic_values() {
        let t = layout();
        let p = t.position(7.0);
        assert!((p.x - 7.0).abs() < 1e-12 && p.y.abs() < 1e-12);
        for u in [1.0, 2.5, 5.0] {
            let (x, y) = clothoid_series(5.0, 0.05, u);
            let p = t.position(10.0 + u);
            assert!((p.x - 10.0 - x).abs() < 1e-11, "x at u={u}: {} vs {}", p.x - 10.0, x);
            assert!((p.y - y).abs() < 1e-11, "y at u={u}");
            assert!((t.heading(10.0 + u) - 0.05 * u * u / 10.0).abs() < 1e-14);
        }
        // circle: centre at distance R left of the clothoid's end
        let r = 20.0;
        let e = t.position(15.0);
        let h = t.heading(15.0);
        let centre = Vector3::new(e.x - r * math::sin(h), e.y + r * math::cos(h), 0.0);
        for s in [16.0, 20.0, 25.0] {
            let p = t.position(s);
            let d = ((p.x - centre.x).powi(2) + (p.y - centre.y).powi(2)).sqrt();
            assert!((d - r).abs() < 1e-10, "radius at s={s}: {d}");
            assert!((t.heading(s) - (h + (s - 15.0) / r)).abs() < 1e-13);
        }
        // total heading change: two clothoids (k L / 2 each) and the circle (k L)
        assert!((t.heading(35.0) - (0.05 * 2.5 * 2.0 + 0.05 * 10.0)).abs() < 1e-13);
    }

    #[test]
    fn position_heading_and_curvature_are_continuous_at_every_joint() {
        let t = layout();
        for s in [10.0, 15.0, 25.0, 30.0, 12.0, 13.0, 30.5] {
            let e = 1e-9;
            assert!((t.position(s - e) - t.position(s + e)).norm() < 1e-8, "position at {s}");
            assert!((t.heading(s - e) - t.heading(s + e)).abs() < 1e-9, "heading at {s}");
            assert!((t.curvature(s - e) - t.curvature(s + e)).abs() < 1e-9, "curvature at {s}");
            assert!((t.slope(s - e) - t.slope(s + e)).abs() < 1e-9, "slope at {s}");
        }
        // the parabolic transition ends exactly at the new slope
        assert!((t.slope(12.0 + 1.0) - 0.01).abs() < 1e-15);
        assert!((t.slope(11.999) - 0.0).abs() < 1e-15);
        assert!((t.slope(30.0 + 0.25) - 0.005).abs() < 1e-12);
        assert!((t.elevation(20.0) - (0.5 * 0.01 + 0.01 * 7.0)).abs() < 1e-12);
    }

    #[test]
    fn cant_and_roll_follow_the_sign_convention() {
        let t = layout();
        assert_eq!(t.cant_mm(5.0), 0.0);
        assert!((t.cant_mm(12.5) - 2.0).abs() < 1e-12);
        assert_eq!(t.cant_mm(20.0), 4.0);
        // left-hand curve lifts the right rail: negative roll
        assert!(t.roll(20.0) < 0.0);
        assert!((t.roll(20.0) + math::asin(0.004 / DESIGN_GAUGE_M)).abs() < 1e-15);
        let thesis = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap();
        assert!(thesis.roll(30.0) > 0.0, "right-hand first curve lifts the left rail");
        assert!(thesis.roll(65.0) < 0.0);
        // Table 2.5's second curve: clothoid, a circle from 59.473 m to 62.239 m and a
        // clothoid back to 0 at 73.228 m; its cant (the inclinometer's reading) rises
        // along the entry clothoid to 5.18 mm, holds to 73.228 m and runs out over the
        // tangent to 75.397 m, still raising the curve's outer (right) rail
        assert_eq!(thesis.section_kind(57.0), SectionKind::Transition);
        assert_eq!(thesis.section_kind(60.0), SectionKind::Circular);
        assert!((thesis.curvature(60.0) - 0.169).abs() < 1e-15);
        assert!((thesis.cant_mm(54.99 + 0.5 * 4.483) - 2.59).abs() < 1e-9);
        assert!((thesis.cant_mm(59.473) - 5.18).abs() < 1e-9);
        assert!((thesis.cant_mm(70.0) - 5.18).abs() < 1e-9);
        assert!((thesis.cant_mm(73.228 + 0.5 * 2.169) - 2.59).abs() < 1e-9);
        assert_eq!(thesis.section_kind(74.0), SectionKind::Tangent);
        assert!(thesis.roll(74.0) < 0.0 && thesis.roll(76.0) == 0.0);
        // the first curve holds its 1.3 mm along the circle (Table 2.2's reading)
        assert!((thesis.cant_mm(35.0) - 1.3).abs() < 1e-12);
        assert!((thesis.cant_mm(47.7) - 1.3).abs() < 1e-12);
        assert!((thesis.cant_mm(47.732 + 0.5 * 7.258) - 0.65).abs() < 1e-9);
        assert_eq!(thesis.section_kind(30.0), SectionKind::Circular);
        assert_eq!(thesis.section_kind(50.0), SectionKind::Transition);
        assert_eq!(thesis.section_kind(10.0), SectionKind::Tangent);
    }

    #[test]
    fn frame_is_orthonormal_with_tangent_along_the_derivative() {
        let t = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap();
        for s in [1.0, 23.0, 50.0, 65.0, 78.0, 84.0] {
            let a = t.frame(s);
            assert!((a.transpose() * a - Matrix3::identity()).norm() < 1e-14);
            assert!((a.determinant() - 1.0).abs() < 1e-14);
            let d = (t.position(s + 1e-6) - t.position(s - 1e-6)) / 2e-6;
            assert!((a.column(0) - d.normalize()).norm() < 1e-8, "tangent at {s}");
        }
    }

    #[test]
    fn the_plan_s_table_derivatives_are_those_of_central_differences() {
        let track = layout();
        let rows = track.horizontal().to_vec();
        let vertical = track.vertical().to_vec();
        let derivatives = track.plan_derivatives();
        let plan_of = |rows: &[HorizontalRow], s: f64| {
            let p = Track::new(rows, &vertical, DESIGN_GAUGE_M).unwrap().position(s);
            [p.x, p.y]
        };
        let mut largest = 0.0f64;
        // before the start, on a straight, a clothoid, the circle, the last straight, past the end
        for s in [-2.0, 5.0, 12.5, 17.3, 24.9, 27.0, 36.0, 45.0] {
            let at = derivatives.at(s);
            let here = plan_of(&rows, s);
            assert!((at.x_m - here[0]).abs() < 1e-12 && (at.y_m - here[1]).abs() < 1e-12);
            assert!((at.heading_rad - track.heading(s)).abs() < 1e-15);
            for j in 0..rows.len() {
                for (h, by_s) in [(1e-5, true), (1e-6, false)] {
                    let moved = |sign: f64| {
                        let mut r = rows.clone();
                        if by_s {
                            r[j].s_m += sign * h;
                        } else {
                            r[j].curvature_1_m += sign * h;
                        }
                        plan_of(&r, s)
                    };
                    if by_s && (j == 0 || j == rows.len() - 1) {
                        continue; // the ends are not unknowns: s0 anchors the line
                    }
                    let (up, down) = (moved(1.0), moved(-1.0));
                    let want = [(up[0] - down[0]) / (2.0 * h), (up[1] - down[1]) / (2.0 * h)];
                    let got = if by_s { at.rows[j].d_ds } else { at.rows[j].d_dcurvature };
                    for c in 0..2 {
                        let error = (got[c] - want[c]).abs() / (1.0 + want[c].abs());
                        assert!(error < 1e-6, "s {s}, row {j}, by s {by_s}: {got:?} against {want:?}");
                        largest = largest.max(want[c].abs());
                    }
                }
            }
        }
        // the test means something: the line moves by metres per unit curvature
        assert!(largest > 10.0, "{largest}");
    }

    #[test]
    fn projection_round_trips_to_a_nanometre() {
        let t = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap();
        for i in 0..400 {
            let s = 0.1 + 89.8 * i as f64 / 399.0;
            let off = Vector3::new(0.0, 0.003 * ((i % 7) as f64 - 3.0), 0.002 * ((i % 5) as f64 - 2.0));
            let p = t.position(s) + t.frame(s) * off;
            let q = t.project(&p, None);
            assert!((q.s_m - s).abs() < 1e-9, "s {s} -> {}", q.s_m);
            assert!((q.local - off).norm() < 1e-9, "offset at {s}");
            let pp = t.position(s) + Vector3::new(-math::sin(t.heading(s)), math::cos(t.heading(s)), 0.0) * off.y;
            let (sp, lateral) = t.project_plan(pp.x, pp.y, Some(s + 0.1));
            assert!((sp - s).abs() < 1e-9 && (lateral - off.y).abs() < 1e-9, "plan projection at {s}");
        }
    }

    #[test]
    fn a_placement_is_what_position_heading_slope_roll_and_frame_give_one_by_one() {
        let t = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap();
        let bits = |m: &Matrix3<f64>| m.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        // beyond both ends too, where the plan extends the end tangents
        for i in 0..300 {
            let s = -1.0 + 92.0 * i as f64 / 299.0;
            let p = t.placement(s);
            assert_eq!(p.position, t.position(s), "position at {s}");
            assert_eq!(
                (p.heading_rad.to_bits(), p.slope.to_bits(), p.roll_rad.to_bits()),
                (t.heading(s).to_bits(), t.slope(s).to_bits(), t.roll(s).to_bits()),
                "angles at {s}"
            );
            assert_eq!(bits(&p.frame()), bits(&t.frame(s)), "frame at {s}");
        }
    }

    #[test]
    fn before_the_start_the_track_continues_straight_and_level() {
        let t = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap();
        assert_eq!(t.slope(-0.5), 0.0);
        assert_eq!(t.elevation(-0.5), 0.0);
        assert!((t.frame(-0.5) - Matrix3::identity()).norm() < 1e-15);
        // a point just behind the start projects onto the extension, not into a pitched frame
        let q = t.project(&Vector3::new(-0.2, 0.001, 0.0005), None);
        assert!(
            (q.s_m + 0.2).abs() < 1e-12 && (q.local - Vector3::new(0.0, 0.001, 0.0005)).norm() < 1e-12,
            "{q:?}"
        );
    }

    #[test]
    fn bad_tables_are_rejected_with_the_row() {
        let mut h = thesis_optimised_horizontal();
        h[3].s_m = 10.0;
        assert!(matches!(
            Track::new(&h, &thesis_optimised_vertical(), DESIGN_GAUGE_M),
            Err(TrackError::NotIncreasing { row: 3, .. })
        ));
        let mut v = thesis_optimised_vertical();
        v[3].radius_m = -10.4;
        assert!(matches!(
            Track::new(&thesis_optimised_horizontal(), &v, DESIGN_GAUGE_M),
            Err(TrackError::BadRow {
                table: "vertical",
                row: 3,
                ..
            })
        ));
        // cant on a straight that no curve's cant runs out across
        let mut canted_straight = thesis_optimised_horizontal();
        canted_straight[9].cant_mm = 1.0;
        let e = Track::new(&canted_straight, &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap_err();
        assert!(
            matches!(e, TrackError::BadRow { row: 9, .. }) && e.to_string().contains("beside no curve"),
            "{e}"
        );
        // cant where the right-hand curve meets the left-hand one
        let mut reversing = thesis_optimised_horizontal();
        reversing[4].cant_mm = 1.0;
        let e = Track::new(&reversing, &thesis_optimised_vertical(), DESIGN_GAUGE_M).unwrap_err();
        assert!(
            matches!(e, TrackError::BadRow { row: 4, .. }) && e.to_string().contains("changes hand"),
            "{e}"
        );
    }

    #[test]
    fn the_thesis_print_keeps_a_circle_s_cant_to_its_exit_transition() {
        let rows = HorizontalRow::thesis_print(&[
            (0.0, 0.0, 0.0),
            (10.0, 0.0, 0.0),
            (15.0, 0.1, 1.0),
            (25.0, 0.1, 0.0),
            (35.0, 0.0, 0.0),
            (45.0, 0.0, 0.0),
        ]);
        // Table 2.2: the circle 15-25 carries 1 mm throughout
        let cants: Vec<f64> = rows.iter().map(|r| r.cant_mm).collect();
        assert_eq!(cants, [0.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
        let t = thesis_optimised_horizontal();
        let cants: Vec<f64> = t.iter().map(|r| r.cant_mm).collect();
        assert_eq!(cants, [0.0, 0.0, 1.3, 1.3, 0.0, 5.18, 5.18, 5.18, 0.0, 0.0]);
        // every curvature row as printed
        for (row, printed) in t.iter().zip(THESIS_TABLE_2_5) {
            assert_eq!((row.s_m, row.curvature_1_m), (printed.0, printed.1));
        }
    }

    /// Thesis 2.4.2: the inclinometer's mean cant is 0.5 deg over s 21-50 m and 2.2 deg
    /// over s 60-75 m (on the measured 127.9 mm gauge); the project's reading of Table
    /// 2.5 meets both within 0.2 deg, where the literal linear reading gives 1.04 deg
    /// for the second.
    #[test]
    fn the_reading_of_table_2_5_meets_the_inclinometer_s_mean_cant() {
        let gauge = 0.1279;
        let read = Track::new(&thesis_optimised_horizontal(), &thesis_optimised_vertical(), gauge).unwrap();
        for (from, to, thesis) in INCLINOMETER_MEAN_CANT_DEG {
            let mean = read.mean_cant_deg(from, to);
            assert!((mean - thesis).abs() < 0.2, "s {from}-{to} m: {mean} deg against {thesis}");
        }
        assert!((read.mean_cant_deg(60.0, 75.0) - 2.21).abs() < 0.01);
        assert!((read.mean_cant_deg(21.0, 50.0) - 0.557).abs() < 0.01);
        let linear = Track::new(&HorizontalRow::thesis_print(&THESIS_TABLE_2_5), &thesis_optimised_vertical(), gauge).unwrap();
        assert!((linear.mean_cant_deg(60.0, 75.0) - 1.04).abs() < 0.02);
    }
}
