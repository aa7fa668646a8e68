//! Forward kinematics of one arm (SPEC section 1): exposed segment lengths, the tip ray,
//! points of the exposed centerline, and the analytic end-effector Jacobian `dx/dq`.
//!
//! Every transcendental function comes from the pure-Rust `libm` crate so that results are
//! bit-identical across CPUs. Bending uses half-angle forms (`1 - cos t = 2 sin^2(t/2)`), which
//! are stable as the curvature goes to zero without a separate straight-segment branch.

use nalgebra::{Matrix3, Matrix3x6, Vector3};
use serde::Serialize;

use crate::robot::{Arm, ArmParams, Config, Design, JointLimits, RobotModel};
use crate::trig::sincos;

/// Exposed lengths of the three segments, and which of them move with `q1` / `q4`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SegmentLengths {
    /// Outer-pair bending section (A).
    pub a: f64,
    /// Outer-pair straight section (B).
    pub b: f64,
    /// Inner-pair bending section (C).
    pub c: f64,
    /// `d lA / d q1` (0 or 1).
    pub da_dq1: f64,
    /// `d lB / d q1` (0 or 1).
    pub db_dq1: f64,
    /// `d lC / d q1` (0 or 1).
    pub dc_dq1: f64,
    /// `d lC / d q4` (0 or 1).
    pub dc_dq4: f64,
}

impl SegmentLengths {
    /// SPEC section 1, exactly: `r1 = insertion_max - q1`, `lA = max(0, d1 - r1)`,
    /// `lB = clamp(d1 + d2 - r1, 0, d2)`, `lC_full = max(0, d3 - (d2 - q4))`,
    /// `lC = max(0, lC_full + min(0, d1 + d2 - r1))`. Derivatives are one-sided at the kinks
    /// (taken from the side where the clamp is inactive only when strictly inside).
    pub fn new(design: &Design, q1: f64, q4: f64, insertion_max: f64) -> Self {
        let [ea, eb, ec_full, ec] = Self::arguments(design, q1, q4, insertion_max);
        let a = ea.max(0.0);
        let b = eb.clamp(0.0, design.d2);
        let c = ec.max(0.0);
        let ind = |cond: bool| if cond { 1.0 } else { 0.0 };
        Self {
            a,
            b,
            c,
            da_dq1: ind(ea > 0.0),
            db_dq1: ind(eb > 0.0 && eb < design.d2),
            dc_dq1: ind(ec > 0.0 && eb < 0.0),
            dc_dq4: ind(ec > 0.0 && ec_full > 0.0),
        }
    }

    /// The arguments of the formula's kinks: `d1 - r1`, `d1 + d2 - r1`, `lC_full`'s and
    /// `lC`'s before clamping (all affine in `(q1, q4)` on each branch).
    #[inline]
    fn arguments(design: &Design, q1: f64, q4: f64, insertion_max: f64) -> [f64; 4] {
        let r1 = insertion_max - q1;
        let ea = design.d1 - r1;
        let eb = design.d1 + design.d2 - r1;
        let ec_full = design.d3 - (design.d2 - q4);
        let ec = ec_full.max(0.0) + eb.min(0.0);
        [ea, eb, ec_full, ec]
    }

    /// Which branch of every kink of the length formula `(q1, q4)` lies on. Each branch is an
    /// intersection of half-planes, so a straight path whose two ends share the key stays on
    /// it, and there every length is one affine function of the path parameter.
    #[inline]
    pub fn branch(design: &Design, q1: f64, q4: f64, insertion_max: f64) -> u8 {
        let [ea, eb, ec_full, ec] = Self::arguments(design, q1, q4, insertion_max);
        u8::from(ea > 0.0)
            | u8::from(eb > 0.0) << 1
            | u8::from(eb < design.d2) << 2
            | u8::from(ec_full > 0.0) << 3
            | u8::from(ec > 0.0) << 4
    }

    /// Total exposed length `L`.
    pub fn total(&self) -> f64 {
        self.a + self.b + self.c
    }
}

/// Planar constant-curvature arc in the local x-z plane: the point at arc length `t` and the
/// half-angle sine/cosine it was computed from.
// (Always inlined: `point_at` places every sample point through it, and as an out-of-line
// call it costs more than its argument reduction saves.)
#[inline(always)]
fn planar(k: f64, t: f64) -> (f64, f64) {
    let theta = k * t;
    if theta.abs() < 1e-9 {
        // Series; the neglected terms are below 1e-18 relative.
        (0.5 * k * t * t, t)
    } else {
        let (sh, ch) = sincos(0.5 * theta);
        (2.0 * sh * sh / k, 2.0 * sh * ch / k)
    }
}

/// An arc's points at the local arc lengths `t0 + i h`, `i = 0 .. count` (`planar` at each,
/// mapped by `map`), given to `visit` with `i`, the half-angle sine and cosine advanced by the
/// angle-addition formulas.
#[inline]
fn arc_points(
    arc: &Arc,
    t0: f64,
    h: f64,
    count: usize,
    map: impl Fn(Vector3<f64>) -> Vector3<f64>,
    mut visit: impl FnMut(usize, Vector3<f64>),
) {
    let k = arc.k;
    let (mut sh, mut ch) = sincos(0.5 * k * t0);
    let (ds, dc) = sincos(0.5 * k * h);
    // (These points need not have `point_at`'s bits: a product for the two quotients.)
    let two_over_k = 2.0 / k;
    for i in 0..count {
        let t = t0 + i as f64 * h;
        if i > 0 {
            (sh, ch) = (sh * dc + ch * ds, ch * dc - sh * ds);
        }
        let theta = k * t;
        let (x, z) = if theta.abs() < 1e-9 {
            (0.5 * k * t * t, t)
        } else {
            (sh * sh * two_over_k, sh * ch * two_over_k)
        };
        visit(i, map(Vector3::new(arc.cos_phi * x, arc.sin_phi * x, z)));
    }
}

/// `(1 - cos t, sin t, cos t)` for `t = k l`, stable for small `t`.
#[inline]
fn bend(theta: f64) -> (f64, f64, f64) {
    if theta.abs() < 1e-9 {
        (0.5 * theta * theta, theta, 1.0 - 0.5 * theta * theta)
    } else {
        let (sh, ch) = sincos(0.5 * theta);
        let v = 2.0 * sh * sh;
        (v, 2.0 * sh * ch, 1.0 - v)
    }
}

/// One constant-curvature segment `T(k, phi, l) = Rz(phi) Tarc(k, l) Rz(-phi)`.
#[derive(Clone, Copy, Debug)]
pub struct Arc {
    pub k: f64,
    pub cos_phi: f64,
    pub sin_phi: f64,
    pub len: f64,
}

impl Arc {
    #[inline]
    fn new(k: f64, phi: f64, len: f64) -> Self {
        let (sin_phi, cos_phi) = sincos(phi);
        Self {
            k,
            cos_phi,
            sin_phi,
            len,
        }
    }

    /// The point at arc length `t` in the segment's base frame.
    #[inline(always)]
    pub fn point(&self, t: f64) -> Vector3<f64> {
        let (x, z) = planar(self.k, t);
        Vector3::new(self.cos_phi * x, self.sin_phi * x, z)
    }

    /// The point and the unit tangent at arc length `t` in the segment's base frame.
    #[inline]
    pub fn point_tangent(&self, t: f64) -> (Vector3<f64>, Vector3<f64>) {
        let theta = self.k * t;
        // `planar` and `bend` from one half-angle sine and cosine.
        let (x, z, s, c) = if theta.abs() < 1e-9 {
            (0.5 * theta * t, t, theta, 1.0 - 0.5 * theta * theta)
        } else {
            let (sh, ch) = sincos(0.5 * theta);
            let v = 2.0 * sh * sh;
            let w = 2.0 * sh * ch;
            (v / self.k, w / self.k, w, 1.0 - v)
        };
        (
            Vector3::new(self.cos_phi * x, self.sin_phi * x, z),
            Vector3::new(self.cos_phi * s, self.sin_phi * s, c),
        )
    }

    /// The end point and the end rotation, from one half-angle sine and cosine: bit for bit
    /// `(self.point(self.len), self.rotation())`, which compute the same one twice (the
    /// shape of every configuration needs both, for both arcs).
    #[inline]
    pub fn end(&self) -> (Vector3<f64>, Matrix3<f64>) {
        let (k, t) = (self.k, self.len);
        let theta = k * t;
        // `planar(k, t)` and `bend(theta)`, sharing their `sincos`.
        let (x, z, v, s, c) = if theta.abs() < 1e-9 {
            (
                0.5 * k * t * t,
                t,
                0.5 * theta * theta,
                theta,
                1.0 - 0.5 * theta * theta,
            )
        } else {
            let (sh, ch) = sincos(0.5 * theta);
            let v = 2.0 * sh * sh;
            (
                2.0 * sh * sh / k,
                2.0 * sh * ch / k,
                v,
                2.0 * sh * ch,
                1.0 - v,
            )
        };
        let (cp, sp) = (self.cos_phi, self.sin_phi);
        (
            Vector3::new(cp * x, sp * x, z),
            Self::rotation_from(cp, sp, v, s, c),
        )
    }

    /// The rotation at the end of the segment, `Rz(phi) Ry(k l) Rz(-phi)`.
    #[inline]
    pub fn rotation(&self) -> Matrix3<f64> {
        let (v, s, c) = bend(self.k * self.len);
        Self::rotation_from(self.cos_phi, self.sin_phi, v, s, c)
    }

    #[inline]
    fn rotation_from(cp: f64, sp: f64, v: f64, s: f64, c: f64) -> Matrix3<f64> {
        Matrix3::new(
            1.0 - cp * cp * v,
            -cp * sp * v,
            cp * s,
            -cp * sp * v,
            1.0 - sp * sp * v,
            sp * s,
            -cp * s,
            -sp * s,
            c,
        )
    }

    /// `d point(len) / d l`: the unit tangent at the end, in the segment's base frame.
    #[inline]
    fn d_dl(&self) -> Vector3<f64> {
        let (_, s, c) = bend(self.k * self.len);
        Vector3::new(self.cos_phi * s, self.sin_phi * s, c)
    }

    /// `d point(len) / d k`, stable as `k l -> 0`.
    #[inline]
    fn d_dk(&self) -> Vector3<f64> {
        let l = self.len;
        let (a, b) = dk_coefficients(self.k * l);
        let x = l * l * a;
        Vector3::new(self.cos_phi * x, self.sin_phi * x, l * l * b)
    }

    /// The unit vector `Rz(phi) e_y` about which the segment bends.
    #[inline]
    fn bend_axis(&self) -> Vector3<f64> {
        Vector3::new(-self.sin_phi, self.cos_phi, 0.0)
    }
}

/// `(t sin t - 1 + cos t) / t^2` and `(t cos t - sin t) / t^2`: `d P / d k = l^2 (a, 0, b)`.
/// A Taylor series below `|t| = 0.05` (truncation below 1e-16), the closed form above.
#[inline]
fn dk_coefficients(t: f64) -> (f64, f64) {
    if t.abs() < 0.05 {
        dk_series(t)
    } else {
        dk_closed(t)
    }
}

#[inline]
fn dk_series(t: f64) -> (f64, f64) {
    let t2 = t * t;
    (
        0.5 - t2 / 8.0 + t2 * t2 / 144.0 - t2 * t2 * t2 / 5760.0,
        t * (-1.0 / 3.0 + t2 / 30.0 - t2 * t2 / 840.0),
    )
}

#[inline]
fn dk_closed(t: f64) -> (f64, f64) {
    let (s, c) = sincos(t);
    ((t * s - 1.0 + c) / (t * t), (t * c - s) / (t * t))
}

/// `e_z x v`.
#[inline]
fn ez_cross(v: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(-v.y, v.x, 0.0)
}

/// The end-effector ray in the scope frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TipRay {
    pub tip: [f64; 3],
    pub tangent: [f64; 3],
}

/// One sample of the exposed centerline.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CenterlinePoint {
    /// Arc length from the scope face, mm.
    pub s: f64,
    /// Position in the scope frame, mm.
    pub position: [f64; 3],
    /// Tube radius at this point, mm.
    pub radius: f64,
}

/// One arm under one design: everything needed to evaluate configurations.
#[derive(Clone, Copy, Debug)]
pub struct ArmKinematics {
    pub arm: Arm,
    pub params: ArmParams,
    pub design: Design,
    pub insertion_max: f64,
    pub limits: JointLimits,
}

impl ArmKinematics {
    pub fn new(model: &RobotModel, arm: Arm, design: Design) -> Self {
        let params = *model.arm(arm);
        Self {
            arm,
            params,
            design,
            insertion_max: model.insertion_max,
            limits: JointLimits::new(&params, &design, model.insertion_max),
        }
    }

    /// The arm's shape at `q`: segment transforms and the tip ray.
    #[inline]
    pub fn shape(&self, q: &Config) -> ArmShape {
        let len = SegmentLengths::new(&self.design, q[0], q[3], self.insertion_max);
        let base = Vector3::new(self.params.channel[0], self.params.channel[1], 0.0);
        let arc_a = Arc::new(q[2], q[1], len.a);
        let arc_c = Arc::new(q[5], q[4], len.c);
        let (pa, rot_a) = arc_a.end();
        let a_end = base + pa;
        let b_end = a_end + rot_a.column(2) * len.b;
        let (pc, rot_c) = arc_c.end();
        let tip = b_end + rot_a * pc;
        let tangent = rot_a * rot_c.column(2);
        ArmShape {
            len,
            base,
            arc_a,
            arc_c,
            rot_a,
            a_end,
            b_end,
            tip,
            tangent,
            outer_radius: self.params.outer_radius,
            inner_radius: self.params.inner_radius,
        }
    }

    /// The tip ray at `q`.
    pub fn tip_ray(&self, q: &Config) -> TipRay {
        let s = self.shape(q);
        TipRay {
            tip: s.tip.into(),
            tangent: s.tangent.into(),
        }
    }

    /// The analytic end-effector Jacobian `dx/dq` (3 x 6) at `q`.
    pub fn jacobian(&self, q: &Config) -> Matrix3x6<f64> {
        Self::jacobian_at(&self.shape(q))
    }

    /// The Jacobian from an already evaluated shape (no repeated forward kinematics).
    pub fn jacobian_at(sh: &ArmShape) -> Matrix3x6<f64> {
        let a = &sh.arc_a;
        let c = &sh.arc_c;
        let l = &sh.len;
        let p_a = sh.a_end - sh.base;
        let p_c = c.point(l.c);
        // Everything distal of segment A, in A's end frame, then rotated to the scope frame.
        let w = Vector3::new(0.0, 0.0, l.b) + p_c;
        let rw = sh.rot_a * w;
        let u_a = a.bend_axis();
        let rz_c_dl = c.d_dl();

        let dq2 = ez_cross(&p_a) + ez_cross(&rw) - sh.rot_a * ez_cross(&w);
        let dq3 = a.d_dk() + u_a.cross(&rw) * l.a;
        let dq5 = sh.rot_a * ez_cross(&p_c);
        let dq6 = sh.rot_a * c.d_dk();
        let dq1 = (a.d_dl() + u_a.cross(&rw) * a.k) * l.da_dq1
            + sh.rot_a.column(2) * l.db_dq1
            + sh.rot_a * rz_c_dl * l.dc_dq1;
        let dq4 = sh.rot_a * rz_c_dl * l.dc_dq4;
        Matrix3x6::from_columns(&[dq1, dq2, dq3, dq4, dq5, dq6])
    }
}

/// A configuration's evaluated shape.
#[derive(Clone, Copy, Debug)]
pub struct ArmShape {
    pub len: SegmentLengths,
    pub base: Vector3<f64>,
    pub arc_a: Arc,
    pub arc_c: Arc,
    pub rot_a: Matrix3<f64>,
    pub a_end: Vector3<f64>,
    pub b_end: Vector3<f64>,
    /// End-effector position, scope frame.
    pub tip: Vector3<f64>,
    /// End-effector tangent (unit), scope frame.
    pub tangent: Vector3<f64>,
    pub outer_radius: f64,
    pub inner_radius: f64,
}

impl ArmShape {
    /// Total exposed length `L`.
    #[inline]
    pub fn length(&self) -> f64 {
        self.len.total()
    }

    /// The centerline point at arc length `s` from the scope face, for `0 <= s < L`. The tip
    /// (`s = L`) is [`ArmShape::tip`]: it is computed once, by the chain of transforms.
    #[inline(always)]
    pub fn point_at(&self, s: f64) -> Vector3<f64> {
        let la = self.len.a;
        let lab = la + self.len.b;
        if s <= la {
            self.base + self.arc_a.point(s)
        } else if s <= lab {
            self.a_end + self.rot_a.column(2) * (s - la)
        } else {
            self.b_end + self.rot_a * self.arc_c.point(s - lab)
        }
    }

    /// The centerline points at the knots `s_j = j h`, `j = 1 ..= m`, `h = end / m`
    /// (`0 < end <= L`, `m <= out.len()`), written to `out[j - 1]`: [`Self::point_at`] at
    /// each knot, but with the half-angle sines and cosines of each arc advanced by the
    /// angle-addition formulas from the arc's first knot, so three `sincos` per shape instead
    /// of one per knot. The recurrence's rounding grows with the knot count; positions agree
    /// with `point_at` to well under 1e-9 mm for the knot counts of arms up to a metre
    /// (`uniform_points_match_point_at`), which is what the edge checker's bounds allow for.
    pub fn uniform_points(&self, end: f64, m: u32, out: &mut [Vector3<f64>]) {
        self.uniform_points_each(end, m, |j, p| out[j - 1] = p);
    }

    /// [`Self::uniform_points`], each point given to `visit` with its knot number `j` (in
    /// increasing order) instead of stored.
    #[inline]
    pub fn uniform_points_each(
        &self,
        end: f64,
        m: u32,
        mut visit: impl FnMut(usize, Vector3<f64>),
    ) {
        let la = self.len.a;
        let lab = la + self.len.b;
        let h = end / f64::from(m);
        let m = m as usize;
        let knot = |j: usize| if j == m { end } else { j as f64 * h };
        // Knots `1 ..= a_end` lie on A, then up to `b_end` on B, the rest on C.
        let mut j = 1;
        while j <= m && knot(j) <= la {
            j += 1;
        }
        let a_end = j - 1;
        while j <= m && knot(j) <= lab {
            j += 1;
        }
        let b_end = j - 1;
        if a_end >= 1 {
            let base = self.base;
            arc_points(
                &self.arc_a,
                h,
                h,
                a_end,
                |p| base + p,
                |i, p| visit(1 + i, p),
            );
        }
        let dir = self.rot_a.column(2).into_owned();
        for j in a_end + 1..=b_end {
            visit(j, self.a_end + dir * (knot(j) - la));
        }
        if b_end < m {
            let (b, r) = (self.b_end, self.rot_a);
            arc_points(
                &self.arc_c,
                knot(b_end + 1) - lab,
                h,
                m - b_end,
                |p| b + r * p,
                |i, p| visit(b_end + 1 + i, p),
            );
        }
    }

    /// The centerline point and unit tangent at arc length `s`, `0 <= s <= L`.
    #[inline]
    pub fn point_tangent_at(&self, s: f64) -> (Vector3<f64>, Vector3<f64>) {
        let la = self.len.a;
        let lab = la + self.len.b;
        if s <= la {
            let (p, t) = self.arc_a.point_tangent(s);
            (self.base + p, t)
        } else if s <= lab {
            let t = self.rot_a.column(2).into_owned();
            (self.a_end + t * (s - la), t)
        } else {
            let (p, t) = self.arc_c.point_tangent(s - lab);
            (self.b_end + self.rot_a * p, self.rot_a * t)
        }
    }

    /// The tube radius at arc length `s`: outer on A and B (their shared end included),
    /// inner on C. If the outer pair is entirely inside the scope, everything is inner.
    #[inline]
    pub fn radius_at(&self, s: f64) -> f64 {
        let lab = self.len.a + self.len.b;
        if lab > 0.0 && s <= lab {
            self.outer_radius
        } else {
            self.inner_radius
        }
    }

    /// Samples the exposed centerline at `s = 0, h, 2h, ... < L` and at `L` (SPEC section 2).
    pub fn centerline(&self, h: f64, out: &mut Vec<CenterlinePoint>) {
        out.clear();
        let total = self.length();
        let mut i = 0u32;
        loop {
            let s = f64::from(i) * h;
            if s >= total {
                break;
            }
            out.push(CenterlinePoint {
                s,
                position: self.point_at(s).into(),
                radius: self.radius_at(s),
            });
            i += 1;
        }
        out.push(CenterlinePoint {
            s: total,
            position: self.tip.into(),
            radius: self.radius_at(total),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;
    use std::f64::consts::PI;

    fn kin(arm: Arm, d: [f64; 3]) -> ArmKinematics {
        ArmKinematics::new(&RobotModel::default(), arm, Design::new(d).unwrap())
    }

    #[test]
    fn segment_lengths_follow_the_spec() {
        let d = Design::new([20.0, 30.0, 40.0]).unwrap();
        // Fully retracted (q1 = 0, r1 = 28): lA = 0, lB = 22, lC_full = 10, lC = 10.
        let l = SegmentLengths::new(&d, 0.0, 0.0, 28.0);
        assert_eq!((l.a, l.b, l.c), (0.0, 22.0, 10.0));
        // Fully inserted: lA = 20, lB = 30, q4 = d2: lC = 40.
        let l = SegmentLengths::new(&d, 28.0, 30.0, 28.0);
        assert_eq!((l.a, l.b, l.c), (20.0, 30.0, 40.0));
        // Outer tip inside the scope: d1 + d2 - r1 = 5 + 5 - 28 = -18; lC_full = 40 - 5 = 35.
        let d = Design::new([5.0, 5.0, 40.0]).unwrap();
        let l = SegmentLengths::new(&d, 0.0, 0.0, 28.0);
        assert_eq!((l.a, l.b, l.c), (0.0, 0.0, 17.0));
        assert_eq!(l.dc_dq1, 1.0);
    }

    #[test]
    fn straight_configuration_is_a_line_along_z() {
        let k = kin(Arm::Left, [20.0, 30.0, 40.0]);
        let r = k.tip_ray(&[28.0, 0.3, 0.0, 30.0, -1.0, 0.0]);
        assert!((r.tip[0] + 3.5).abs() < 1e-12 && r.tip[1].abs() < 1e-12);
        assert!((r.tip[2] - 90.0).abs() < 1e-12);
        assert_eq!(r.tangent, [0.0, 0.0, 1.0]);
    }

    #[test]
    fn single_arc_closed_form() {
        // Only segment A exposed and bent by a quarter circle: tip at (R, 0, R) from the base,
        // tangent along +x (phi = 0), rotated by phi about z.
        let k = kin(Arm::Right, [40.0, 0.0, 0.0]);
        let kappa = PI / 2.0 / 40.0;
        for phi in [0.0, 0.7, -2.0] {
            let r = k.tip_ray(&[28.0, phi, kappa, 0.0, 0.0, 0.0]);
            let rad = 1.0 / kappa;
            let (s, c) = (f64::sin(phi), f64::cos(phi));
            let want = [3.5 + c * rad, s * rad, rad];
            for i in 0..3 {
                assert!((r.tip[i] - want[i]).abs() < 1e-9, "{r:?} {want:?}");
            }
            assert!((r.tangent[0] - c).abs() < 1e-12 && (r.tangent[1] - s).abs() < 1e-12);
            assert!(r.tangent[2].abs() < 1e-12);
        }
    }

    #[test]
    fn inner_rotation_is_in_the_untwisted_frame() {
        // With A straight, rotating A (q2) must not change the effect of q5.
        let k = kin(Arm::Left, [10.0, 20.0, 40.0]);
        let a = k.tip_ray(&[28.0, 0.0, 0.0, 20.0, 1.0, 0.05]);
        let b = k.tip_ray(&[28.0, 2.5, 0.0, 20.0, 1.0, 0.05]);
        for i in 0..3 {
            assert!((a.tip[i] - b.tip[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn centerline_is_continuous_and_ends_at_the_tip() {
        let k = kin(Arm::Left, [30.0, 20.0, 35.0]);
        let mut rng = Stream::new(&[11]);
        let mut pts = Vec::new();
        for _ in 0..500 {
            let q = k.limits.sample(&mut rng);
            let sh = k.shape(&q);
            sh.centerline(0.5, &mut pts);
            let last = pts.last().unwrap();
            assert_eq!(last.s, sh.length());
            // Consecutive samples are at most their arc-length difference apart.
            for w in pts.windows(2) {
                let d = Vector3::from(w[1].position) - Vector3::from(w[0].position);
                assert!(d.norm() <= w[1].s - w[0].s + 1e-9);
            }
            // The point just below the tip, evaluated piecewise, approaches the chained tip.
            let near = sh.point_at(sh.length() * (1.0 - 1e-12));
            assert!((near - sh.tip).norm() < 1e-9);
            assert!((sh.tangent.norm() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn tip_equals_point_by_point_integration() {
        // Independent oracle: integrate the tangent of each segment numerically.
        let k = kin(Arm::Right, [25.0, 15.0, 30.0]);
        let mut rng = Stream::new(&[12]);
        for _ in 0..50 {
            let q = k.limits.sample(&mut rng);
            let sh = k.shape(&q);
            let n = 20_000;
            let mut p = sh.base;
            let mut r = Matrix3::identity();
            let l = sh.len;
            for (kappa, phi, len) in [(q[2], q[1], l.a), (0.0, 0.0, l.b), (q[5], q[4], l.c)] {
                let ds = len / n as f64;
                let axis = Vector3::new(-phi.sin(), phi.cos(), 0.0);
                let step = nalgebra::Rotation3::from_axis_angle(
                    &nalgebra::Unit::new_normalize(axis),
                    kappa * ds,
                );
                let half = nalgebra::Rotation3::from_axis_angle(
                    &nalgebra::Unit::new_normalize(axis),
                    kappa * ds / 2.0,
                );
                for _ in 0..n {
                    // midpoint rule on the tangent
                    p += r * (half * Vector3::z()) * ds;
                    r *= step.matrix();
                }
            }
            assert!((p - sh.tip).norm() < 1e-6, "{p} vs {}", sh.tip);
            assert!((r * Vector3::z() - sh.tangent).norm() < 1e-9);
        }
    }

    #[test]
    fn jacobian_matches_central_differences() {
        let mut rng = Stream::new(&[13]);
        let mut checked = 0;
        for trial in 0..400 {
            let arm = if trial % 2 == 0 {
                Arm::Left
            } else {
                Arm::Right
            };
            let d = [
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
            ];
            let k = kin(arm, d);
            let q = k.limits.sample(&mut rng);
            let h = 1e-6;
            // Skip configurations within 2h of a length kink (one-sided derivatives there).
            let kinks = |q1: f64, q4: f64| {
                let r1 = 28.0 - q1;
                let des = &k.design;
                let e = [
                    des.d1 - r1,
                    des.d1 + des.d2 - r1,
                    des.d1 + des.d2 - r1 - des.d2,
                    des.d3 - (des.d2 - q4),
                    (des.d3 - (des.d2 - q4)).max(0.0) + (des.d1 + des.d2 - r1).min(0.0),
                ];
                e.iter().any(|v| v.abs() < 1e-4)
            };
            if kinks(q[0], q[3]) {
                continue;
            }
            let jac = k.jacobian(&q);
            for j in 0..6 {
                let mut qp = q;
                let mut qm = q;
                qp[j] += h;
                qm[j] -= h;
                let fd = (Vector3::from(k.tip_ray(&qp).tip) - Vector3::from(k.tip_ray(&qm).tip))
                    / (2.0 * h);
                let an = jac.column(j);
                let scale = 1.0 + an.norm();
                assert!(
                    (fd - an).norm() < 1e-5 * scale,
                    "seed 13 trial {trial} column {j}: analytic {an} fd {fd} at q={q:?} d={d:?}"
                );
            }
            checked += 1;
        }
        assert!(checked > 300);
    }

    #[test]
    fn curvature_derivative_series_joins_the_closed_form() {
        for t in [0.03, 0.049, 0.05, 0.051, 0.08, -0.05, -0.0499] {
            let (a1, b1) = dk_series(t);
            let (a2, b2) = dk_closed(t);
            assert!((a1 - a2).abs() < 1e-12 && (b1 - b2).abs() < 1e-12, "t={t}");
        }
        assert_eq!(dk_series(0.0), (0.5, 0.0));
    }

    /// On one branch of the length formula every segment length is affine along a straight
    /// path in `(q1, q4)`: the premise of the edge checker's second-order bound.
    #[test]
    fn lengths_are_affine_between_ends_on_one_branch() {
        let mut rng = Stream::new(&[17]);
        let mut same = 0;
        for trial in 0..20_000 {
            let d = Design::new([
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
            ])
            .unwrap();
            let a = (rng.range(0.0, 28.0), rng.range(0.0, d.d2));
            let f = [1.0, 0.1, 0.01][trial % 3];
            let b = (
                a.0 + f * (rng.range(0.0, 28.0) - a.0),
                a.1 + f * (rng.range(0.0, d.d2) - a.1),
            );
            if SegmentLengths::branch(&d, a.0, a.1, 28.0)
                != SegmentLengths::branch(&d, b.0, b.1, 28.0)
            {
                continue;
            }
            same += 1;
            let (la, lb) = (
                SegmentLengths::new(&d, a.0, a.1, 28.0),
                SegmentLengths::new(&d, b.0, b.1, 28.0),
            );
            for k in 1..10 {
                let t = k as f64 / 10.0;
                let l = SegmentLengths::new(&d, a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), 28.0);
                for (x, xa, xb) in [(l.a, la.a, lb.a), (l.b, la.b, lb.b), (l.c, la.c, lb.c)] {
                    assert!(
                        (x - (xa + t * (xb - xa))).abs() < 1e-9,
                        "seed 17 trial {trial} t {t}: {l:?} between {la:?} and {lb:?}"
                    );
                }
            }
        }
        assert!(same > 15_000, "{same}");
    }

    /// Left and right arms in turn, under a random design.
    fn random_arm(rng: &mut Stream, trial: usize) -> ArmKinematics {
        let arm = if trial.is_multiple_of(2) {
            Arm::Left
        } else {
            Arm::Right
        };
        kin(
            arm,
            [
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
            ],
        )
    }

    /// `point_tangent_at` agrees with `point_at`, its tangent with a central difference of
    /// it, and it ends at the tip.
    #[test]
    fn point_tangent_matches_points_and_their_derivative() {
        let mut rng = Stream::new(&[19]);
        for trial in 0..500 {
            let k = random_arm(&mut rng, trial);
            let q = k.limits.sample(&mut rng);
            let sh = k.shape(&q);
            let total = sh.length();
            let (p, _) = sh.point_tangent_at(total);
            assert!((p - sh.tip).norm() < 1e-9, "seed 19 trial {trial}");
            for j in 1..50 {
                let s = total * j as f64 / 50.0;
                let (p, t) = sh.point_tangent_at(s);
                assert!((p - sh.point_at(s)).norm() < 1e-12, "seed 19 trial {trial}");
                let h = 1e-5;
                let fd = (sh.point_at((s + h).min(total)) - sh.point_at(s - h))
                    / ((s + h).min(total) - s + h);
                assert!((t.norm() - 1.0).abs() < 1e-12);
                assert!(
                    (t - fd).norm() < 1e-6,
                    "seed 19 trial {trial} s {s}: {t} vs {fd}"
                );
            }
        }
    }

    #[test]
    fn arc_end_is_point_and_rotation_bit_for_bit() {
        let mut rng = Stream::new(&[23]);
        for trial in 0..5000 {
            let k = match trial % 5 {
                0 => 0.0,
                1 => rng.range(-1e-10, 1e-10),
                _ => rng.range(-0.2, 0.2),
            };
            let arc = Arc::new(k, rng.range(-PI, PI), rng.range(0.0, 60.0));
            let (p, r) = arc.end();
            let (p0, r0) = (arc.point(arc.len), arc.rotation());
            for (x, y) in p.iter().chain(r.iter()).zip(p0.iter().chain(r0.iter())) {
                assert_eq!(x.to_bits(), y.to_bits(), "seed 23 trial {trial}");
            }
        }
    }

    #[test]
    fn uniform_points_match_point_at() {
        // Random shapes (straight and nearly straight arcs among them), knot counts up to 64,
        // ends short of and at the arm's length: within 1e-11 mm of the direct evaluation.
        let mut rng = Stream::new(&[29]);
        let mut out = [Vector3::zeros(); 64];
        let mut worst = 0.0f64;
        for trial in 0..3000 {
            let k = random_arm(&mut rng, trial);
            let mut q = k.limits.sample(&mut rng);
            match trial % 6 {
                0 => q[2] = 0.0,
                1 => q[5] = 1e-12,
                _ => {}
            }
            let sh = k.shape(&q);
            let end = if trial % 3 == 0 {
                sh.length()
            } else {
                sh.length() * rng.range(0.05, 1.0)
            };
            if end <= 0.0 {
                continue;
            }
            let m = 1 + rng.below(64) as u32;
            sh.uniform_points(end, m, &mut out[..m as usize]);
            for j in 1..=m {
                let s = if j == m {
                    end
                } else {
                    end * f64::from(j) / f64::from(m)
                };
                let e = (out[j as usize - 1] - sh.point_at(s)).norm();
                worst = worst.max(e);
                assert!(e < 1e-11, "seed 29 trial {trial} knot {j}/{m}: {e} mm");
            }
        }
        assert!(
            worst > 0.0,
            "the recurrence should differ from point_at somewhere"
        );
    }
}
