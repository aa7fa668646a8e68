//! Label volumes: a 3D grid of integer labels with voxel spacing and a voxel-index-to-world
//! affine (mm). Index order is x fastest (NIfTI / NRRD order).

use nalgebra::{Matrix4, Vector4};

/// Internal class of a preprocessed voxel: free lumen connected to the entry voxel.
pub const LUMEN: u8 = 0;
/// Internal class: tissue that is not polyp (wall, body, sealed cavities).
pub const WALL: u8 = 1;
/// Internal class: polyp tissue.
pub const POLYP: u8 = 2;

/// The index of the nearest voxel centre along one axis for a fractional index `x`:
/// `floor(x + 1/2)` (ties towards +infinity), or `-1` for anything below `-1/2` (outside).
/// A truncating cast instead of a call to `round`, which baseline x86-64 has no instruction
/// for; the result is identical on every platform.
#[inline]
pub fn nearest_index(x: f64) -> i64 {
    if x >= -0.5 { (x + 0.5) as i64 } else { -1 }
}

/// The most voxels a volume may hold (2^29: 512 x 512 x 2048, or an 812^3 scan). Reading and
/// preprocessing a label map takes about 30 bytes a voxel at its peak (measured: 1.18 GB for
/// 39.9 million voxels), so 16 GB at this cap; a larger scan is refused before anything is
/// allocated for it, and cropping it to the colon segment of interest brings it under.
pub const MAX_VOXELS: usize = 1 << 29;

/// The finest voxel spacing accepted, mm (1 um: anything finer is a units error).
pub const MIN_SPACING: f64 = 1e-3;
/// The coarsest voxel spacing accepted, mm: coarser voxels could not hold a colon (its lumen
/// is some 20-60 mm across), and a scan in mm mislabelled as metres lands above it.
pub const MAX_SPACING: f64 = 50.0;
/// How far an affine's axes may be from orthogonal (cosine) and from the spacing's lengths
/// (relative): float32 headers round at ~1e-7.
pub const AXIS_TOLERANCE: f64 = 1e-4;

/// Grid geometry shared by label volumes and derived grids.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    pub dims: [usize; 3],
    /// Voxel size along each index axis, mm.
    pub spacing: [f64; 3],
    /// Voxel index (i, j, k, 1) to world (mm).
    pub affine: Matrix4<f64>,
}

impl Grid {
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }

    #[inline]
    pub fn coords(&self, idx: usize) -> [usize; 3] {
        let i = idx % self.dims[0];
        let r = idx / self.dims[0];
        [i, r % self.dims[1], r / self.dims[1]]
    }

    /// The linear index of `(i, j, k)` if it lies inside the grid.
    #[inline]
    pub fn checked_index(&self, v: [i64; 3]) -> Option<usize> {
        if v[0] < 0
            || v[1] < 0
            || v[2] < 0
            || v[0] as usize >= self.dims[0]
            || v[1] as usize >= self.dims[1]
            || v[2] as usize >= self.dims[2]
        {
            None
        } else {
            Some(self.index(v[0] as usize, v[1] as usize, v[2] as usize))
        }
    }

    /// World position (mm) of a (possibly fractional) voxel index.
    pub fn to_world(&self, v: [f64; 3]) -> [f64; 3] {
        let w = self.affine * Vector4::new(v[0], v[1], v[2], 1.0);
        [w[0], w[1], w[2]]
    }

    /// World position of the centre of voxel `idx`.
    pub fn centre(&self, idx: usize) -> [f64; 3] {
        let c = self.coords(idx);
        self.to_world([c[0] as f64, c[1] as f64, c[2] as f64])
    }

    /// The smallest voxel spacing.
    pub fn min_spacing(&self) -> f64 {
        self.spacing[0].min(self.spacing[1]).min(self.spacing[2])
    }

    /// Half the voxel diagonal: the largest distance from a point to its nearest voxel centre.
    pub fn half_diagonal(&self) -> f64 {
        let s = self.spacing;
        0.5 * (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt()
    }

    /// Checks dims, spacing and affine for sanity.
    pub fn validate(&self) -> Result<(), String> {
        if self.dims.contains(&0) {
            return Err(format!("empty dimensions {:?}", self.dims));
        }
        // The product is checked: header sizes come from files, and a wrapped product would
        // pass the size test and then index past the data.
        let voxels = self
            .dims
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .filter(|&n| n <= MAX_VOXELS);
        if voxels.is_none() {
            return Err(format!(
                "volume of {:?} voxels is too large (at most {MAX_VOXELS} voxels)",
                self.dims
            ));
        }
        if self.spacing.iter().any(|s| !s.is_finite() || *s <= 0.0) {
            return Err(format!("invalid voxel spacing {:?}", self.spacing));
        }
        if self
            .spacing
            .iter()
            .any(|s| !(MIN_SPACING..=MAX_SPACING).contains(s))
        {
            return Err(format!(
                "voxel spacing {:?} mm is outside {MIN_SPACING} ..= {MAX_SPACING} mm \
                 (are the file's spatial units right?)",
                self.spacing
            ));
        }
        if self.affine.iter().any(|a| !a.is_finite()) {
            return Err("affine has non-finite entries".into());
        }
        let lin = self.affine.fixed_view::<3, 3>(0, 0);
        if lin.determinant().abs() < 1e-12 {
            return Err("affine is singular".into());
        }
        // The distance transforms and the collision grid measure along the index axes with
        // these spacings, which is right only for orthogonal axes of those lengths: a
        // sheared (gantry-tilted) grid would overstate clearances.
        for a in 0..3 {
            let norm = lin.column(a).norm();
            if (norm - self.spacing[a]).abs() > AXIS_TOLERANCE * norm {
                return Err(format!(
                    "index axis {a} is {norm} mm long in the affine but the spacing says {} mm",
                    self.spacing[a]
                ));
            }
            for b in a + 1..3 {
                let cos = lin.column(a).dot(&lin.column(b)) / (norm * lin.column(b).norm());
                if cos.abs() > AXIS_TOLERANCE {
                    return Err(format!(
                        "index axes {a} and {b} are not orthogonal (cosine {cos:.2e}): a sheared \
                         or gantry-tilted grid; resample it to an orthogonal grid first"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// A raw label map as read from a file (labels are the file's values).
#[derive(Clone, Debug, PartialEq)]
pub struct LabelVolume {
    pub grid: Grid,
    pub labels: Vec<i64>,
}

/// A class volume: one of [`LUMEN`], [`WALL`], [`POLYP`] per voxel.
#[derive(Clone, Debug, PartialEq)]
pub struct ClassVolume {
    pub grid: Grid,
    pub classes: Vec<u8>,
}

/// The 26 neighbour offsets.
pub fn neighbours26() -> impl Iterator<Item = [i64; 3]> {
    (-1..=1).flat_map(|dz| {
        (-1..=1).flat_map(move |dy| {
            (-1..=1).filter_map(move |dx| {
                if dx == 0 && dy == 0 && dz == 0 {
                    None
                } else {
                    Some([dx, dy, dz])
                }
            })
        })
    })
}

/// The 6 face-neighbour offsets.
pub const NEIGHBOURS6: [[i64; 3]; 6] = [
    [-1, 0, 0],
    [1, 0, 0],
    [0, -1, 0],
    [0, 1, 0],
    [0, 0, -1],
    [0, 0, 1],
];

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(dims: [usize; 3]) -> Grid {
        Grid {
            dims,
            spacing: [1.0; 3],
            affine: Matrix4::identity(),
        }
    }

    /// Dimensions come from file headers: a product that overflows `usize` is an error, not a
    /// wrapped (small) length that would pass.
    #[test]
    fn validate_checks_the_voxel_count_without_overflow() {
        assert!(grid([812, 812, 812]).validate().is_ok());
        for dims in [
            [1 << 32, 1 << 32, 1],
            [(1 << 63) + 1, 2, 1],
            [usize::MAX, usize::MAX, usize::MAX],
            [1 << 9, 1 << 9, (1 << 11) + 1],
            [1 << 11, 1 << 11, 1 << 9],
        ] {
            let e = grid(dims).validate().unwrap_err();
            assert!(e.contains("too large"), "{dims:?}: {e}");
        }
        assert!(grid([1 << 9, 1 << 9, 1 << 11]).validate().is_ok());
        assert!(grid([0, 5, 5]).validate().unwrap_err().contains("empty"));
    }

    /// The EDT measures along the index axes with the spacings: only orthogonal axes of those
    /// lengths, within float32 rounding, and plausible spacings are accepted.
    #[test]
    fn validate_refuses_sheared_or_implausible_axes() {
        let with = |spacing: [f64; 3], cols: [[f64; 3]; 3]| {
            let mut affine = Matrix4::identity();
            for (c, col) in cols.iter().enumerate() {
                for r in 0..3 {
                    affine[(r, c)] = col[r];
                }
            }
            Grid {
                dims: [4, 4, 4],
                spacing,
                affine,
            }
            .validate()
        };
        let (c, s) = (0.6f64, 0.8f64);
        // Rotated, anisotropic, flipped, and float32-rounded axes pass.
        assert!(
            with(
                [0.5, 2.0, 1.0],
                [
                    [0.5 * c, 0.5 * s, 0.0],
                    [-2.0 * s, 2.0 * c, 0.0],
                    [0.0, 0.0, -1.0]
                ]
            )
            .is_ok()
        );
        let r = f64::from(0.7f32);
        let q = (1.0 - r * r).sqrt();
        assert!(with([1.0; 3], [[r, q, 0.0], [-q, r, 0.0], [0.0, 0.0, 1.0]]).is_ok());
        // A gantry-tilted (sheared) grid: 2.449 mm by index, 2.0 mm in the world.
        let e = with(
            [1.0, (1.25f64).sqrt(), 1.0],
            [[1.0, 0.0, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 1.0]],
        )
        .unwrap_err();
        assert!(e.contains("not orthogonal"), "{e}");
        // Axis lengths that disagree with the spacing.
        let e = with(
            [1.0; 3],
            [[1.08, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        )
        .unwrap_err();
        assert!(e.contains("long in the affine"), "{e}");
        // Spacings out of range (a units mistake) are refused before any loop over them.
        for sp in [[1e-19, 1e4, 1e4], [0.8e-3, 1.0, 1.0], [1.0, 1.0, 800.0]] {
            let cols = [[sp[0], 0.0, 0.0], [0.0, sp[1], 0.0], [0.0, 0.0, sp[2]]];
            let e = with(sp, cols).unwrap_err();
            assert!(e.contains("outside"), "{sp:?}: {e}");
        }
        assert!(
            with(
                [1e-3, 50.0, 1.0],
                [[1e-3, 0.0, 0.0], [0.0, 50.0, 0.0], [0.0, 0.0, 1.0]]
            )
            .is_ok()
        );
    }
}
