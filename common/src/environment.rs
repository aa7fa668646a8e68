//! One anatomy prepared for evaluation: the clearance field and the goal voxels, both addressed
//! in the scope frame, where the arms live.

use nalgebra::Vector3;

use crate::anatomy::{Anatomy, PreprocessSettings};
use crate::collision::ClearanceGrid;
use crate::coverage::{Cell, NO_CELL, cell};
use crate::icosphere::icosphere;
use crate::kinematics::ArmShape;
use crate::volume::nearest_index;

#[derive(Clone, Debug)]
pub struct Environment {
    pub name: String,
    pub hash: String,
    pub clearance: ClearanceGrid,
    /// Goal voxel centres in the scope frame, in goal-id order.
    pub goals: Vec<Vector3<f64>>,
    /// Goal voxel indices in the source label volume, in goal-id order.
    pub goal_voxels: Vec<[u32; 3]>,
    /// How the anatomy was preprocessed: its crop holds only what a robot of at most
    /// `reach` can touch ([`PreprocessSettings::admits`]).
    pub preprocess: PreprocessSettings,
    /// Dense goal-id lookup over the goals' bounding box in crop indices.
    box_lo: [i64; 3],
    box_dims: [usize; 3],
    box_ids: Vec<u32>,
}

impl Environment {
    pub fn new(anatomy: &Anatomy) -> Self {
        let clearance = ClearanceGrid::new(anatomy);
        let o = anatomy.crop_offset;
        let local: Vec<[i64; 3]> = anatomy
            .goals
            .iter()
            .map(|g| {
                [
                    i64::from(g[0]) - o[0] as i64,
                    i64::from(g[1]) - o[1] as i64,
                    i64::from(g[2]) - o[2] as i64,
                ]
            })
            .collect();
        let mut lo = [i64::MAX; 3];
        let mut hi = [i64::MIN; 3];
        for v in &local {
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
        if local.is_empty() {
            lo = [0; 3];
            hi = [-1; 3];
        }
        let dims = [
            (hi[0] - lo[0] + 1).max(0) as usize,
            (hi[1] - lo[1] + 1).max(0) as usize,
            (hi[2] - lo[2] + 1).max(0) as usize,
        ];
        let mut ids = vec![u32::MAX; dims[0] * dims[1] * dims[2]];
        for (id, v) in local.iter().enumerate() {
            let i = (v[0] - lo[0]) as usize
                + dims[0] * ((v[1] - lo[1]) as usize + dims[1] * (v[2] - lo[2]) as usize);
            ids[i] = id as u32;
        }
        let g = &anatomy.crop.grid;
        let goals = local
            .iter()
            .map(|v| {
                let w = g.to_world([v[0] as f64, v[1] as f64, v[2] as f64]);
                Vector3::from(anatomy.scope.to_scope(w))
            })
            .collect();
        Self {
            name: anatomy.name.clone(),
            hash: anatomy.hash.clone(),
            clearance,
            goals,
            goal_voxels: anatomy.goals.clone(),
            preprocess: anatomy.settings,
            box_lo: lo,
            box_dims: dims,
            box_ids: ids,
        }
    }

    pub fn goal_count(&self) -> usize {
        self.goals.len()
    }

    /// The goal voxel whose centre is nearest to scope-frame point `p`, if it is a goal voxel.
    /// Uses the same nearest-voxel rounding as the collision rule.
    #[inline]
    pub fn goal_at(&self, p: &Vector3<f64>) -> Option<u32> {
        let c = &self.clearance;
        let f = c.m * p + c.t;
        let v = [
            nearest_index(f.x) - self.box_lo[0],
            nearest_index(f.y) - self.box_lo[1],
            nearest_index(f.z) - self.box_lo[2],
        ];
        if v.iter().any(|&x| x < 0)
            || v[0] as usize >= self.box_dims[0]
            || v[1] as usize >= self.box_dims[1]
            || v[2] as usize >= self.box_dims[2]
        {
            return None;
        }
        let id = self.box_ids
            [v[0] as usize + self.box_dims[0] * (v[1] as usize + self.box_dims[1] * v[2] as usize)];
        (id != u32::MAX).then_some(id)
    }

    /// The `(goal voxel, triangle)` cell of an end-effector ray, or [`NO_CELL`].
    #[inline]
    pub fn cell_of(&self, shape: &ArmShape) -> Cell {
        match self.goal_at(&shape.tip) {
            Some(g) => {
                let t = shape.tangent;
                cell(g, icosphere().lookup(&[t.x, t.y, t.z]))
            }
            None => NO_CELL,
        }
    }
}
