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

use nalgebra::{Matrix3, Vector3, Vector4};

use crate::anatomy::Anatomy;
use crate::edt::squared_edt;
use crate::kinematics::ArmShape;
use crate::volume::{LUMEN, nearest_index};

/// Safety margin of the skip bound, mm (f32 rounding of EDTs up to ~1 m is below 1e-4 mm).
const SKIP_EPS: f64 = 1e-3;

/// Samples evaluated ahead of the skip-ahead walk (see [`ClearanceGrid::clear_range`]).
const LOOK_AHEAD: usize = 4;

/// The clearance field of an anatomy's region of interest, addressed in the scope frame.
#[derive(Clone, Debug)]
pub struct ClearanceGrid {
    pub dims: [usize; 3],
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
}

impl ClearanceGrid {
    pub fn new(anatomy: &Anatomy) -> Self {
        let g = &anatomy.crop.grid;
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
        Self {
            dims: g.dims,
            edt,
            m: lin * r,
            t: Vector3::new(o[0], o[1], o[2]),
            half_spacing: g.min_spacing() / 2.0,
            half_diagonal: g.half_diagonal(),
            step: g.min_spacing() / 2.0,
        }
    }

    /// The crop voxel nearest to a scope-frame point, if inside the grid.
    #[inline]
    pub fn voxel(&self, p: &Vector3<f64>) -> Option<usize> {
        let f = self.m * p + self.t;
        let (x, y, z) = (nearest_index(f.x), nearest_index(f.y), nearest_index(f.z));
        if x < 0
            || y < 0
            || z < 0
            || x as usize >= self.dims[0]
            || y as usize >= self.dims[1]
            || z as usize >= self.dims[2]
        {
            return None;
        }
        Some(x as usize + self.dims[0] * (y as usize + self.dims[1] * z as usize))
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
        !self.clear_range(shape, from, f64::INFINITY, Some(0.0), r_max, |s| {
            self.required(shape, rule, s)
        })
    }

    /// Whether every sample point (the tip included) has `clearance >= radius`: the test that
    /// certifies a local path (see the worker's edge checker).
    #[inline]
    pub fn clear_with_radius(&self, shape: &ArmShape, radius: f64) -> bool {
        self.clear_range(shape, 0.0, f64::INFINITY, Some(radius), radius, |_| radius)
    }

    /// Whether the sample points at arc lengths `s < to` (not the tip) have
    /// `clearance >= radius`.
    #[inline]
    pub fn clear_below(&self, shape: &ArmShape, to: f64, radius: f64) -> bool {
        self.clear_range(shape, 0.0, to, None, radius, |_| radius)
    }

    /// Skip-ahead walk over the samples with `from <= s < to` (and `s < L`): each must satisfy
    /// `clearance >= required(s)`; the tip, if `tip_required` is given, must satisfy
    /// `clearance >= tip_required`; `r_max` bounds `required` from above.
    #[inline]
    fn clear_range(
        &self,
        shape: &ArmShape,
        from: f64,
        to: f64,
        tip_required: Option<f64>,
        r_max: f64,
        required: impl Fn(f64) -> f64,
    ) -> bool {
        if let Some(t) = tip_required
            && !passes(self.edt_at(&shape.tip), self.half_spacing, t)
        {
            return false;
        }
        let end = shape.length().min(to);
        let bound = 2.0 * self.half_diagonal + self.half_spacing + r_max + SKIP_EPS;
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
        let mut ahead = [0.0f64; LOOK_AHEAD];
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
                for e in ahead[..want].iter_mut() {
                    let sj = f64::from(i + filled) * self.step;
                    if sj >= end {
                        break;
                    }
                    *e = self.edt_at(&shape.point_at(sj));
                    filled += 1;
                }
            }
            let e = ahead[(i - first) as usize];
            if !passes(e, self.half_spacing, required(s)) {
                return false;
            }
            let slack = e - bound;
            dense = slack < self.step;
            i += if dense {
                1
            } else {
                (slack * inv_step) as u32 + 1
            };
        }
    }
}
