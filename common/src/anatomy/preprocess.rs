//! Anatomy preprocessing (SPEC section 2): goal voxels with the resection margin, the lumen
//! centerline, the automatic scope pose, and the region-of-interest crop.

use nalgebra::{Matrix4, Vector3, Vector4};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::Anatomy;
use super::frontier::Frontier;
use super::scope::{ScopeOverride, ScopePose};
use crate::edt::squared_edt;
use crate::error::{ModelError, Result};
use crate::robot::RobotModel;
use crate::volume::{ClassVolume, Grid, LUMEN, POLYP, WALL, nearest_index, neighbours26};

/// Preprocessing settings. Defaults are SPEC section 2; all are part of the anatomy's hash.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PreprocessSettings {
    /// Wall voxels within this distance (mm, centre to centre) of a polyp voxel are target.
    pub resection_margin: f64,
    /// The scope sits at most this far (mm) from the central polyp voxel.
    pub scope_max_distance: f64,
    /// Exponent of the centerline cost `(EDT_max / EDT)^p`.
    pub centerline_power: f64,
    /// Extra margin (mm) kept around the reachable lumen when cropping; must exceed every tube
    /// radius so clearances that decide a verdict are unaffected by the crop.
    pub crop_margin: f64,
    /// Upper bound on the distance of any arm point from the scope origin, mm.
    pub reach: f64,
}

impl Default for PreprocessSettings {
    fn default() -> Self {
        Self {
            resection_margin: 5.0,
            scope_max_distance: 50.0,
            centerline_power: 2.0,
            crop_margin: 10.0,
            reach: RobotModel::default().max_reach(),
        }
    }
}

/// Lengths (mm) above this are refused: no anatomy is 10 m across, and a crop margin or reach
/// that large would overflow the crop's voxel arithmetic.
const MAX_LENGTH_MM: f64 = 10_000.0;

impl PreprocessSettings {
    /// Whether an anatomy preprocessed with these settings may be used with `robot`: outside
    /// the crop is tissue, so a robot that reaches past `reach`, or a tube wider than
    /// `crop_margin`, could be stopped by tissue that is not there (silently lower scores).
    pub fn admits(&self, robot: &RobotModel) -> std::result::Result<(), String> {
        let reach = robot.max_reach();
        if reach > self.reach {
            return Err(format!(
                "the robot reaches {reach} mm from the scope, past the {} mm the anatomy was \
                 preprocessed for: preprocess it with `reach = {reach}` or more (a manifest's \
                 [preprocess] table)",
                self.reach
            ));
        }
        let tube = robot.max_tube_radius();
        if tube > self.crop_margin {
            return Err(format!(
                "the robot's largest tube radius {tube} mm exceeds the anatomy's crop margin \
                 of {} mm: preprocess it with `crop_margin = {tube}` or more",
                self.crop_margin
            ));
        }
        Ok(())
    }

    /// Checks every setting; the message names the field. The crop treats everything outside
    /// it as tissue, so a `reach` below the robot's or a `crop_margin` below its largest tube
    /// radius would turn free space near the crop's border into collisions: silently lower
    /// scores, which is why both have floors.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let robot = RobotModel::default();
        let tube = robot.left.outer_radius.max(robot.right.outer_radius);
        let reach = robot.max_reach();
        let check = |name: &str, v: f64, min: f64, why: &str| {
            if v.is_finite() && v >= min && v <= MAX_LENGTH_MM {
                Ok(())
            } else {
                Err(format!(
                    "{name} = {v} must be a number in [{min}, {MAX_LENGTH_MM}]{why}"
                ))
            }
        };
        check("resection_margin", self.resection_margin, 0.0, "")?;
        check("scope_max_distance", self.scope_max_distance, 0.0, "")?;
        check(
            "crop_margin",
            self.crop_margin,
            tube,
            " (at least the largest tube radius)",
        )?;
        check("reach", self.reach, reach, " (at least the robot's reach)")?;
        if !(self.centerline_power.is_finite() && (0.0..=16.0).contains(&self.centerline_power)) {
            return Err(format!(
                "centerline_power = {} must be a number in [0, 16]",
                self.centerline_power
            ));
        }
        Ok(())
    }
}

/// Runs the pipeline on a class volume (already flood-filled from `entry`).
pub fn preprocess(
    name: &str,
    full: &ClassVolume,
    entry: [i64; 3],
    scope_override: Option<ScopeOverride>,
    settings: &PreprocessSettings,
) -> Result<Anatomy> {
    settings
        .validate()
        .map_err(|reason| ModelError::Preprocess { reason })?;
    let grid = full.grid;
    let cls = &full.classes;
    let n = grid.len();
    // Distance from every voxel centre to the nearest tissue centre (outside counts as tissue).
    let tissue: Vec<bool> = cls.iter().map(|&c| c != LUMEN).collect();
    let d2 = squared_edt(grid.dims, grid.spacing, &tissue, true);
    drop(tissue);
    // Target surface: polyp plus wall within the resection margin of a polyp voxel.
    let polyp: Vec<bool> = cls.iter().map(|&c| c == POLYP).collect();
    let dp2 = squared_edt(grid.dims, grid.spacing, &polyp, false);
    drop(polyp);
    let m2 = settings.resection_margin * settings.resection_margin;
    let target: Vec<bool> = (0..n)
        .map(|i| cls[i] == POLYP || (cls[i] == WALL && dp2[i] <= m2))
        .collect();
    drop(dp2);
    let offsets: Vec<[i64; 3]> = neighbours26().collect();
    let adjacent_to = |i: usize, set: &[bool]| {
        let c = grid.coords(i);
        offsets.iter().any(|d| {
            grid.checked_index([c[0] as i64 + d[0], c[1] as i64 + d[1], c[2] as i64 + d[2]])
                .is_some_and(|j| set[j])
        })
    };
    // (rayon's `collect` keeps the index order.)
    let goal_idx: Vec<usize> = (0..n)
        .into_par_iter()
        .filter(|&i| cls[i] == LUMEN && adjacent_to(i, &target))
        .collect();
    if goal_idx.is_empty() {
        return Err(ModelError::PolypUnreachable);
    }
    if goal_idx.len() > crate::coverage::MAX_GOALS {
        return Err(ModelError::Preprocess {
            reason: format!(
                "{} goal voxels (lumen next to the polyp) are more than the {} an anatomy can \
                 hold; check the polyp label",
                goal_idx.len(),
                crate::coverage::MAX_GOALS
            ),
        });
    }
    let polyp_idx: Vec<usize> = (0..n).filter(|&i| cls[i] == POLYP).collect();
    let target_count = target.iter().filter(|&&t| t).count();
    let centroid = |idx: &mut dyn Iterator<Item = usize>| {
        let (mut s, mut c) = (Vector3::zeros(), 0usize);
        for i in idx {
            s += Vector3::from(grid.centre(i));
            c += 1;
        }
        s / c as f64
    };
    let polyp_centroid = centroid(&mut polyp_idx.iter().copied());
    let central_polyp = *polyp_idx
        .iter()
        .min_by(|&&a, &&b| {
            let da = (Vector3::from(grid.centre(a)) - polyp_centroid).norm_squared();
            let db = (Vector3::from(grid.centre(b)) - polyp_centroid).norm_squared();
            da.total_cmp(&db).then(a.cmp(&b))
        })
        .unwrap();
    let target_centroid = centroid(&mut (0..n).filter(|&i| target[i]));
    drop(target);

    let entry_idx = grid.checked_index(entry).ok_or(ModelError::EntryOutside {
        voxel: entry,
        dims: grid.dims,
    })?;
    let path = centerline(
        &grid,
        cls,
        &d2,
        entry_idx,
        &goal_idx,
        settings.centerline_power,
    );
    let centerline_world: Vec<[f64; 3]> = path.iter().map(|&i| grid.centre(i)).collect();

    let (scope, scope_auto) = match scope_override {
        Some(o) => {
            check_scope_in_lumen(&grid, cls, o.position)?;
            (
                ScopePose::from_direction(o.position, o.direction, o.x_axis)?,
                false,
            )
        }
        None => {
            let cp = Vector3::from(grid.centre(central_polyp));
            let pos = choose_scope_position(&grid, cls, &centerline_world, cp, settings)?;
            let dir = target_centroid - Vector3::from(pos);
            (ScopePose::from_direction(pos, dir.into(), None)?, true)
        }
    };

    // Region of interest: all lumen the arms could reach, the goal voxels, plus a margin.
    let reach = settings.reach + grid.half_diagonal() + 1e-6;
    let sp = Vector3::from(scope.position);
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    let mut include = |i: usize| {
        let c = grid.coords(i);
        for a in 0..3 {
            lo[a] = lo[a].min(c[a]);
            hi[a] = hi[a].max(c[a]);
        }
    };
    for i in 0..n {
        if cls[i] == LUMEN && (Vector3::from(grid.centre(i)) - sp).norm() <= reach {
            include(i);
        }
    }
    for &g in &goal_idx {
        include(g);
    }
    let mut offset = [0usize; 3];
    let mut dims = [0usize; 3];
    for a in 0..3 {
        let m = (settings.crop_margin / grid.spacing[a]).ceil() as usize + 1;
        offset[a] = lo[a].saturating_sub(m);
        let end = (hi[a] + m).min(grid.dims[a] - 1);
        dims[a] = end - offset[a] + 1;
    }
    let mut crop_affine = grid.affine;
    let shift =
        grid.affine * Vector4::new(offset[0] as f64, offset[1] as f64, offset[2] as f64, 1.0);
    for r in 0..3 {
        crop_affine[(r, 3)] = shift[r];
    }
    let crop_grid = Grid {
        dims,
        spacing: grid.spacing,
        affine: crop_affine,
    };
    let mut crop = Vec::with_capacity(crop_grid.len());
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                crop.push(cls[grid.index(i + offset[0], j + offset[1], k + offset[2])]);
            }
        }
    }
    let goals = goal_idx
        .iter()
        .map(|&g| {
            let c = grid.coords(g);
            [c[0] as u32, c[1] as u32, c[2] as u32]
        })
        .collect();
    let mut anatomy = Anatomy {
        name: name.to_string(),
        source: grid,
        crop_offset: offset,
        crop: ClassVolume {
            grid: crop_grid,
            classes: crop,
        },
        goals,
        entry,
        scope,
        scope_auto,
        centerline: centerline_world,
        polyp_voxels: polyp_idx.len(),
        target_voxels: target_count,
        settings: *settings,
        hash: String::new(),
    };
    anatomy.hash = anatomy.compute_hash();
    Ok(anatomy)
}

/// A voxel of the centerline search that is lumen and not yet settled.
const OPEN: u8 = 1;
/// A goal voxel (the search ends at the first it settles).
const GOAL: u8 = 2;

/// Minimum-cost 26-connected lumen path from the entry to the nearest goal voxel, with cost per
/// mm `(EDT_max / EDT)^p` so the path keeps to the middle of the lumen (Wan et al. 2002).
fn centerline(
    grid: &Grid,
    cls: &[u8],
    d2: &[f64],
    entry: usize,
    goals: &[usize],
    power: f64,
) -> Vec<usize> {
    let n = grid.len();
    let edt_max = d2
        .iter()
        .zip(cls)
        .filter(|(_, c)| **c == LUMEN)
        .map(|(d, _)| *d)
        .fold(0.0f64, f64::max)
        .sqrt();
    // Each voxel's weight once (a `pow` per neighbour visit was most of the preprocessing:
    // every settled voxel looks at 26 neighbours); the values are the same function of the
    // voxel, so the path is too. A voxel's cost so far sits beside its weight, and whether it
    // is open (lumen not yet settled) and a goal share a byte: a neighbour visit then touches
    // two cache lines, not four (measured in docs/MODEL.md, "Centerline").
    let mut node: Vec<[f64; 2]> = (0..n)
        .into_par_iter()
        .map(|i| {
            let w = if cls[i] == LUMEN {
                libm::pow(edt_max / d2[i].sqrt(), power)
            } else {
                0.0
            };
            [f64::INFINITY, w]
        })
        .collect();
    let mut state: Vec<u8> = cls
        .par_iter()
        .map(|&c| if c == LUMEN { OPEN } else { 0 })
        .collect();
    for &g in goals {
        state[g] |= GOAL;
    }
    // (The entry is settled first whatever its class, as before.)
    state[entry] |= OPEN;
    let offsets: Vec<([i64; 3], f64)> = neighbours26()
        .map(|d| {
            let l = ((d[0] as f64 * grid.spacing[0]).powi(2)
                + (d[1] as f64 * grid.spacing[1]).powi(2)
                + (d[2] as f64 * grid.spacing[2]).powi(2))
            .sqrt();
            (d, l)
        })
        .collect();
    // The same neighbours as index offsets, for voxels off the volume's faces.
    let stride = [
        1i64,
        grid.dims[0] as i64,
        (grid.dims[0] * grid.dims[1]) as i64,
    ];
    let steps: Vec<isize> = offsets
        .iter()
        .map(|(d, _)| (d[0] * stride[0] + d[1] * stride[1] + d[2] * stride[2]) as isize)
        .collect();
    let mut parent = vec![u32::MAX; n];
    let mut heap = Frontier::new();
    node[entry][0] = 0.0;
    heap.push(0.0, entry as u32);
    let mut reached = entry;
    while let Some((cost, i)) = heap.pop() {
        let i = i as usize;
        if state[i] & OPEN == 0 {
            continue;
        }
        state[i] &= !OPEN;
        if state[i] & GOAL != 0 {
            reached = i;
            break;
        }
        let wi = node[i][1];
        let c = grid.coords(i);
        let interior = (0..3).all(|a| c[a] >= 1 && c[a] + 1 < grid.dims[a]);
        for (k, (d, l)) in offsets.iter().enumerate() {
            let j = if interior {
                i.wrapping_add_signed(steps[k])
            } else {
                match grid.checked_index([
                    c[0] as i64 + d[0],
                    c[1] as i64 + d[1],
                    c[2] as i64 + d[2],
                ]) {
                    Some(j) => j,
                    None => continue,
                }
            };
            if state[j] & OPEN == 0 {
                continue;
            }
            let nj = &mut node[j];
            let nc = cost + l * 0.5 * (wi + nj[1]);
            if nc < nj[0] {
                nj[0] = nc;
                parent[j] = i as u32;
                heap.push(nc, j as u32);
            }
        }
    }
    let mut path = vec![reached];
    let mut cur = reached;
    while parent[cur] != u32::MAX {
        cur = parent[cur] as usize;
        path.push(cur);
    }
    path.reverse();
    path
}

/// A given scope position must lie in the lumen connected to the entry: one outside the
/// volume or in tissue is almost always in the wrong frame (voxel indices, LPS), and would
/// only make both arms collide at their start.
fn check_scope_in_lumen(grid: &Grid, cls: &[u8], position: [f64; 3]) -> Result<()> {
    let inv = grid
        .affine
        .try_inverse()
        .ok_or_else(|| ModelError::BadScopePose {
            reason: "the affine is singular".into(),
        })?;
    let f = inv * Vector4::new(position[0], position[1], position[2], 1.0);
    let voxel = [
        nearest_index(f[0]),
        nearest_index(f[1]),
        nearest_index(f[2]),
    ];
    let where_ = format!("position {position:?} mm (RAS world frame) is in voxel {voxel:?}");
    match grid.checked_index(voxel) {
        None => Err(ModelError::BadScopePose {
            reason: format!("{where_}, outside the {:?} volume", grid.dims),
        }),
        Some(i) if cls[i] != LUMEN => Err(ModelError::BadScopePose {
            reason: format!("{where_}, which is not lumen connected to the entry voxel"),
        }),
        Some(_) => Ok(()),
    }
}

/// The furthest centerline point (not past the polyp) within `scope_max_distance` of the
/// central polyp voxel that sees it along an unobstructed straight line.
fn choose_scope_position(
    grid: &Grid,
    cls: &[u8],
    path: &[[f64; 3]],
    polyp: Vector3<f64>,
    settings: &PreprocessSettings,
) -> Result<[f64; 3]> {
    let dist = |p: &[f64; 3]| (Vector3::from(*p) - polyp).norm();
    // "Past the polyp": beyond the centerline point closest to it.
    let mut cut = 0;
    for (i, p) in path.iter().enumerate() {
        if dist(p) < dist(&path[cut]) {
            cut = i;
        }
    }
    let mut cands: Vec<(usize, f64)> = path[..=cut]
        .iter()
        .enumerate()
        .map(|(i, p)| (i, dist(p)))
        .filter(|(_, d)| *d <= settings.scope_max_distance)
        .collect();
    cands.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    let inv = grid
        .affine
        .try_inverse()
        .ok_or_else(|| ModelError::NoScopePose {
            reason: "the affine is singular".into(),
        })?;
    for (i, _) in &cands {
        if line_of_sight(grid, cls, &inv, Vector3::from(path[*i]), polyp) {
            return Ok(path[*i]);
        }
    }
    Err(ModelError::NoScopePose {
        reason: format!(
            "no centerline point within {} mm of the polyp has a line of sight to it ({} candidates)",
            settings.scope_max_distance,
            cands.len()
        ),
    })
}

/// Whether the segment from `from` to `to` passes only through lumen before it first enters a
/// polyp voxel (sampled every quarter of the smallest spacing).
pub(crate) fn line_of_sight(
    grid: &Grid,
    cls: &[u8],
    inv: &Matrix4<f64>,
    from: Vector3<f64>,
    to: Vector3<f64>,
) -> bool {
    let len = (to - from).norm();
    let step = grid.min_spacing() / 4.0;
    let steps = (len / step).ceil() as usize;
    for s in 0..=steps {
        let t = if steps == 0 {
            1.0
        } else {
            s as f64 / steps as f64
        };
        let p = from + (to - from) * t;
        let v = inv * Vector4::new(p.x, p.y, p.z, 1.0);
        let idx = [
            nearest_index(v[0]),
            nearest_index(v[1]),
            nearest_index(v[2]),
        ];
        match grid.checked_index(idx).map(|j| cls[j]) {
            Some(POLYP) => return true,
            Some(LUMEN) => {}
            _ => return false,
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Stream;
    use std::cmp::Reverse;
    use std::collections::BinaryHeap;

    /// The search as it was written before session 40 (a binary heap with an entry per
    /// improvement, bounds checked at every neighbour): the oracle for the path.
    fn reference(
        grid: &Grid,
        cls: &[u8],
        d2: &[f64],
        entry: usize,
        goals: &[usize],
        power: f64,
    ) -> Vec<usize> {
        let n = grid.len();
        let edt_max = (0..n)
            .filter(|&i| cls[i] == LUMEN)
            .map(|i| d2[i])
            .fold(0.0f64, f64::max)
            .sqrt();
        let weight = |i: usize| {
            if cls[i] == LUMEN {
                libm::pow(edt_max / d2[i].sqrt(), power)
            } else {
                0.0
            }
        };
        let mut is_goal = vec![false; n];
        for &g in goals {
            is_goal[g] = true;
        }
        let mut dist = vec![f64::INFINITY; n];
        let mut parent = vec![u32::MAX; n];
        let mut done = vec![false; n];
        let mut heap = BinaryHeap::new();
        dist[entry] = 0.0;
        heap.push(Reverse((0u64, entry)));
        let mut reached = entry;
        while let Some(Reverse((bits, i))) = heap.pop() {
            if done[i] {
                continue;
            }
            done[i] = true;
            if is_goal[i] {
                reached = i;
                break;
            }
            let c = grid.coords(i);
            for d in neighbours26() {
                let l = ((d[0] as f64 * grid.spacing[0]).powi(2)
                    + (d[1] as f64 * grid.spacing[1]).powi(2)
                    + (d[2] as f64 * grid.spacing[2]).powi(2))
                .sqrt();
                let Some(j) = grid.checked_index([
                    c[0] as i64 + d[0],
                    c[1] as i64 + d[1],
                    c[2] as i64 + d[2],
                ]) else {
                    continue;
                };
                if cls[j] != LUMEN || done[j] {
                    continue;
                }
                let nc = f64::from_bits(bits) + l * 0.5 * (weight(i) + weight(j));
                if nc < dist[j] {
                    dist[j] = nc;
                    parent[j] = i as u32;
                    heap.push(Reverse((nc.to_bits(), j)));
                }
            }
        }
        let mut path = vec![reached];
        while parent[*path.last().unwrap()] != u32::MAX {
            path.push(parent[*path.last().unwrap()] as usize);
        }
        path.reverse();
        path
    }

    /// At the largest power a path that starts at the wall costs so much (`16^16` per mm at the
    /// entry) that a step in the middle of the lumen no longer changes the sum: a neighbour is
    /// then pushed at the very cost just popped, and may have the smaller index (found by a
    /// review of session 40's queue, which refused such keys).
    #[test]
    fn steps_lost_to_rounding_keep_the_reference_path() {
        let all_lumen = |dims: [usize; 3], spacing: [f64; 3]| {
            let grid = Grid {
                dims,
                spacing,
                affine: Matrix4::new_nonuniform_scaling(&Vector3::from(spacing)),
            };
            let cls = vec![LUMEN; grid.len()];
            let d2 = squared_edt(dims, spacing, &vec![false; grid.len()], true);
            (grid, cls, d2)
        };
        let (grid, cls, d2) = all_lumen([40, 1, 1], [1.0, 16.0, 16.0]);
        let want = reference(&grid, &cls, &d2, 39, &[0], 16.0);
        assert_eq!(want, (0..40).rev().collect::<Vec<_>>());
        assert_eq!(centerline(&grid, &cls, &d2, 39, &[0], 16.0), want);
        let (grid, cls, d2) = all_lumen([24, 24, 24], [1.0; 3]);
        let far = grid.len() - 1;
        for power in [8.0, 12.0, 16.0] {
            assert_eq!(
                centerline(&grid, &cls, &d2, 0, &[far], power),
                reference(&grid, &cls, &d2, 0, &[far], power),
                "power {power}"
            );
        }
    }

    #[test]
    fn the_centerline_is_the_reference_searchs_path() {
        for seed in 0..60u64 {
            let mut rng = Stream::new(&[seed, 40]);
            let dims = [
                1 + rng.below(9) as usize,
                1 + rng.below(9) as usize,
                1 + rng.below(12) as usize,
            ];
            // Equal spacings tie many paths exactly (the voxel index decides); unequal ones
            // weigh the axes differently.
            let spacing = if seed % 2 == 0 {
                [1.0; 3]
            } else {
                [
                    0.5 + rng.uniform(),
                    0.5 + rng.uniform(),
                    0.5 + rng.uniform(),
                ]
            };
            let grid = Grid {
                dims,
                spacing,
                affine: Matrix4::new_nonuniform_scaling(&Vector3::from(spacing)),
            };
            let n = grid.len();
            // Mostly lumen, touching every face, with random walls; the entry may be a wall.
            let cls: Vec<u8> = (0..n)
                .map(|_| if rng.below(4) == 0 { WALL } else { LUMEN })
                .collect();
            let tissue: Vec<bool> = cls.iter().map(|&c| c != LUMEN).collect();
            let d2 = squared_edt(dims, spacing, &tissue, true);
            let entry = rng.below(n as u64) as usize;
            let goals: Vec<usize> = (0..n)
                .filter(|&i| cls[i] == LUMEN && rng.below(n as u64 / 4 + 1) == 0)
                .collect();
            for power in [0.0, 2.0] {
                assert_eq!(
                    centerline(&grid, &cls, &d2, entry, &goals, power),
                    reference(&grid, &cls, &d2, entry, &goals, power),
                    "seed {seed}, dims {dims:?}, power {power}"
                );
            }
        }
    }
}
