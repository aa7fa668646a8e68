//! RVDSA bookkeeping (SPEC section 4): the set of reached `(goal voxel, triangle)` cells as a
//! bitset, and the scores derived from it.

use std::f64::consts::PI;

use crate::icosphere::{TRIANGLES, icosphere};

/// The largest RVDSA a score can hold, steradians: the whole sphere, plus a margin for the
/// rounding of a sum (what a submitted or stored score is checked against).
pub const MAX_SCORE_SR: f64 = 4.0 * PI + 1e-9;

/// Reached cells of one arm in one anatomy.
#[derive(Clone, Debug, PartialEq)]
pub struct Coverage {
    goals: usize,
    bits: Vec<u64>,
    reached: u64,
    /// Reached triangles per goal voxel.
    per_goal: Vec<u16>,
    voxels_reached: u64,
}

/// `goal * 320 + triangle`.
pub type Cell = u32;

/// Marks "no cell" (the end effector is in no goal voxel).
pub const NO_CELL: Cell = u32::MAX;

/// The most goal voxels an anatomy may have: every cell `goal * 320 + triangle` must be a
/// [`Cell`] below [`NO_CELL`] (13,421,772 goals; the paper's anatomies have ~670).
pub const MAX_GOALS: usize = (NO_CELL / TRIANGLES as u32) as usize;
const _: () =
    assert!((MAX_GOALS as u64 - 1) * TRIANGLES as u64 + (TRIANGLES as u64 - 1) < NO_CELL as u64);

#[inline]
pub fn cell(goal: u32, triangle: usize) -> Cell {
    goal * TRIANGLES as u32 + triangle as u32
}

impl Coverage {
    pub fn new(goals: usize) -> Self {
        let n = goals * TRIANGLES;
        Self {
            goals,
            bits: vec![0; n.div_ceil(64)],
            reached: 0,
            per_goal: vec![0; goals],
            voxels_reached: 0,
        }
    }

    /// Marks a cell; returns whether it was new.
    #[inline]
    pub fn mark(&mut self, c: Cell) -> bool {
        let (w, b) = ((c / 64) as usize, c % 64);
        let m = 1u64 << b;
        if self.bits[w] & m != 0 {
            return false;
        }
        self.bits[w] |= m;
        self.reached += 1;
        let g = (c as usize) / TRIANGLES;
        if self.per_goal[g] == 0 {
            self.voxels_reached += 1;
        }
        self.per_goal[g] += 1;
        true
    }

    #[inline]
    pub fn contains(&self, c: Cell) -> bool {
        self.bits[(c / 64) as usize] & (1u64 << (c % 64)) != 0
    }

    pub fn goals(&self) -> usize {
        self.goals
    }

    pub fn reached_cells(&self) -> u64 {
        self.reached
    }

    pub fn reached_voxels(&self) -> u64 {
        self.voxels_reached
    }

    /// `4 pi |reached| / (|G| 320)`, steradians.
    pub fn rvdsa(&self) -> f64 {
        if self.goals == 0 {
            return 0.0;
        }
        4.0 * PI * self.reached as f64 / (self.goals as f64 * TRIANGLES as f64)
    }

    /// Fraction of goal voxels reached from any direction.
    pub fn voxel_fraction(&self) -> f64 {
        if self.goals == 0 {
            return 0.0;
        }
        self.voxels_reached as f64 / self.goals as f64
    }

    /// Goal voxels reached per triangle.
    pub fn per_triangle(&self) -> Vec<u32> {
        let mut out = vec![0u32; TRIANGLES];
        for (w, &word) in self.bits.iter().enumerate() {
            let mut x = word;
            while x != 0 {
                let b = x.trailing_zeros() as usize;
                out[(w * 64 + b) % TRIANGLES] += 1;
                x &= x - 1;
            }
        }
        out
    }

    /// Area-weighted RVDSA: `sum over reached cells of the triangle's area / |G|`.
    pub fn rvdsa_area(&self) -> f64 {
        if self.goals == 0 {
            return 0.0;
        }
        let ico = icosphere();
        let s: f64 = self
            .per_triangle()
            .iter()
            .zip(&ico.areas)
            .map(|(&c, &a)| c as f64 * a)
            .sum();
        s / self.goals as f64
    }

    /// Iterates over the reached cells in increasing order.
    pub fn cells(&self) -> impl Iterator<Item = Cell> + '_ {
        self.bits.iter().enumerate().flat_map(|(w, &word)| {
            let mut x = word;
            std::iter::from_fn(move || {
                if x == 0 {
                    return None;
                }
                let b = x.trailing_zeros();
                x &= x - 1;
                Some(w as u32 * 64 + b)
            })
        })
    }
}

/// The equivalent cone angle `2 acos(1 - rvdsa / (2 pi))`, degrees.
pub fn cone_angle_deg(rvdsa: f64) -> f64 {
    let c = (1.0 - rvdsa / (2.0 * PI)).clamp(-1.0, 1.0);
    2.0 * libm::acos(c) * 180.0 / PI
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_and_counts() {
        let mut c = Coverage::new(3);
        assert!(c.mark(cell(0, 5)));
        assert!(!c.mark(cell(0, 5)));
        assert!(c.mark(cell(2, 319)));
        assert!(c.mark(cell(2, 0)));
        assert_eq!(c.reached_cells(), 3);
        assert_eq!(c.reached_voxels(), 2);
        assert!((c.rvdsa() - 4.0 * PI * 3.0 / 960.0).abs() < 1e-15);
        let pt = c.per_triangle();
        assert_eq!((pt[5], pt[319], pt[0]), (1, 1, 1));
        assert_eq!(c.cells().collect::<Vec<_>>(), vec![5, 640, 959]);
        // Full coverage: 4 pi and the area form agree.
        let mut full = Coverage::new(2);
        for g in 0..2 {
            for t in 0..TRIANGLES {
                full.mark(cell(g, t));
            }
        }
        assert!((full.rvdsa() - 4.0 * PI).abs() < 1e-12);
        assert!((full.rvdsa_area() - 4.0 * PI).abs() < 1e-12);
    }

    #[test]
    fn cone_angle_matches_the_paper() {
        assert!((cone_angle_deg(2.65) - 109.3).abs() < 0.1);
        assert!((cone_angle_deg(1.70) - 86.4).abs() < 0.1);
        assert!((cone_angle_deg(2.16) - 98.0).abs() < 0.1);
        assert_eq!(cone_angle_deg(0.0), 0.0);
        assert!((cone_angle_deg(4.0 * PI) - 360.0).abs() < 1e-9);
    }
}
