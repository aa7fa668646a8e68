//! Local paths between roadmap nodes: straight lines in configuration space (rotations along
//! the shorter arc), checked so that every configuration on an accepted edge is either
//! certified collision-free by the clearance field, or lies within `edge_resolution` mm of arm
//! motion of a configuration that was checked and found free.
//!
//! `D(qa, qb)` bounds how far any centerline point (at a fixed arc length) moves along the
//! path, plus how far the arm's end extends: the smaller of the first-order bound
//! `sum_j B_j |dq_j|` (per-joint constants `B_j`, a speed bound constant along the path) and,
//! when the path stays on one branch of the segment-length formula, a second-order bound: the
//! measured largest difference of the two ends' points plus the integral of a bound on the
//! interpolation remainder's speed, `M2 (t^2 + (1 - t)^2) / 2` at `t` for `M2` a bound on the
//! second derivative of any point along the path (`docs/MODEL.md`, "Local paths", has the
//! derivations). Where that remainder dominates, the edge is first halved at its middle
//! configuration (checked), recursively, since a piece's remainder shrinks with its square
//! (at most [`MAX_SPLIT_DEPTH`] levels). Each piece is divided into `n = ceil(D /
//! resolution)` steps of equal bounded motion (equal in `t` under the first-order bound,
//! denser towards the ends under the second-order one: [`Grade`]); a long piece first checks eight
//! anchor steps spread along it (a colliding edge is then usually rejected early); then each
//! gap is bisected: a sub-interval whose two end configurations both have clearance at least
//! `r_max + 2 half_diagonal + D_sub / 2` at every sample point is certified free (any
//! configuration between them lies within `D_sub / 2` of one of them), otherwise its midpoint
//! is collision-checked with the full rule and both halves recurse, down to single steps.
//! When the *body* (the samples that are never within tip contact of the tip anywhere on the
//! piece) is clear by `r_max + 2 half_diagonal + D / 2` at both ends, it is certified for the
//! whole piece and the midpoints only check the tip region.

use dexopt_common::collision::{ClearanceGrid, CollisionRule};
use dexopt_common::kinematics::{ArmKinematics, ArmShape, SegmentLengths};
use dexopt_common::robot::{Config, wrap_angle};
use nalgebra::Vector3;

/// The local-path checker of one arm under one design.
#[derive(Clone, Copy, Debug)]
pub struct EdgeChecker {
    design: dexopt_common::robot::Design,
    insertion_max: f64,
    pub resolution: f64,
    /// `r_max + 2 half_diagonal` of the certification test by EDT (without skip fields).
    cert_radius: f64,
    /// The largest tube radius, which the certificates require everywhere.
    r_max: f64,
}

/// Anchors of the coarse pass over a long edge, and the order they are checked in (each
/// splits the largest unchecked gap).
const ANCHORS: usize = 8;
const ANCHOR_ORDER: [usize; ANCHORS - 1] = [4, 2, 6, 1, 3, 5, 7];

/// A piece of an edge is halved while half its second-order remainder exceeds this many times
/// its measured end motion plus the resolution, at most this many times.
const SPLIT_RATIO: f64 = 1.0;
const MAX_SPLIT_DEPTH: u32 = 6;

/// How one piece of an edge is checked.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Piece {
    /// Its bound is within one resolution step: nothing between the ends to check.
    Trivial,
    /// Its bound is not finite (never for finite configurations): rejected.
    Unbounded,
    /// Checked at its middle configuration, then as two pieces.
    Split,
    /// `n` steps of at most `d / n <= resolution` of motion each: equal steps in `t`, or
    /// placed by a graded profile.
    Steps {
        d: f64,
        n: u32,
        grade: Option<Grade>,
    },
}

/// Knot spacing (mm) of [`EdgeChecker::end_difference`].
const KNOT_SPACING: f64 = 4.0;

/// Knots evaluated by recurrence in [`EdgeChecker::end_difference`] (arms up to 256 mm; longer
/// ones evaluate each knot directly).
const MAX_KNOTS: usize = 64;

/// The parts of the second-order bound of one edge, per unit of the path parameter.
#[derive(Clone, Copy, Debug)]
pub struct SecondOrder {
    /// Bound on the largest displacement of a centerline point between the two ends.
    pub ends: f64,
    /// Bound `M2` on the second derivative of any point's position along the path.
    pub remainder: f64,
    /// `|L_b - L_a|`, the rate at which the arm's length changes.
    pub length: f64,
    /// Bound on the angular velocity of the centerline frame at any arc length.
    pub rotation: f64,
}

impl SecondOrder {
    /// `D = (ends + M2 / 2) + length (1 + rotation)`: points at fixed arc length move at most
    /// `ends + M2/2` per unit path parameter (the interpolation remainder's derivative is at
    /// most `M2/2`), points beyond the shorter end's length at most `length * rotation` faster,
    /// and the tip moves with the length besides. A relative margin absorbs rounding.
    pub fn total(&self) -> f64 {
        Self::with_margin(self.ends + 0.5 * self.remainder + self.base_speed_extra())
    }

    /// The same bound integrated along the path instead of taken at its worst point: the
    /// interpolation remainder's derivative is at most `M2 (t^2 + (1 - t)^2) / 2` at `t`
    /// (its Peano kernel), `M2 / 2` only at the ends, so the whole path moves any point at
    /// most `ends + M2 / 3 + length (1 + rotation)`, and steps of equal *bounded motion*
    /// ([`Grade`]) need a third fewer for the remainder than equal steps in `t`.
    pub fn graded_total(&self) -> f64 {
        Self::with_margin(self.ends + self.remainder / 3.0 + self.base_speed_extra())
    }

    /// The speed that does not vary along the path: points beyond the shorter end's length
    /// and the tip, with the length.
    fn base_speed_extra(&self) -> f64 {
        self.length * (1.0 + self.rotation)
    }

    /// A relative and absolute margin for rounding.
    fn with_margin(d: f64) -> f64 {
        d * (1.0 + 1e-9) + 1e-9
    }

    /// The speed bound that is constant along the path (`ends` plus the length terms).
    pub fn base_speed(&self) -> f64 {
        self.ends + self.base_speed_extra()
    }
}

/// Step positions of equal bounded motion on a piece whose points move at most
/// `phi'(t) = c + M2 (t^2 + (1 - t)^2) / 2` per unit `t` (`c` the base speed, `M2` the
/// remainder): step `i` of `n` is at the `t` with `phi(t) = (i / n) phi(1)`, where
/// `phi(t) = (c + M2/2) t - (M2/2) t^2 + (M2/3) t^3`. The motion bound between steps `i` and
/// `j` is then `(j - i) phi(1) / n`, so the certificates keep their form.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Grade {
    a: f64,
    b: f64,
    c: f64,
    total: f64,
}

impl Grade {
    fn new(base: f64, m2: f64) -> Self {
        let (a, b, c) = (base + 0.5 * m2, -0.5 * m2, m2 / 3.0);
        Self {
            a,
            b,
            c,
            total: a + b + c,
        }
    }

    /// The bounded motion from the start of the piece to `t`.
    #[inline]
    fn phi(&self, t: f64) -> f64 {
        t * (self.a + t * (self.b + t * self.c))
    }

    /// The `t` of fraction `y` of the motion: Newton's method from `t = y`. `phi'` lies
    /// within `[c + M2/4, c + M2/2]` and `|phi''| <= M2`, so from a start within 0.05 of the
    /// root each step at least squares the error (times 2): five steps reach rounding.
    fn t_of(&self, y: f64) -> f64 {
        if self.total.is_nan() || self.total <= 0.0 {
            // No motion at all (never a stepped piece): any placement is exact.
            return y;
        }
        let target = y * self.total;
        let mut t = y;
        for _ in 0..5 {
            let f = self.phi(t) - target;
            let df = self.a + t * (2.0 * self.b + 3.0 * t * self.c);
            t = (t - f / df).clamp(0.0, 1.0);
        }
        t
    }
}

/// Counters of edge work.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EdgeStats {
    pub edges: u64,
    pub configurations: u64,
}

impl EdgeChecker {
    pub fn new(kin: &ArmKinematics, grid: &ClearanceGrid, resolution: f64) -> Self {
        Self {
            design: kin.design,
            insertion_max: kin.insertion_max,
            resolution,
            cert_radius: kin.params.outer_radius.max(kin.params.inner_radius)
                + 2.0 * grid.half_diagonal,
            r_max: kin.params.outer_radius.max(kin.params.inner_radius),
        }
    }

    /// Per-joint bounds `B_j` on how fast any centerline point (at a fixed arc length) moves
    /// and the arm's end extends, valid on the whole straight path from `qa` to `qb`: segment
    /// lengths are monotone in `q1` and `q4`, so their largest values on the path are those at
    /// the larger insertions, and `|q3|` is largest at an end.
    #[inline]
    pub fn bounds(&self, qa: &Config, qb: &Config) -> [f64; 6] {
        let len = SegmentLengths::new(
            &self.design,
            qa[0].max(qb[0]),
            qa[3].max(qb[3]),
            self.insertion_max,
        );
        let (la, lb, lc) = (len.a, len.b, len.c);
        let ka = qa[2].abs().max(qb[2].abs());
        let kc = qa[5].abs().max(qb[5].abs());
        [
            1.0 + kc * lc + ka * (lb + lc),
            (la + 2.0 * (lb + lc)).min(ka * la * (0.5 * la + 2.0 * (lb + lc))),
            0.5 * la * la + la * (lb + lc),
            1.0,
            lc.min(0.5 * kc * lc * lc),
            0.5 * lc * lc,
        ]
    }

    /// Joint differences `qb - qa`, rotations along the shorter arc.
    #[inline]
    pub fn delta(qa: &Config, qb: &Config) -> Config {
        let mut d = [0.0; 6];
        for i in 0..6 {
            d[i] = qb[i] - qa[i];
        }
        d[1] = wrap_angle(d[1]);
        d[4] = wrap_angle(d[4]);
        d
    }

    /// The displacement bound `D(qa, qb)`.
    #[inline]
    pub fn displacement(&self, qa: &Config, qb: &Config, delta: &Config) -> f64 {
        let b = self.bounds(qa, qb);
        let mut s = 0.0;
        for i in 0..6 {
            s += b[i] * delta[i].abs();
        }
        s
    }

    /// The bound `D` the checker uses: the smaller of [`Self::displacement`] and, where the
    /// path stays on one branch of the length formula, [`Self::second_order`] (returned too,
    /// when it was computed).
    #[inline]
    pub fn bound(
        &self,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
        delta: &Config,
    ) -> (f64, Option<SecondOrder>) {
        let first = self.displacement(qa, qb, delta);
        if first <= self.resolution {
            // One step: nothing between the ends is checked either way.
            return (first, None);
        }
        let so = self.second_order(qa, sa, qb, sb, delta);
        (so.map_or(first, |b| b.total().min(first)), so)
    }

    /// A bound from the exact motion of the ends plus a second-order remainder (derivation in
    /// `docs/MODEL.md`, "Local paths"). `None` when the path crosses a kink of the segment
    /// lengths (a point's velocity jumps there), where only [`Self::displacement`] holds.
    pub fn second_order(
        &self,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
        delta: &Config,
    ) -> Option<SecondOrder> {
        let im = self.insertion_max;
        if SegmentLengths::branch(&self.design, qa[0], qa[3], im)
            != SegmentLengths::branch(&self.design, qb[0], qb[3], im)
        {
            return None;
        }
        let (la, lb) = (&sa.len, &sb.len);
        // On one branch the lengths move at constant rates along the path.
        let ua = lb.a - la.a;
        let uab = ua + (lb.b - la.b);
        let (ua, uab) = (ua.abs(), uab.abs());
        let (ma, mb, mc) = (la.a.max(lb.a), la.b.max(lb.b), la.c.max(lb.c));
        let ka = qa[2].abs().max(qb[2].abs());
        let kc = qa[5].abs().max(qb[5].abs());
        let (a2, a3, a5, a6) = (
            delta[1].abs(),
            delta[2].abs(),
            delta[4].abs(),
            delta[5].abs(),
        );
        // Bounds on the angular velocity |w| and its derivative |w'| of the centerline frame
        // at a fixed arc length, per region; |R'' e_z| <= |w'| + |w|^2. Within a bent
        // segment its rotation rate contributes `dphi (e_z - R e_z)`, which lies in the
        // bending plane, and its curvature rate (with the shift of a region's local arc
        // length) a rotation about the bending axis, normal to that plane: the two add as
        // orthogonal vectors, so their rates combine as `hypot` rather than as a sum.
        let w1 = orthogonal_sum(a2 * ka, a3); // region A: |w| <= sigma w1
        let wb = ma * w1 + ka * ua;
        let dwb = a2 * wb + 2.0 * a3 * ua + a2 * (a3 * ma + ka * ua);
        let g = orthogonal_sum(a5 * kc, a6);
        let wc = g * mc + kc * uab;
        let region_a = a2 * (w1 + a3) * ma * ma / 2.0 + w1 * w1 * ma * ma * ma / 3.0;
        let region_b = mb * (dwb + wb * wb);
        // In region C the local terms grow linearly with the local arc length `sigma`:
        // |w_C| <= c0 + g sigma and |w_C'| <= d0 + h sigma, so the integrand
        // dwb + wb |w_C| + |w_C'| + (wb + |w_C|)^2 is integrated exactly over 0 ..= mc.
        let c0 = kc * uab;
        // (`d0` keeps the plain sum: `2 |dphi| c0` and `2 |dk| |dl|` come from different
        // terms of the derivative, not from one pair of orthogonal vectors.)
        let (d0, h) = (2.0 * uab * (a5 * kc + a6), a5 * (g + a6));
        let w0 = wb + c0;
        let region_c = mc * (dwb + wb * c0 + d0 + w0 * w0)
            + 0.5 * mc * mc * (wb * g + h + 2.0 * w0 * g)
            + mc * mc * mc * g * g / 3.0;
        // Where a region boundary moves, the frame's velocity jumps across it.
        let boundaries = ka * ua * ua + kc * uab * uab;
        let curvature = qa[2].abs().max(qa[5].abs()) + qb[2].abs().max(qb[5].abs());
        Some(SecondOrder {
            ends: Self::end_difference(sa, sb, curvature),
            remainder: region_a + region_b + region_c + boundaries,
            length: (sb.length() - sa.length()).abs(),
            rotation: wb + wc,
        })
    }

    /// An upper bound on `max_s |p_b(s) - p_a(s)|` over `0 <= s <= min(L_a, L_b)`, from the
    /// differences `e` of the two shapes' points at `m` equally spaced knots (spacing `h` at
    /// most [`KNOT_SPACING`]): `e` is continuously differentiable with `|e''| = |tau_b' -
    /// tau_a'|` at most the sum `k` of the two curvatures (almost everywhere), so between two
    /// knots `e` differs from its linear interpolation by at most `k h^2 / 8`, and the
    /// interpolation is no longer than the longer knot difference.
    fn end_difference(sa: &ArmShape, sb: &ArmShape, curvature: f64) -> f64 {
        let end = sa.length().min(sb.length());
        let m = (end / KNOT_SPACING).ceil().max(1.0);
        let h = end / m;
        // At s = 0 both arms leave the same channel: e = 0.
        let mut best = 0.0f64;
        let m = m as u32;
        if m as usize <= MAX_KNOTS {
            // The knots' points by recurrence (`ArmShape::uniform_points`: within ~1e-12 mm of
            // `point_at`, far inside the bound's rounding margin in `SecondOrder::total`).
            // (`sb`'s points are compared as they come: one array to clear, not two.)
            let mut pa = [Vector3::zeros(); MAX_KNOTS];
            sa.uniform_points(end, m, &mut pa[..m as usize]);
            sb.uniform_points_each(end, m, |j, b| {
                best = best.max((b - pa[j - 1]).norm_squared());
            });
        } else {
            for j in 1..=m {
                let s = if j == m {
                    end
                } else {
                    end * f64::from(j) / f64::from(m)
                };
                best = best.max((sb.point_at(s) - sa.point_at(s)).norm_squared());
            }
        }
        best.sqrt() + 0.125 * curvature * h * h
    }

    #[inline]
    fn at(qa: &Config, delta: &Config, t: f64) -> Config {
        let mut q = [0.0; 6];
        for i in 0..6 {
            q[i] = qa[i] + delta[i] * t;
        }
        q[1] = wrap_angle(q[1]);
        q[4] = wrap_angle(q[4]);
        q
    }

    /// Checks the edge between two collision-free nodes with shapes `sa`, `sb`.
    #[allow(clippy::too_many_arguments)]
    pub fn check(
        &self,
        kin: &ArmKinematics,
        grid: &ClearanceGrid,
        rule: &CollisionRule,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
        stats: &mut EdgeStats,
    ) -> bool {
        stats.edges += 1;
        let delta = Self::delta(qa, qb);
        self.check_piece(kin, grid, rule, qa, sa, qb, sb, &delta, 0, stats)
    }

    /// How the piece of an edge from `qa` to `qa + delta` is checked.
    fn piece(
        &self,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
        delta: &Config,
        depth: u32,
    ) -> Piece {
        let (d, so) = self.bound(qa, sa, qb, sb, delta);
        // The graded profile is never looser than the second-order bound; use it unless the
        // first-order bound is tighter still.
        let (d, grade) = match so {
            Some(b) if b.graded_total() < d => (
                b.graded_total(),
                Some(Grade::new(b.base_speed(), b.remainder)),
            ),
            _ => (d, None),
        };
        let n = (d / self.resolution).ceil();
        if !n.is_finite() {
            // NaN would make every certificate pass (its comparisons all fail), and an
            // unbounded motion cannot be covered: the piece is not accepted.
            return Piece::Unbounded;
        }
        if n <= 1.0 {
            return Piece::Trivial;
        }
        // The remainder term shrinks with the square of the piece, its share of the bound
        // linearly: halving pays when it dominates the measured motion of the ends.
        if depth < MAX_SPLIT_DEPTH
            && so.is_some_and(|b| 0.5 * b.remainder > SPLIT_RATIO * (b.ends + self.resolution))
        {
            return Piece::Split;
        }
        Piece::Steps {
            d,
            n: n.min(f64::from(u32::MAX / 2)) as u32,
            grade,
        }
    }

    /// Checks one piece of an edge (both ends free): split in two at its middle
    /// configuration, or stepped at the resolution.
    #[allow(clippy::too_many_arguments)]
    fn check_piece(
        &self,
        kin: &ArmKinematics,
        grid: &ClearanceGrid,
        rule: &CollisionRule,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
        delta: &Config,
        depth: u32,
        stats: &mut EdgeStats,
    ) -> bool {
        let (d, n, grade) = match self.piece(qa, sa, qb, sb, delta, depth) {
            Piece::Trivial => return true,
            Piece::Unbounded => return false,
            Piece::Split => {
                let qm = Self::at(qa, delta, 0.5);
                let sm = kin.shape(&qm);
                stats.configurations += 1;
                if grid.collides(&sm, rule) {
                    return false;
                }
                let half = delta.map(|x| 0.5 * x);
                return self.check_piece(
                    kin,
                    grid,
                    rule,
                    qa,
                    sa,
                    &qm,
                    &sm,
                    &half,
                    depth + 1,
                    stats,
                ) && self.check_piece(
                    kin,
                    grid,
                    rule,
                    &qm,
                    &sm,
                    qb,
                    sb,
                    &half,
                    depth + 1,
                    stats,
                );
            }
            Piece::Steps { d, n, grade } => (d, n, grade),
        };
        let delta = *delta;
        // The body: samples that are never within tip contact of the tip anywhere on the edge
        // (the arm is never shorter than at the smaller insertions). If both ends have them
        // clear by the certification radius, they are free along the whole edge and only the
        // tip region needs checking in between.
        let shortest = SegmentLengths::new(
            &self.design,
            qa[0].min(qb[0]),
            qa[3].min(qb[3]),
            self.insertion_max,
        )
        .total();
        let tc = rule.tip_contact.unwrap_or(kin.params.inner_radius);
        let body = shortest - tc - 1e-9;
        // The last body sample first: a goal-seeking arm is nearest the wall at its distal
        // end, where the walk from the base arrives last (measured: this cuts the body
        // certificates' instructions by four fifths). A certificate only spares checks, it
        // never decides an edge, so the stricter test is as sound.
        let last = {
            let s = (body / grid.step).floor() * grid.step;
            if s >= body { s - grid.step } else { s }
        };
        let body_clear = |s: &ArmShape| {
            if last >= 0.0
                && grid
                    .reach_at(&s.point_at(last), self.r_max)
                    .is_some_and(|r| r <= 0.5 * d)
            {
                return false;
            }
            grid.clear_by_reach(s, body, false, self.r_max, 0.5 * d)
                .unwrap_or_else(|| grid.clear_below(s, body, self.cert_radius + 0.5 * d))
        };
        let from = if body > 0.0 && body_clear(sa) && body_clear(sb) {
            body
        } else {
            0.0
        };
        let path = Path {
            kin,
            grid,
            rule,
            qa,
            delta: &delta,
            n,
            step: d / f64::from(n),
            from,
            grade,
        };
        if (n as usize) < 2 * ANCHORS {
            return self.bisect(&path, 0, &End::new(sa), n, &End::new(sb), stats);
        }
        // Long edges: first the whole-edge certificate (as the bisection would try it), then
        // a coarse pass over anchors spread along the edge, most informative first, so that a
        // colliding edge is usually rejected after a few checks instead of after the
        // depth-first bisection has exhausted the part before its collision. The anchors are
        // steps of the edge, so the verdict is unchanged: all steps free.
        let (ea, eb) = (End::new(sa), End::new(sb));
        if self.certified(&path, 0, &ea, n, &eb) {
            #[cfg(test)]
            log_certified(&path, 0, n);
            return true;
        }
        let mut anchors = [*sa; ANCHORS + 1];
        anchors[ANCHORS] = *sb;
        let step_of = |j: usize| (u64::from(n) * j as u64 / ANCHORS as u64) as u32;
        for &j in &ANCHOR_ORDER {
            let qj = Self::at(qa, &delta, path.t(step_of(j)));
            anchors[j] = kin.shape(&qj);
            stats.configurations += 1;
            if grid.collides_from(&anchors[j], rule, from) {
                return false;
            }
        }
        let ends: [End<'_>; ANCHORS + 1] = std::array::from_fn(|j| match j {
            0 => ea.clone(),
            ANCHORS => eb.clone(),
            _ => End::new(&anchors[j]),
        });
        (0..ANCHORS).all(|j| {
            self.bisect(
                &path,
                step_of(j),
                &ends[j],
                step_of(j + 1),
                &ends[j + 1],
                stats,
            )
        })
    }

    /// Every configuration [`Self::check`] may collision-check on the edge, in path order
    /// (the oracle of the tests: the edge is accepted exactly when all of them are free).
    #[cfg(test)]
    pub(crate) fn plan(
        &self,
        kin: &ArmKinematics,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
    ) -> Vec<Config> {
        let mut out = Vec::new();
        self.plan_piece(kin, qa, sa, qb, sb, &Self::delta(qa, qb), 0, &mut out);
        out
    }

    #[cfg(test)]
    #[allow(clippy::too_many_arguments)]
    fn plan_piece(
        &self,
        kin: &ArmKinematics,
        qa: &Config,
        sa: &ArmShape,
        qb: &Config,
        sb: &ArmShape,
        delta: &Config,
        depth: u32,
        out: &mut Vec<Config>,
    ) {
        match self.piece(qa, sa, qb, sb, delta, depth) {
            // An unbounded piece is rejected whatever its plan (never met with finite
            // configurations, so the oracles that compare with the plan never see one).
            Piece::Trivial | Piece::Unbounded => {}
            Piece::Split => {
                let qm = Self::at(qa, delta, 0.5);
                let sm = kin.shape(&qm);
                let half = delta.map(|x| 0.5 * x);
                self.plan_piece(kin, qa, sa, &qm, &sm, &half, depth + 1, out);
                out.push(qm);
                self.plan_piece(kin, &qm, &sm, qb, sb, &half, depth + 1, out);
            }
            Piece::Steps { n, grade, .. } => {
                out.extend((1..n).map(|i| Self::at(qa, delta, step_t(grade.as_ref(), i, n))));
            }
        }
    }

    /// Whether every configuration strictly between steps `i0` and `i1` is certified free by
    /// the clearance of the two ends (an end that passed at a margin at least this one's is
    /// not tested again: [`End`]).
    #[inline]
    fn certified(&self, p: &Path<'_>, i0: u32, e0: &End<'_>, i1: u32, e1: &End<'_>) -> bool {
        let half = 0.5 * p.step * f64::from(i1 - i0);
        let clear = |e: &End<'_>| {
            if half <= e.passed.get() {
                return true;
            }
            let s = e.shape;
            let clear = p
                .grid
                .clear_by_reach(s, f64::INFINITY, true, self.r_max, half)
                .unwrap_or_else(|| p.grid.clear_with_radius(s, self.cert_radius + half));
            if clear {
                e.passed.set(half);
            }
            clear
        };
        clear(e0) && clear(e1)
    }

    /// Checks the configurations strictly between steps `i0` and `i1` (ends `e0`, `e1`, both
    /// free): certified at once if both ends are clear by enough, otherwise the midpoint is
    /// checked and both halves recurse (depth at most log2 n).
    fn bisect(
        &self,
        p: &Path<'_>,
        i0: u32,
        e0: &End<'_>,
        i1: u32,
        e1: &End<'_>,
        stats: &mut EdgeStats,
    ) -> bool {
        if i1 - i0 <= 1 {
            return true;
        }
        if self.certified(p, i0, e0, i1, e1) {
            #[cfg(test)]
            log_certified(p, i0, i1);
            return true;
        }
        let mid = i0 + (i1 - i0) / 2;
        let qm = Self::at(p.qa, p.delta, p.t(mid));
        let sm = p.kin.shape(&qm);
        stats.configurations += 1;
        if p.grid.collides_from(&sm, p.rule, p.from) {
            return false;
        }
        let em = End::new(&sm);
        self.bisect(p, i0, e0, mid, &em, stats) && self.bisect(p, mid, &em, i1, e1, stats)
    }
}

/// A certified gap: the piece's `qa` and `delta`, and the gap's path parameters.
#[cfg(test)]
type Gap = (Config, Config, f64, f64);

#[cfg(test)]
thread_local! {
    /// The gaps certified on this thread while a test collects them.
    static CERTIFIED: std::cell::RefCell<Option<Vec<Gap>>> =
        const { std::cell::RefCell::new(None) };
}

#[cfg(test)]
fn log_certified(p: &Path<'_>, i0: u32, i1: u32) {
    CERTIFIED.with_borrow_mut(|log| {
        if let Some(log) = log {
            log.push((*p.qa, *p.delta, p.t(i0), p.t(i1)));
        }
    });
}

/// A checked configuration of a piece, with the largest margin at which its certificate test
/// passed. The bisection tests an end again for each smaller gap it bounds, and what a passed
/// test proves holds at every smaller margin, so the test is not repeated there: by skip
/// field, every sample point and the tip farther than the margin from every voxel failing
/// the largest tube radius; by the fallback, every sample point and the tip with clearance
/// at least the certification radius plus the margin. (The computed tests need not be
/// monotone in the margin, as their skips differ, but what they prove is.) A certificate
/// only spares checks: the verdict of an edge is that of checking all its steps either way
/// (`bisection_equals_checking_every_step`), while which configurations are checked may
/// differ (on the synthetic anatomies they did not). At 1e3 nodes per arm this saves about
/// 1% of the run's instructions (docs/MODEL.md, "Session 38").
#[derive(Clone)]
struct End<'s> {
    shape: &'s ArmShape,
    passed: std::cell::Cell<f64>,
}

impl<'s> End<'s> {
    fn new(shape: &'s ArmShape) -> Self {
        Self {
            shape,
            passed: std::cell::Cell::new(f64::NEG_INFINITY),
        }
    }
}

/// `|u + v|` for orthogonal `u`, `v` of norms at most `a`, `b`: `sqrt(a^2 + b^2)`, rounded up
/// by a relative 1e-15 (a correctly rounded square root of a sum rounded twice, so the
/// bound's own margin is not needed for it).
#[inline]
fn orthogonal_sum(a: f64, b: f64) -> f64 {
    (a * a + b * b).sqrt() * (1.0 + 1e-15)
}

/// One edge being checked.
struct Path<'a> {
    kin: &'a ArmKinematics,
    grid: &'a ClearanceGrid,
    rule: &'a CollisionRule,
    qa: &'a Config,
    delta: &'a Config,
    n: u32,
    step: f64,
    /// Samples below this arc length are certified for the whole edge.
    from: f64,
    /// The graded step profile, if the piece uses one.
    grade: Option<Grade>,
}

impl Path<'_> {
    /// The path parameter of step `i`.
    #[inline]
    fn t(&self, i: u32) -> f64 {
        step_t(self.grade.as_ref(), i, self.n)
    }
}

/// The path parameter of step `i` of `n`: equal steps in `t`, or equal bounded motion.
#[inline]
fn step_t(grade: Option<&Grade>, i: u32, n: u32) -> f64 {
    let y = f64::from(i) / f64::from(n);
    grade.map_or(y, |g| g.t_of(y))
}

/// A random edge like a roadmap neighbour or a walk step, for the oracles and the bench: a
/// uniform configuration and one displaced by up to `scale` of each joint's range (clamped).
/// `None` unless both ends are collision-free.
pub fn random_short_edge(
    kin: &ArmKinematics,
    grid: &ClearanceGrid,
    rule: &CollisionRule,
    rng: &mut dexopt_common::rng::Stream,
    scale: f64,
) -> Option<(Config, ArmShape, Config, ArmShape)> {
    let qa = kin.limits.sample(rng);
    let mut qb = qa;
    for i in 0..6 {
        qb[i] += scale * rng.range(-1.0, 1.0) * (kin.limits.hi[i] - kin.limits.lo[i]);
    }
    kin.limits.clamp(&mut qb);
    let (sa, sb) = (kin.shape(&qa), kin.shape(&qb));
    (!grid.collides(&sa, rule) && !grid.collides(&sb, rule)).then_some((qa, sa, qb, sb))
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::collision::CollisionRule;
    use dexopt_common::rng::Stream;
    use dexopt_common::robot::{Arm, Design, RobotModel};

    /// A random edge for the bound tests: mostly short, like roadmap neighbours and walk
    /// steps, some across the whole joint range.
    fn random_edge(
        model: &RobotModel,
        rng: &mut Stream,
        trial: usize,
    ) -> (ArmKinematics, Config, Config) {
        let arm = if trial.is_multiple_of(2) {
            Arm::Left
        } else {
            Arm::Right
        };
        let d = Design::new([
            rng.range(0.0, 50.0),
            rng.range(0.0, 50.0),
            rng.range(0.0, 50.0),
        ])
        .unwrap();
        let kin = ArmKinematics::new(model, arm, d);
        let qa = kin.limits.sample(rng);
        let qb = kin.limits.sample(rng);
        let f = [1.0, 0.1, 0.03, 0.01][trial % 4];
        let da = EdgeChecker::delta(&qa, &qb);
        (kin, qa, EdgeChecker::at(&qa, &da, f))
    }

    /// Asserts that from `s1` to `s2` the arm's length, its tip and its centerline points at 41
    /// arc lengths (beyond the shorter one's length, against its tip) move at most `lim`.
    fn assert_moved_within(s1: &ArmShape, s2: &ArmShape, lim: f64, ctx: impl Fn() -> String) {
        let fail = |what: &str, moved: f64| format!("{}: {what} moved {moved} > {lim}", ctx());
        let (l1, l2) = (s1.length(), s2.length());
        let moved = (l2 - l1).abs();
        assert!(moved <= lim, "{}", fail("length", moved));
        let moved = (s2.tip - s1.tip).norm();
        assert!(moved <= lim, "{}", fail("tip", moved));
        for k in 0..=40 {
            let s = l1.max(l2) * k as f64 / 40.0;
            let p1 = if s < l1 { s1.point_at(s) } else { s1.tip };
            let p2 = if s < l2 { s2.point_at(s) } else { s2.tip };
            let moved = (p2 - p1).norm();
            assert!(moved <= lim, "{}", fail("point", moved));
        }
    }

    /// Both bounds really bound the motion, between any two configurations of the path, of
    /// every centerline point at a fixed arc length, of the tip, of points beyond the shorter
    /// one's length (against its tip), and of the arm's length.
    #[test]
    fn displacement_bounds_hold() {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[81]);
        let grid_stub = dexopt_common::anatomy::synthetic::build(0).unwrap();
        let grid = ClearanceGrid::new(&grid_stub);
        let (mut second, mut tighter, mut graded_tighter) = (0, 0, 0);
        let trials = 3000;
        for trial in 0..trials {
            let (kin, qa, qb) = random_edge(&model, &mut rng, trial);
            let ec = EdgeChecker::new(&kin, &grid, 0.5);
            let delta = EdgeChecker::delta(&qa, &qb);
            let (sa, sb) = (kin.shape(&qa), kin.shape(&qb));
            let first = ec.displacement(&qa, &qb, &delta);
            let used = ec.bound(&qa, &sa, &qb, &sb, &delta).0;
            let so = ec.second_order(&qa, &sa, &qb, &sb, &delta);
            if let Some(so) = so {
                second += 1;
                tighter += usize::from(so.total() < first);
                assert!(so.graded_total() <= so.total(), "seed 81 trial {trial}");
                graded_tighter += usize::from(so.graded_total() < so.total());
            }
            let ts: Vec<f64> = (0..=10).map(|k| k as f64 / 10.0).collect();
            let shapes: Vec<ArmShape> = ts
                .iter()
                .map(|&t| kin.shape(&EdgeChecker::at(&qa, &delta, t)))
                .collect();
            for (bound, name) in [(first, "first-order"), (used, "used")] {
                for i in 0..ts.len() {
                    for j in i + 1..ts.len() {
                        let lim = bound * (ts[j] - ts[i]) + 1e-9;
                        assert_moved_within(&shapes[i], &shapes[j], lim, || {
                            format!("seed 81 trial {trial} {name}")
                        });
                    }
                }
            }
            // The graded profile: between `t_i` and `t_j` no point moves more than
            // `phi(t_j) - phi(t_i)` (with the rounding margin), uneven in `t` as it is.
            if let Some(so) = so {
                let g = Grade::new(so.base_speed(), so.remainder);
                for i in 0..ts.len() {
                    for j in i + 1..ts.len() {
                        let lim = (g.phi(ts[j]) - g.phi(ts[i])) * (1.0 + 1e-9) + 1e-9;
                        assert_moved_within(&shapes[i], &shapes[j], lim, || {
                            format!("seed 81 trial {trial} graded {i} {j}")
                        });
                    }
                }
            }
        }
        // The second-order bound applies to most edges and is usually the tighter one.
        assert!(second > trials * 6 / 10, "{second} of {trials}");
        assert!(tighter > second / 2, "{tighter} of {second}");
        assert!(
            graded_tighter > second * 9 / 10,
            "the graded total is below the flat one on {graded_tighter} of {second}"
        );
    }

    /// `Grade::t_of` inverts the motion profile: `phi(t_of(y)) = y phi(1)` to rounding,
    /// increasing in `y`, exact at both ends, and `t = y` without a remainder; for profiles
    /// from nearly flat to all remainder.
    #[test]
    fn graded_steps_invert_the_motion_profile() {
        let mut rng = Stream::new(&[85]);
        for trial in 0..20_000 {
            let base = if trial % 10 == 0 {
                0.0
            } else {
                rng.range(0.0, 50.0)
            };
            let m2 = match trial % 3 {
                0 => rng.range(0.0, 1e-3),
                1 => rng.range(0.0, 50.0),
                _ => rng.range(0.0, 5000.0),
            };
            let g = Grade::new(base, m2);
            assert_eq!(g.t_of(0.0), 0.0, "seed 85 trial {trial}");
            assert!((g.t_of(1.0) - 1.0).abs() < 1e-15, "seed 85 trial {trial}");
            let mut last = 0.0;
            for k in 1..=64 {
                let y = f64::from(k) / 64.0;
                let t = g.t_of(y);
                assert!(t > last, "seed 85 trial {trial}: t({y}) = {t} after {last}");
                assert!(
                    (g.phi(t) - y * g.total).abs() <= 1e-12 * g.total,
                    "seed 85 trial {trial}: phi({t}) = {} for {}",
                    g.phi(t),
                    y * g.total
                );
                last = t;
            }
        }
        let flat = Grade::new(3.0, 0.0);
        assert_eq!(flat.t_of(0.25), 0.25);
    }

    /// Oracles for the parts of the second-order bound: `ends` is at least the largest
    /// difference of the two ends' points on a fine grid, and `remainder` at least the second
    /// derivative of points along the path by central differences.
    #[test]
    fn second_order_parts_bound_their_oracles() {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[83]);
        let grid_stub = dexopt_common::anatomy::synthetic::build(0).unwrap();
        let grid = ClearanceGrid::new(&grid_stub);
        let mut checked = 0;
        for trial in 0..2000 {
            let (kin, qa, qb) = random_edge(&model, &mut rng, trial);
            let ec = EdgeChecker::new(&kin, &grid, 0.5);
            let delta = EdgeChecker::delta(&qa, &qb);
            let (sa, sb) = (kin.shape(&qa), kin.shape(&qb));
            let Some(so) = ec.second_order(&qa, &sa, &qb, &sb, &delta) else {
                continue;
            };
            checked += 1;
            let end = sa.length().min(sb.length());
            for k in 0..=400 {
                let s = end * k as f64 / 400.0;
                let e = (sb.point_tangent_at(s).0 - sa.point_tangent_at(s).0).norm();
                assert!(
                    e <= so.ends + 1e-9,
                    "seed 83 trial {trial}: ends {e} > {}",
                    so.ends
                );
            }
            assert_remainder_bounds(&kin, &qa, &delta, so.remainder, || {
                format!("seed 83 trial {trial}")
            });
        }
        assert!(checked > 1000, "{checked}");
    }

    /// Asserts that the remainder bound `m2` holds for the central second difference (in the
    /// path parameter) of 41 centerline points at 19 positions along the path from `qa` by
    /// `delta`, and returns the largest ratio of one to the other.
    fn assert_remainder_bounds(
        kin: &ArmKinematics,
        qa: &Config,
        delta: &Config,
        m2: f64,
        ctx: impl Fn() -> String,
    ) -> f64 {
        let h = 1e-3;
        let mut ratio = 0.0f64;
        for k in 1..20 {
            let t = k as f64 / 20.0;
            let sh = |t: f64| kin.shape(&EdgeChecker::at(qa, delta, t));
            let (sm, s0, sp) = (sh(t - h), sh(t), sh(t + h));
            let end = sm.length().min(s0.length()).min(sp.length());
            for j in 0..=40 {
                let s = end * j as f64 / 40.0;
                let acc = (sp.point_tangent_at(s).0 - 2.0 * s0.point_tangent_at(s).0
                    + sm.point_tangent_at(s).0)
                    / (h * h);
                assert!(
                    acc.norm() <= m2 * (1.0 + 1e-3) + 1e-3,
                    "{} t {t} s {s}: |p''| {} > {m2}",
                    ctx(),
                    acc.norm()
                );
                ratio = ratio.max(acc.norm() / m2);
            }
        }
        ratio
    }

    /// The remainder where a segment's rotation and curvature rates combine as orthogonal
    /// vectors (`orthogonal_sum`) is tightest: edges that move only one bent segment's
    /// rotation and curvature (with or without the insertions), at comparable rates. The
    /// bound holds against central second differences everywhere, and comes within 20% of
    /// them somewhere (within 3% when written), so the oracle would see a bound that is too
    /// tight.
    #[test]
    fn remainder_holds_where_rotation_and_curvature_combine() {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[89]);
        let grid_stub = dexopt_common::anatomy::synthetic::build(0).unwrap();
        let grid = ClearanceGrid::new(&grid_stub);
        let mut worst_ratio = 0.0f64;
        for trial in 0..1200 {
            let (kin, qa, _) = random_edge(&model, &mut rng, trial);
            let ec = EdgeChecker::new(&kin, &grid, 0.5);
            let mut qb = qa;
            // Segment C's pair (q5, q6) or segment A's (q2, q3), on both arms (`random_edge`
            // alternates them with `trial`).
            let (rot, curv) = if (trial / 2) % 2 == 0 { (4, 5) } else { (1, 2) };
            let scale = [0.02, 0.1, 0.3][trial % 3];
            qb[rot] = wrap_angle(qa[rot] + rng.range(-1.0, 1.0) * scale * std::f64::consts::PI);
            let kmax = kin.limits.hi[curv];
            qb[curv] = (qa[curv] + rng.range(-1.0, 1.0) * scale * kmax).clamp(-kmax, kmax);
            if trial % 5 == 0 {
                for i in [0, 3] {
                    qb[i] =
                        (qa[i] + rng.range(-1.0, 1.0)).clamp(kin.limits.lo[i], kin.limits.hi[i]);
                }
            }
            let delta = EdgeChecker::delta(&qa, &qb);
            let (sa, sb) = (kin.shape(&qa), kin.shape(&qb));
            let Some(so) = ec.second_order(&qa, &sa, &qb, &sb, &delta) else {
                continue;
            };
            let ratio = assert_remainder_bounds(&kin, &qa, &delta, so.remainder, || {
                format!("seed 89 trial {trial}")
            });
            if so.remainder > 1e-2 {
                worst_ratio = worst_ratio.max(ratio);
            }
        }
        assert!(worst_ratio > 0.8, "closest approach {worst_ratio}");
    }

    /// Oracle: bisection with certification accepts an edge exactly when every one of its
    /// `n - 1` interior resolution steps passes the full collision rule.
    #[test]
    fn bisection_equals_checking_every_step() {
        let (mut accepted, mut rejected) = (0, 0);
        // Rejected and accepted edges long enough for the coarse pass over anchors.
        let mut long = [0usize; 2];
        let mut split = 0usize;
        for_each_anatomy_edge(82, |e| {
            let (kin, grid, rule, ec) = (e.kin, e.grid, e.rule, e.ec);
            let (qa, sa, qb, sb) = (&e.qa, &e.sa, &e.qb, &e.sb);
            let plan = ec.plan(kin, qa, sa, qb, sb);
            let delta = EdgeChecker::delta(qa, qb);
            if ec.piece(qa, sa, qb, sb, &delta, 0) == Piece::Split {
                split += 1;
            }
            let brute = plan.iter().all(|q| !grid.collides(&kin.shape(q), rule));
            let mut stats = EdgeStats::default();
            let got = ec.check(kin, grid, rule, qa, sa, qb, sb, &mut stats);
            assert_eq!(got, brute, "seed 82 {}: qa={qa:?} qb={qb:?}", e.at);
            if got {
                accepted += 1
            } else {
                rejected += 1
            }
            if plan.len() >= 2 * ANCHORS {
                long[usize::from(got)] += 1;
            }
        });
        assert!(
            accepted > 500 && rejected > 100,
            "{accepted} accepted, {rejected} rejected"
        );
        assert!(long[0] > 100 && long[1] > 100, "long edges {long:?}");
        assert!(split > 100, "{split} split edges");
    }

    /// One edge of [`for_each_anatomy_edge`].
    struct AnatomyEdge<'a> {
        kin: &'a ArmKinematics,
        grid: &'a ClearanceGrid,
        rule: &'a CollisionRule,
        ec: &'a EdgeChecker,
        qa: Config,
        sa: ArmShape,
        qb: Config,
        sb: ArmShape,
        /// "anatomy N trial T", for failure messages.
        at: String,
    }

    /// 1,500 random short edges with free ends (and random designs, both arms, three scales)
    /// in each of synthetic-0, -2 and -4, from one seeded stream.
    fn for_each_anatomy_edge(seed: u64, mut visit: impl FnMut(&AnatomyEdge<'_>)) {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[seed]);
        let rule = CollisionRule::default();
        for n in [0u64, 2, 4] {
            let anatomy = dexopt_common::anatomy::synthetic::build(n).unwrap();
            let grid = ClearanceGrid::new(&anatomy);
            let mut trials = 0;
            while trials < 1500 {
                let d = Design::new([
                    rng.range(0.0, 50.0),
                    rng.range(0.0, 50.0),
                    rng.range(0.0, 50.0),
                ])
                .unwrap();
                let arm = if trials % 2 == 0 {
                    Arm::Left
                } else {
                    Arm::Right
                };
                let kin = ArmKinematics::new(&model, arm, d);
                let ec = EdgeChecker::new(&kin, &grid, 1.0);
                let scale = [0.02, 0.1, 0.5][trials % 3];
                let Some((qa, sa, qb, sb)) = random_short_edge(&kin, &grid, &rule, &mut rng, scale)
                else {
                    continue;
                };
                trials += 1;
                visit(&AnatomyEdge {
                    kin: &kin,
                    grid: &grid,
                    rule: &rule,
                    ec: &ec,
                    qa,
                    sa,
                    qb,
                    sb,
                    at: format!("anatomy {n} trial {trials}"),
                });
            }
        }
    }

    /// A piece whose motion bound is not finite is rejected, never certified: with a NaN bound
    /// every certificate's comparisons would fail and so pass it.
    #[test]
    fn a_piece_without_a_finite_bound_is_rejected() {
        let model = RobotModel::default();
        let anatomy = dexopt_common::anatomy::synthetic::build(0).unwrap();
        let grid = ClearanceGrid::new(&anatomy);
        let rule = CollisionRule::default();
        let kin = ArmKinematics::new(&model, Arm::Left, Design::new([20.0, 20.0, 30.0]).unwrap());
        let ec = EdgeChecker::new(&kin, &grid, 1.0);
        let qa = [0.0; 6];
        let sa = kin.shape(&qa);
        let mut qb = qa;
        qb[0] = 5.0;
        let sb = kin.shape(&qb);
        for bad in [f64::NAN, f64::INFINITY] {
            let mut delta = EdgeChecker::delta(&qa, &qb);
            delta[2] = bad;
            assert_eq!(
                ec.piece(&qa, &sa, &qb, &sb, &delta, 0),
                Piece::Unbounded,
                "{bad}"
            );
            let mut stats = EdgeStats::default();
            let ok = ec.check_piece(
                &kin, &grid, &rule, &qa, &sa, &qb, &sb, &delta, 0, &mut stats,
            );
            assert!(!ok, "{bad}");
            assert_eq!(stats.configurations, 0);
        }
    }

    /// Every gap the checker certifies (whole edges, and the bisection's gaps, where an end's
    /// earlier pass at a larger margin stands in for its test) holds no colliding
    /// configuration: 15 configurations inside each are checked with the full rule. The
    /// verdict oracle above cannot see an unsound certificate next to an end that failed its
    /// own (such an edge is usually rejected elsewhere); this one can: recording an end as
    /// passed when its test failed makes it fail.
    #[test]
    fn certified_gaps_hold_no_collision() {
        let (mut gaps, mut edges) = (0usize, 0usize);
        for_each_anatomy_edge(86, |e| {
            CERTIFIED.with_borrow_mut(|log| *log = Some(Vec::new()));
            let mut stats = EdgeStats::default();
            e.ec.check(
                e.kin, e.grid, e.rule, &e.qa, &e.sa, &e.qb, &e.sb, &mut stats,
            );
            let log = CERTIFIED.with_borrow_mut(|log| log.take()).unwrap();
            edges += usize::from(!log.is_empty());
            for (q0, delta, t0, t1) in log {
                gaps += 1;
                for k in 1..16 {
                    let t = t0 + (t1 - t0) * f64::from(k) / 16.0;
                    let q = EdgeChecker::at(&q0, &delta, t);
                    assert!(
                        !e.grid.collides(&e.kin.shape(&q), e.rule),
                        "seed 86 {}: gap {t0}..{t1} collides at {t}, qa={:?} qb={:?}",
                        e.at,
                        e.qa,
                        e.qb
                    );
                }
            }
        });
        assert!(edges > 1000 && gaps > 5000, "{edges} edges, {gaps} gaps");
    }

    /// The guarantee of an accepted edge, measured: between consecutive configurations of
    /// the plan (the ends included), no centerline point, tip or length moves by more than
    /// the resolution (sampled at 9 configurations of each gap and 41 arc lengths), whether
    /// the gap lies in a split piece or not, and whether its steps are equal or graded. The
    /// test is stricter than the guarantee: it bounds the motion between two of a gap's 9
    /// configurations by their share of the gap in `t`, which a graded gap need not meet
    /// (its bounded speed varies along it by up to 2x) but these edges do, their true motion
    /// being well below the bound.
    #[test]
    fn consecutive_checked_configurations_are_within_resolution() {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[84]);
        let grid_stub = dexopt_common::anatomy::synthetic::build(0).unwrap();
        let grid = ClearanceGrid::new(&grid_stub);
        let (mut split, mut graded, mut gaps) = (0usize, 0usize, 0usize);
        for trial in 0..1500 {
            let (kin, qa, qb) = random_edge(&model, &mut rng, trial);
            let res = [0.5, 1.0, 2.0][trial % 3];
            let ec = EdgeChecker::new(&kin, &grid, res);
            let (sa, sb) = (kin.shape(&qa), kin.shape(&qb));
            match ec.piece(&qa, &sa, &qb, &sb, &EdgeChecker::delta(&qa, &qb), 0) {
                Piece::Split => split += 1,
                Piece::Steps { grade: Some(_), .. } => graded += 1,
                _ => {}
            }
            let mut chain = vec![qa];
            chain.extend(ec.plan(&kin, &qa, &sa, &qb, &sb));
            chain.push(qb);
            for w in chain.windows(2) {
                gaps += 1;
                let delta = EdgeChecker::delta(&w[0], &w[1]);
                let shapes: Vec<ArmShape> = (0..=8)
                    .map(|k| kin.shape(&EdgeChecker::at(&w[0], &delta, f64::from(k) / 8.0)))
                    .collect();
                for i in 0..shapes.len() {
                    for j in i + 1..shapes.len() {
                        let lim = res * (j - i) as f64 / 8.0 * (1.0 + 1e-9) + 1e-9;
                        assert_moved_within(&shapes[i], &shapes[j], lim, || {
                            format!("seed 84 trial {trial}")
                        });
                    }
                }
            }
        }
        assert!(
            split > 100 && graded > 100 && gaps > 20_000,
            "{split} split edges, {graded} graded, {gaps} gaps"
        );
    }
}
