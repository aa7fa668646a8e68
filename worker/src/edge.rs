//! Local paths between roadmap nodes: straight lines in configuration space (rotations along
//! the shorter arc), checked so that every configuration on an accepted edge is either
//! certified collision-free by the clearance field, or lies within `edge_resolution` mm of arm
//! motion of a configuration that was checked and found free.
//!
//! `D(qa, qb) = sum_j B_j |dq_j|` bounds how far any centerline point (at a fixed arc length)
//! moves between `qa` and `qb`, plus how far the arm's end extends (see `docs/MODEL.md` for
//! the per-joint constants `B_j`). The edge is split into `n = ceil(D / resolution)` equal
//! steps and bisected: a sub-interval whose two end configurations both have clearance at
//! least `r_max + 2 half_diagonal + D_sub / 2` at every sample point is certified free
//! (any configuration between them lies within `D_sub / 2` of one of them), otherwise its
//! midpoint is collision-checked with the full rule and both halves recurse, down to single
//! steps. When the *body* (the samples that are never within tip contact of the tip anywhere on
//! the edge) is clear by `r_max + 2 half_diagonal + D / 2` at both ends, it is certified for the
//! whole edge and the midpoints only check the tip region.

use dexopt_common::collision::{ClearanceGrid, CollisionRule};
use dexopt_common::kinematics::{ArmKinematics, ArmShape, SegmentLengths};
use dexopt_common::robot::{Config, wrap_angle};

/// The local-path checker of one arm under one design.
#[derive(Clone, Copy, Debug)]
pub struct EdgeChecker {
    design: dexopt_common::robot::Design,
    insertion_max: f64,
    pub resolution: f64,
    /// `r_max + 2 half_diagonal` of the certification test.
    cert_radius: f64,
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
        let d = self.displacement(qa, qb, &delta);
        let n = (d / self.resolution).ceil();
        if n <= 1.0 {
            return true;
        }
        let n = n.min(f64::from(u32::MAX / 2)) as u32;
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
        let cert = self.cert_radius + 0.5 * d;
        let from =
            if body > 0.0 && grid.clear_below(sa, body, cert) && grid.clear_below(sb, body, cert) {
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
        };
        self.bisect(&path, 0, sa, n, sb, stats)
    }

    /// Checks the configurations strictly between steps `i0` and `i1` (whose shapes are
    /// `s0`, `s1`, both free): certified at once if both ends are clear by enough, otherwise
    /// the midpoint is checked and both halves recurse (depth at most log2 n).
    fn bisect(
        &self,
        p: &Path<'_>,
        i0: u32,
        s0: &ArmShape,
        i1: u32,
        s1: &ArmShape,
        stats: &mut EdgeStats,
    ) -> bool {
        if i1 - i0 <= 1 {
            return true;
        }
        let half = 0.5 * p.step * f64::from(i1 - i0);
        if p.grid.clear_with_radius(s0, self.cert_radius + half)
            && p.grid.clear_with_radius(s1, self.cert_radius + half)
        {
            return true;
        }
        let mid = i0 + (i1 - i0) / 2;
        let qm = Self::at(p.qa, p.delta, f64::from(mid) / f64::from(p.n));
        let sm = p.kin.shape(&qm);
        stats.configurations += 1;
        if p.grid.collides_from(&sm, p.rule, p.from) {
            return false;
        }
        self.bisect(p, i0, s0, mid, &sm, stats) && self.bisect(p, mid, &sm, i1, s1, stats)
    }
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use dexopt_common::collision::CollisionRule;
    use dexopt_common::rng::Stream;
    use dexopt_common::robot::{Arm, Design, RobotModel};
    use nalgebra::Vector3;

    /// The displacement bound really bounds the motion of every centerline point at a fixed
    /// arc length, and the extension of the arm's end, along straight-line paths.
    #[test]
    fn displacement_bound_holds() {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[81]);
        let grid_stub = dexopt_common::anatomy::synthetic::build(0).unwrap();
        let grid = ClearanceGrid::new(&grid_stub);
        for trial in 0..3000 {
            let arm = if trial % 2 == 0 {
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
            let kin = ArmKinematics::new(&model, arm, d);
            let ec = EdgeChecker::new(&kin, &grid, 0.5);
            let qa = kin.limits.sample(&mut rng);
            let mut qb = kin.limits.sample(&mut rng);
            // Mostly short edges, like roadmap neighbours and walk steps.
            let f = [1.0, 0.1, 0.01][trial % 3];
            let da = EdgeChecker::delta(&qa, &qb);
            qb = EdgeChecker::at(&qa, &da, f);
            let delta = EdgeChecker::delta(&qa, &qb);
            let bound = ec.displacement(&qa, &qb, &delta);
            let sa = kin.shape(&qa);
            for k in 1..=20 {
                let t = k as f64 / 20.0;
                let qt = EdgeChecker::at(&qa, &delta, t);
                let st = kin.shape(&qt);
                let lim = bound * t + 1e-9;
                for j in 0..=40 {
                    let s = sa.length().min(st.length()) * j as f64 / 40.0;
                    let (pa, pt): (Vector3<f64>, Vector3<f64>) = (sa.point_at(s), st.point_at(s));
                    assert!(
                        (pa - pt).norm() <= lim,
                        "seed 81 trial {trial}: moved {} > {lim}",
                        (pa - pt).norm()
                    );
                }
                assert!((st.length() - sa.length()).abs() <= lim);
            }
        }
    }

    /// Oracle: bisection with certification accepts an edge exactly when every one of its
    /// `n - 1` interior resolution steps passes the full collision rule.
    #[test]
    fn bisection_equals_checking_every_step() {
        let model = RobotModel::default();
        let mut rng = Stream::new(&[82]);
        let rule = CollisionRule::default();
        let (mut accepted, mut rejected) = (0, 0);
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
                let kin = ArmKinematics::new(
                    &model,
                    if trials % 2 == 0 {
                        Arm::Left
                    } else {
                        Arm::Right
                    },
                    d,
                );
                let ec = EdgeChecker::new(&kin, &grid, 1.0);
                let qa = kin.limits.sample(&mut rng);
                let mut qb = qa;
                let scale = [0.02, 0.1, 0.5][trials % 3];
                for i in 0..6 {
                    qb[i] += scale * rng.range(-1.0, 1.0) * (kin.limits.hi[i] - kin.limits.lo[i]);
                }
                kin.limits.clamp(&mut qb);
                let (sa, sb) = (kin.shape(&qa), kin.shape(&qb));
                if grid.collides(&sa, &rule) || grid.collides(&sb, &rule) {
                    continue;
                }
                trials += 1;
                let delta = EdgeChecker::delta(&qa, &qb);
                let dist = ec.displacement(&qa, &qb, &delta);
                let steps = (dist / ec.resolution).ceil().max(1.0) as u32;
                let brute = (1..steps).all(|i| {
                    let q = EdgeChecker::at(&qa, &delta, f64::from(i) / f64::from(steps));
                    !grid.collides(&kin.shape(&q), &rule)
                });
                let mut stats = EdgeStats::default();
                let got = ec.check(&kin, &grid, &rule, &qa, &sa, &qb, &sb, &mut stats);
                assert_eq!(
                    got, brute,
                    "seed 82 anatomy {n} trial {trials}: qa={qa:?} qb={qb:?}"
                );
                if got { accepted += 1 } else { rejected += 1 }
            }
        }
        assert!(
            accepted > 500 && rejected > 100,
            "{accepted} accepted, {rejected} rejected"
        );
    }
}
