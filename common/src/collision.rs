//! The collision rule of SPEC section 2, point by point and accelerated.
//!
//! The exposed centerline is sampled at `s = 0, h, 2h, ... < L` and at the tip `L`, `h` half the
//! smallest voxel spacing. A point needs `clearance = EDT(voxel) - spacing/2 >= r(s)` (the tube
//! radius there), or only `>= 0` within `tip_contact` of the tip. Outside the grid is tissue.
//!
//! The accelerated check gives exactly the same verdict. It tests the tip first (most random
//! configurations fail there), then walks the samples and skips those that cannot fail: if the
//! point at `s_i` has `EDT(v_i) = e`, every point within arc length `delta` of it is within
//! `delta` in space, its voxel centre within `delta + 2 * half_diagonal` of `v_i`, and the EDT
//! is 1-Lipschitz, so all samples with `s_j - s_i <= e - 2 half_diagonal - spacing/2 - r_max`
//! pass. The margin `SKIP_EPS` absorbs the f32 storage of the field.
//!
//! A tighter skip comes from per-radius *skip fields* (`SkipField`): for each voxel, the
//! distance from its cell to the nearest cell that fails the radius (or lies outside), which
//! has no `2 * half_diagonal` slack. The walk skips by the larger of the two bounds. The same
//! fields certify edges in the worker ([`ClearanceGrid::clear_by_reach`]).

use nalgebra::{Matrix3, Vector3, Vector4};
use rayon::prelude::*;

use crate::anatomy::Anatomy;
use crate::edt::{squared_cell_distance, squared_edt};
use crate::kinematics::ArmShape;
use crate::robot::RobotModel;
use crate::volume::LUMEN;
#[cfg(test)]
use crate::volume::nearest_index;

/// Safety margin of the skip bound, mm (f32 rounding of EDTs up to ~1 m is below 1e-4 mm).
const SKIP_EPS: f64 = 1e-3;

/// Samples evaluated ahead of the skip-ahead walk (see [`ClearanceGrid::clear_range`]).
const LOOK_AHEAD: usize = 4;

/// The clearance field of an anatomy's region of interest, addressed in the scope frame.
#[derive(Clone, Debug)]
pub struct ClearanceGrid {
    pub dims: [usize; 3],
    /// `dims` as `f64`, for the bounds test of [`Self::voxel`].
    dims_f: [f64; 3],
    /// EDT (mm) per crop voxel: distance from its centre to the nearest tissue centre.
    pub edt: Vec<f32>,
    /// Scope frame point to fractional crop index: `m * p + t`.
    pub m: Matrix3<f64>,
    pub t: Vector3<f64>,
    /// `spacing / 2` subtracted from the EDT (half the smallest spacing).
    pub half_spacing: f64,
    /// Largest distance from a point to its nearest voxel centre.
    pub half_diagonal: f64,
    /// Sampling step `h` along the centerline.
    pub step: f64,
    /// Skip fields for a few tube radii, ascending by radius (see [`SkipField`]).
    skip: Vec<SkipField>,
}

/// For one tube radius `r`: per crop voxel `v`, a lower bound (mm, less [`SKIP_EPS`], rounded
/// down to a multiple of `step / 64`) on the distance from any point whose nearest voxel is
/// `v` to any point whose nearest voxel fails `clearance >= r` or lies outside the grid. A
/// sample at `s_i` in voxel `v` therefore lets the walk skip every sample with
/// `s_j - s_i <= reach[v]` whose required radius is at most `r`: the centerline has unit
/// speed, so such a point is within `s_j - s_i` of the sample.
///
/// The bound is the distance between voxel cells (the cubes of points rounding to each
/// voxel, in index space), so unlike the EDT bound it carries no `2 * half_diagonal` term:
/// [`squared_cell_distance`] computes it exactly on the index lattice, and the affine's
/// smallest singular value scales it to mm.
#[derive(Clone, Debug)]
struct SkipField {
    radius: f64,
    /// In units of [`ClearanceGrid::reach_unit`], rounded down; 0 also stands for negative.
    reach: Vec<u16>,
}

/// Reach counts per sampling step: the fields are stored as `u16` multiples of `step / 64`
/// (a quarter of the memory of `f64`, half of `f32`), rounded down, so a stored reach never
/// exceeds the true one; the walk's skips, whole steps, lose nothing to the rounding.
const REACH_PER_STEP: f64 = 64.0;

impl ClearanceGrid {
    pub fn new(anatomy: &Anatomy) -> Self {
        let g = &anatomy.crop.grid;
        // `voxel` relies on this (its unchecked conversion): volumes are validated to at most
        // `MAX_VOXELS` when read or made, but an `Anatomy`'s fields are public.
        assert!(
            g.dims
                .iter()
                .try_fold(1usize, |n, &d| n.checked_mul(d))
                .is_some_and(|n| n <= crate::volume::MAX_VOXELS),
            "crop of {:?} voxels is too large",
            g.dims
        );
        let tissue: Vec<bool> = anatomy.crop.classes.iter().map(|&c| c != LUMEN).collect();
        let edt = squared_edt(g.dims, g.spacing, &tissue, true)
            .into_iter()
            .map(|d| d.sqrt() as f32)
            .collect();
        let inv = g
            .affine
            .try_inverse()
            .expect("validated affine is invertible");
        let lin = inv.fixed_view::<3, 3>(0, 0).into_owned();
        let r = anatomy.scope.matrix();
        let p = Vector3::from(anatomy.scope.position);
        let o = inv * Vector4::new(p.x, p.y, p.z, 1.0);
        let mut grid = Self {
            dims: g.dims,
            dims_f: g.dims.map(|d| d as f64),
            edt,
            m: lin * r,
            t: Vector3::new(o[0], o[1], o[2]),
            half_spacing: g.min_spacing() / 2.0,
            half_diagonal: g.half_diagonal(),
            step: g.min_spacing() / 2.0,
            skip: Vec::new(),
        };
        let robot = RobotModel::default();
        let (l, r) = (robot.left, robot.right);
        grid.set_skip_radii(&[
            l.outer_radius.max(r.outer_radius),
            l.inner_radius.max(r.inner_radius),
        ]);
        grid
    }

    /// Replaces the skip fields by fields for these tube radii (the defaults: the default
    /// robot's largest outer and largest inner radius). A check uses the field of the smallest
    /// radius at least its own (valid, as a larger radius fails more voxels); one whose radius
    /// exceeds every field's falls back to the EDT bound.
    pub fn set_skip_radii(&mut self, radii: &[f64]) {
        let mut radii: Vec<f64> = radii.iter().copied().filter(|r| r.is_finite()).collect();
        radii.sort_by(f64::total_cmp);
        radii.dedup();
        // Index units to mm: |L d| >= sigma_min(L) |d|, L = m^-1 (m is orthogonal times the
        // inverse affine, so its largest singular value is 1 / sigma_min(L)).
        let m_norm = self.m.singular_values().max();
        let to_mm = 1.0 / m_norm;
        // Independent fields, built in parallel where a pool has threads to spare.
        let this = &*self;
        self.skip = radii
            .into_par_iter()
            .map(|radius| SkipField {
                radius,
                reach: this.reach_field(radius, to_mm),
            })
            .collect();
    }

    fn reach_field(&self, radius: f64, to_mm: f64) -> Vec<u16> {
        let failing: Vec<bool> = self
            .edt
            .iter()
            .map(|&e| !passes(f64::from(e), self.half_spacing, radius))
            .collect();
        squared_cell_distance(self.dims, &failing)
            .into_iter()
            .map(|d2| self.quantize(f64::from(d2).sqrt() * to_mm - SKIP_EPS))
            .collect()
    }

    /// Millimetres per reach count.
    #[inline]
    fn reach_unit(&self) -> f64 {
        self.step / REACH_PER_STEP
    }

    /// A reach in mm as a count, rounded down (negative to 0, large to `u16::MAX`).
    fn quantize(&self, reach: f64) -> u16 {
        (reach.max(0.0) / self.reach_unit())
            .floor()
            .min(f64::from(u16::MAX)) as u16
    }

    /// The skip field for the smallest radius `>= r`.
    #[inline]
    fn skip_field(&self, r: f64) -> Option<&[u16]> {
        self.skip
            .iter()
            .find(|f| f.radius >= r)
            .map(|f| f.reach.as_slice())
    }

    /// The crop voxel nearest to a scope-frame point, if inside the grid.
    #[inline]
    #[allow(unsafe_code)]
    pub fn voxel(&self, p: &Vector3<f64>) -> Option<usize> {
        let f = self.m * p + self.t;
        // `nearest_index` and the bounds test in one: `x + 0.5` in `[0, dims)` is exactly an
        // index `floor(x + 0.5)` in `0..dims` (NaN fails both comparisons), and truncation
        // is the floor there (`voxel_equals_nearest_index_with_bounds`).
        let (x, y, z) = (f.x + 0.5, f.y + 0.5, f.z + 0.5);
        let d = &self.dims_f;
        if !(x >= 0.0 && x < d[0] && y >= 0.0 && y < d[1] && z >= 0.0 && z < d[2]) {
            return None;
        }
        // SAFETY: each coordinate is in `[0, dims)` (tested above, which NaN fails), and every
        // dimension is at most `MAX_VOXELS` = 2^29 (asserted in `new`), so its truncation fits
        // an `i64`: there `to_int_unchecked` truncates exactly as `as i64` does, without
        // `as`'s saturation fix-ups (a few instructions per axis on this hottest path).
        let (x, y, z) = unsafe {
            (
                x.to_int_unchecked::<i64>() as usize,
                y.to_int_unchecked::<i64>() as usize,
                z.to_int_unchecked::<i64>() as usize,
            )
        };
        Some(x + self.dims[0] * (y + self.dims[1] * z))
    }

    /// EDT at the voxel nearest to `p`; 0 (tissue) outside.
    #[inline]
    pub fn edt_at(&self, p: &Vector3<f64>) -> f64 {
        match self.voxel(p) {
            Some(i) => f64::from(self.edt[i]),
            None => 0.0,
        }
    }

    /// Clearance at `p` (negative in tissue).
    #[inline]
    pub fn clearance(&self, p: &Vector3<f64>) -> f64 {
        self.edt_at(p) - self.half_spacing
    }
}

/// Collision settings (SPEC section 2).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct CollisionRule {
    /// Points within this arc length of the tip need only be in lumen. SPEC default: the
    /// arm's inner radius; `None` selects that default.
    pub tip_contact: Option<f64>,
}

/// The verdict test shared by both checks (one expression, so both round identically).
#[inline]
fn passes(edt: f64, half_spacing: f64, radius: f64) -> bool {
    edt - half_spacing >= radius
}

impl ClearanceGrid {
    #[inline]
    fn required(&self, shape: &ArmShape, rule: &CollisionRule, s: f64) -> f64 {
        let tc = rule.tip_contact.unwrap_or(shape.inner_radius);
        if shape.length() - s <= tc {
            0.0
        } else {
            shape.radius_at(s)
        }
    }

    /// The plain rule: every sample, in order.
    pub fn collides_plain(&self, shape: &ArmShape, rule: &CollisionRule) -> bool {
        let total = shape.length();
        let mut i = 0u32;
        loop {
            let s = f64::from(i) * self.step;
            if s >= total {
                break;
            }
            let p = shape.point_at(s);
            if !passes(
                self.edt_at(&p),
                self.half_spacing,
                self.required(shape, rule, s),
            ) {
                return true;
            }
            i += 1;
        }
        !passes(self.edt_at(&shape.tip), self.half_spacing, 0.0)
    }

    /// The accelerated rule: the same verdict as [`Self::collides_plain`].
    #[inline]
    pub fn collides(&self, shape: &ArmShape, rule: &CollisionRule) -> bool {
        self.collides_from(shape, rule, 0.0)
    }

    /// The rule restricted to the tip and the samples at arc lengths `s >= from` (the edge
    /// checker uses it once the samples below `from` are certified for a whole edge).
    #[inline]
    pub fn collides_from(&self, shape: &ArmShape, rule: &CollisionRule, from: f64) -> bool {
        let r_max = shape.outer_radius.max(shape.inner_radius);
        // Past the outer pair only the inner radius (or 0, at the tip) is required.
        let lab = shape.len.a + shape.len.b;
        let tail = Tail {
            from: if lab > 0.0 { lab } else { -1.0 },
            radius: shape.inner_radius,
        };
        !self.clear_range(shape, from, f64::INFINITY, Some(0.0), r_max, tail, |s| {
            self.required(shape, rule, s)
        })
    }

    /// Whether every sample point (the tip included) has `clearance >= radius`: the test that
    /// certifies a local path (see the worker's edge checker).
    #[inline]
    pub fn clear_with_radius(&self, shape: &ArmShape, radius: f64) -> bool {
        self.clear_range(
            shape,
            0.0,
            f64::INFINITY,
            Some(radius),
            radius,
            Tail::NONE,
            |_| radius,
        )
    }

    /// Whether the sample points at arc lengths `s < to` (not the tip) have
    /// `clearance >= radius`.
    #[inline]
    pub fn clear_below(&self, shape: &ArmShape, to: f64, radius: f64) -> bool {
        self.clear_range(shape, 0.0, to, None, radius, Tail::NONE, |_| radius)
    }

    /// Whether every sample point at arc lengths `s < to` (and the tip, if `tip`) is farther
    /// than `margin` from every point whose voxel fails `clearance >= radius` or lies outside
    /// the grid. Then any configuration whose sample points (and tip) each lie within `margin`
    /// of one of these points passes `clearance >= radius` there: the edge checker's
    /// certificate. `None` when no skip field covers `radius` (use [`Self::clear_with_radius`]
    /// with the EDT margin instead).
    ///
    /// A point in voxel `v` is at least `reach[v] + SKIP_EPS` from those points, so a sample
    /// certifies itself when `reach[v] > margin` (strictly: a stored 0 may stand for a
    /// negative reach), and every later sample within `reach[v] - margin` of arc length,
    /// which is more than `margin` from them too.
    #[inline]
    pub fn clear_by_reach(
        &self,
        shape: &ArmShape,
        to: f64,
        tip: bool,
        radius: f64,
        margin: f64,
    ) -> Option<bool> {
        let reach = self.skip_field(radius)?;
        let unit = self.reach_unit();
        let at = |p: &Vector3<f64>| self.reach_in(reach, unit, p);
        if tip && at(&shape.tip) <= margin {
            return Some(false);
        }
        let end = shape.length().min(to);
        let inv_step = 1.0 / self.step;
        let mut i = 0u32;
        loop {
            let s = f64::from(i) * self.step;
            if s >= end {
                return Some(true);
            }
            let slack = at(&shape.point_at(s)) - margin;
            if slack <= 0.0 {
                return Some(false);
            }
            i += (slack * inv_step) as u32 + 1;
        }
    }

    /// The skip field's bound for `radius` at `p` (mm; negative outside the grid): `p` is
    /// farther than this from every point whose voxel fails `radius`. `None` without a field.
    #[inline]
    pub fn reach_at(&self, p: &Vector3<f64>, radius: f64) -> Option<f64> {
        let reach = self.skip_field(radius)?;
        Some(self.reach_in(reach, self.reach_unit(), p))
    }

    /// `p`'s reach in one skip field (mm; negative outside the grid).
    #[inline]
    fn reach_in(&self, reach: &[u16], unit: f64, p: &Vector3<f64>) -> f64 {
        self.voxel(p).map_or(-1.0, |v| f64::from(reach[v]) * unit)
    }

    /// Skip-ahead walk over the samples with `from <= s < to` (and `s < L`): each must satisfy
    /// `clearance >= required(s)`; the tip, if `tip_required` is given, must satisfy
    /// `clearance >= tip_required`; `r_max` bounds `required` from above, and `tail.radius`
    /// bounds it for `s > tail.from`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn clear_range(
        &self,
        shape: &ArmShape,
        from: f64,
        to: f64,
        tip_required: Option<f64>,
        r_max: f64,
        tail: Tail,
        required: impl Fn(f64) -> f64,
    ) -> bool {
        if let Some(t) = tip_required
            && !passes(self.edt_at(&shape.tip), self.half_spacing, t)
        {
            return false;
        }
        let end = shape.length().min(to);
        let bound = 2.0 * self.half_diagonal + self.half_spacing + r_max + SKIP_EPS;
        let reach_head = self.skip_field(r_max);
        let reach_tail = self.skip_field(tail.radius.min(r_max));
        let unit = self.reach_unit();
        let inv_step = 1.0 / self.step;
        // The first sample index with i * step >= from (same arithmetic as the plain rule).
        let mut i = if from > 0.0 {
            (from * inv_step) as u32
        } else {
            0
        };
        while f64::from(i) * self.step < from {
            i += 1;
        }
        // Near walls almost every sample is visited, and each visit is one long dependency
        // chain (point, voxel, EDT load, skip); evaluating the next few samples ahead as
        // independent chains lets them overlap. The verdict is unchanged: samples are still
        // tested in order and skipped only by the bound; a look-ahead value that a skip
        // jumps over is simply unused.
        let mut ahead = [OUTSIDE; LOOK_AHEAD];
        let (mut first, mut filled) = (0u32, 0u32);
        let mut dense = false;
        loop {
            let s = f64::from(i) * self.step;
            if s >= end {
                return true;
            }
            if i >= first + filled {
                first = i;
                filled = 0;
                let want = if dense { LOOK_AHEAD } else { 1 };
                for v in ahead[..want].iter_mut() {
                    let sj = f64::from(i + filled) * self.step;
                    if sj >= end {
                        break;
                    }
                    *v = self.voxel(&shape.point_at(sj)).unwrap_or(OUTSIDE);
                    filled += 1;
                }
            }
            let v = ahead[(i - first) as usize];
            let e = if v == OUTSIDE {
                0.0
            } else {
                f64::from(self.edt[v])
            };
            if !passes(e, self.half_spacing, required(s)) {
                return false;
            }
            let field = if s > tail.from {
                reach_tail
            } else {
                reach_head
            };
            // (An outside sample has failed above, as `half_spacing > 0`; the guard keeps the
            // index in bounds regardless.)
            let slack = match field {
                Some(reach) if v != OUTSIDE => (e - bound).max(f64::from(reach[v]) * unit),
                _ => e - bound,
            };
            dense = slack < self.step;
            i += if dense {
                1
            } else {
                (slack * inv_step) as u32 + 1
            };
        }
    }
}

/// Look-ahead slot of a sample outside the grid.
const OUTSIDE: usize = usize::MAX;

/// Where a walk's required radius drops: past arc length `from`, at most `radius`.
#[derive(Clone, Copy)]
struct Tail {
    from: f64,
    radius: f64,
}

impl Tail {
    const NONE: Tail = Tail {
        from: f64::INFINITY,
        radius: f64::INFINITY,
    };
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::ArmKinematics;
    use crate::rng::Stream;
    use crate::robot::{Arm, Design};

    /// A small grid with a random clearance field and a random (anisotropic, rotated) affine.
    fn random_grid(rng: &mut Stream) -> ClearanceGrid {
        let dims = [
            2 + rng.below(8) as usize,
            2 + rng.below(8) as usize,
            2 + rng.below(8) as usize,
        ];
        let n = dims[0] * dims[1] * dims[2];
        let edt = (0..n).map(|_| rng.range(0.0, 6.0) as f32).collect();
        let axis = Vector3::new(rng.range(-1.0, 1.0), rng.range(-1.0, 1.0), 1.0);
        let rot = nalgebra::Rotation3::from_axis_angle(
            &nalgebra::Unit::new_normalize(axis),
            rng.range(0.0, 3.0),
        );
        let scale = Matrix3::from_diagonal(&Vector3::new(
            rng.range(0.6, 2.5),
            rng.range(0.6, 2.5),
            rng.range(0.6, 2.5),
        ));
        ClearanceGrid {
            dims,
            dims_f: dims.map(|d| d as f64),
            edt,
            m: scale * rot.matrix(),
            t: Vector3::new(
                rng.range(0.0, 3.0),
                rng.range(0.0, 3.0),
                rng.range(0.0, 3.0),
            ),
            half_spacing: 0.25,
            half_diagonal: 0.5,
            step: 0.25,
            skip: Vec::new(),
        }
    }

    #[test]
    fn voxel_equals_nearest_index_with_bounds() {
        // Points on and next to the half-integer boundaries of every axis, outside on both
        // sides, and NaN: the fused test gives the voxel of `nearest_index` and the bounds.
        let mut rng = Stream::new(&[88]);
        let mut g = random_grid(&mut rng);
        g.m = Matrix3::identity();
        g.t = Vector3::zeros();
        let reference = |p: &Vector3<f64>| {
            let idx = [p.x, p.y, p.z].map(nearest_index);
            if (0..3).all(|a| idx[a] >= 0 && (idx[a] as usize) < g.dims[a]) {
                Some(idx[0] as usize + g.dims[0] * (idx[1] as usize + g.dims[1] * idx[2] as usize))
            } else {
                None
            }
        };
        let mut coord = |a: usize| -> f64 {
            let d = g.dims[a] as f64;
            let base = match rng.below(4) {
                0 => rng.below(g.dims[a] as u64 + 3) as f64 - 1.5,
                1 => rng.range(-2.0, d + 2.0),
                2 => d - 0.5,
                _ => -0.5,
            };
            match rng.below(3) {
                0 => base,
                1 => f64::from_bits(base.to_bits() + 1),
                _ => f64::from_bits(base.to_bits().wrapping_sub(1)),
            }
        };
        for trial in 0..200_000 {
            let p = Vector3::new(coord(0), coord(1), coord(2));
            assert_eq!(g.voxel(&p), reference(&p), "seed 88 trial {trial}: {p:?}");
        }
        assert_eq!(g.voxel(&Vector3::new(f64::NAN, 0.0, 0.0)), None);
    }

    fn fails(g: &ClearanceGrid, idx: [i64; 3], radius: f64) -> bool {
        let inside = (0..3).all(|a| idx[a] >= 0 && (idx[a] as usize) < g.dims[a]);
        if !inside {
            return true;
        }
        let v = idx[0] as usize + g.dims[0] * (idx[1] as usize + g.dims[1] * idx[2] as usize);
        !passes(f64::from(g.edt[v]), g.half_spacing, radius)
    }

    /// The reach field equals the brute-force distance between voxel cells (over
    /// every failing voxel and the outside shell), scaled by the affine's smallest singular
    /// value, less the margin, stored as the same count.
    #[test]
    fn reach_equals_brute_force_cell_distance() {
        let mut rng = Stream::new(&[601]);
        for case in 0..60 {
            let mut g = random_grid(&mut rng);
            let radius = rng.range(0.5, 4.0);
            g.set_skip_radii(&[radius]);
            let to_mm = 1.0 / g.m.singular_values().max();
            let reach = g.skip_field(radius).unwrap();
            let [nx, ny, nz] = g.dims.map(|d| d as i64);
            for z in 0..nz {
                for y in 0..ny {
                    for x in 0..nx {
                        let mut best = i64::MAX;
                        for c in -1..=nz {
                            for b in -1..=ny {
                                for a in -1..=nx {
                                    if fails(&g, [a, b, c], radius) {
                                        let gap = |d: i64| (d.abs() - 1).max(0).pow(2);
                                        best = best.min(gap(a - x) + gap(b - y) + gap(c - z));
                                    }
                                }
                            }
                        }
                        let want = g.quantize((best as f64).sqrt() * to_mm - SKIP_EPS);
                        let v = (x + nx * (y + ny * z)) as usize;
                        assert_eq!(reach[v], want, "seed 601 case {case} voxel {v}");
                    }
                }
            }
        }
    }

    /// Geometrically: a point whose voxel is `v` is at least `reach[v]` from every point whose
    /// voxel fails the radius or lies outside, however the affine shears the cells.
    #[test]
    fn reach_bounds_the_distance_to_failing_points() {
        let mut rng = Stream::new(&[602]);
        let mut tight = 0;
        for case in 0..40 {
            let mut g = random_grid(&mut rng);
            let radius = rng.range(0.5, 4.0);
            g.set_skip_radii(&[radius]);
            let inv = g.m.try_inverse().unwrap();
            let unit = g.reach_unit();
            let reach: Vec<f64> = g
                .skip_field(radius)
                .unwrap()
                .iter()
                .map(|&c| f64::from(c) * unit)
                .collect();
            let point = |rng: &mut Stream| {
                let f = Vector3::new(
                    rng.range(-1.0, g.dims[0] as f64),
                    rng.range(-1.0, g.dims[1] as f64),
                    rng.range(-1.0, g.dims[2] as f64),
                );
                inv * (f - g.t)
            };
            for trial in 0..2000 {
                let p = point(&mut rng);
                let Some(v) = g.voxel(&p) else { continue };
                let q = point(&mut rng);
                let failing = match g.voxel(&q) {
                    None => true,
                    Some(w) => !passes(f64::from(g.edt[w]), g.half_spacing, radius),
                };
                if failing {
                    let d = (p - q).norm();
                    assert!(
                        d >= reach[v],
                        "seed 602 case {case} trial {trial}: |p - q| = {d} < reach {}",
                        reach[v]
                    );
                    tight += usize::from(d < reach[v] + 1.0);
                }
            }
        }
        assert!(tight > 100, "the bound was never nearly attained: {tight}");
    }

    /// `clear_by_reach` certifies only configurations whose every sample point (and tip) can
    /// move by `margin` and still pass, and with margin 0 agrees with the plain test.
    #[test]
    fn reach_certificate_is_sound() {
        let a = crate::anatomy::synthetic::build(1).unwrap();
        let grid = ClearanceGrid::new(&a);
        let model = RobotModel::default();
        let radius = model.left.outer_radius.max(model.left.inner_radius);
        let mut rng = Stream::new(&[603]);
        let kin = ArmKinematics::new(&model, Arm::Left, Design::new([20.0, 20.0, 30.0]).unwrap());
        let (mut certified, mut plain_clear) = (0, 0);
        for trial in 0..4000 {
            let q = kin.limits.sample(&mut rng);
            let shape = kin.shape(&q);
            let clear = grid.clear_with_radius(&shape, radius);
            plain_clear += usize::from(clear);
            // Margin 0 is the plain test made stricter by one voxel.
            let at_zero = grid.clear_by_reach(&shape, f64::INFINITY, true, radius, 0.0);
            assert!(
                at_zero.is_some() && (clear || at_zero == Some(false)),
                "seed 603 trial {trial}"
            );
            let margin = rng.range(0.0, 3.0);
            if grid.clear_by_reach(&shape, f64::INFINITY, true, radius, margin) != Some(true) {
                continue;
            }
            certified += 1;
            let mut points = vec![shape.tip];
            let mut i = 0u32;
            while f64::from(i) * grid.step < shape.length() {
                points.push(shape.point_at(f64::from(i) * grid.step));
                i += 1;
            }
            for p in points {
                for _ in 0..4 {
                    let dir = Vector3::new(
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                        rng.range(-1.0, 1.0),
                    );
                    let moved = p + dir.normalize() * margin * rng.uniform().sqrt();
                    assert!(
                        passes(grid.edt_at(&moved), grid.half_spacing, radius),
                        "seed 603 trial {trial}: a certified point fails within {margin}"
                    );
                }
            }
        }
        assert!(
            certified > 50 && plain_clear > certified,
            "{certified} {plain_clear}"
        );
    }
}
