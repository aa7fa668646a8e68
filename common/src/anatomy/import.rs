//! From a raw label map to the three internal classes (SPEC section 2): the user says which
//! labels are free space (or which are obstacles) and which is the polyp; free voxels not
//! 6-connected to the entry voxel become tissue.

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};
use crate::volume::{ClassVolume, LUMEN, LabelVolume, NEIGHBOURS6, POLYP, WALL, neighbours26};

/// How raw labels map onto free space and tissue.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelRule {
    /// These labels are free space (lumen / air); every other label is tissue.
    Free(Vec<i64>),
    /// These labels are obstacles (wall); every other label is free space.
    Obstacle(Vec<i64>),
}

/// The label values of one label map.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct LabelSpec {
    pub rule: LabelRule,
    pub polyp: i64,
}

impl LabelSpec {
    fn validate(&self) -> Result<()> {
        let (list, what) = match &self.rule {
            LabelRule::Free(l) => (l, "free"),
            LabelRule::Obstacle(l) => (l, "obstacle"),
        };
        if list.contains(&self.polyp) {
            return Err(ModelError::LabelMap {
                reason: format!(
                    "polyp label {} is also listed as a {what} label",
                    self.polyp
                ),
            });
        }
        if matches!(self.rule, LabelRule::Free(_)) && list.is_empty() {
            return Err(ModelError::LabelMap {
                reason: "no free labels given".into(),
            });
        }
        Ok(())
    }

    #[inline]
    fn class_of(&self, label: i64) -> u8 {
        if label == self.polyp {
            return POLYP;
        }
        let free = match &self.rule {
            LabelRule::Free(l) => l.contains(&label),
            LabelRule::Obstacle(l) => !l.contains(&label),
        };
        if free { LUMEN } else { WALL }
    }
}

/// Maps labels to classes, keeps only the lumen 6-connected to `entry`, and checks that the
/// entry is free and the polyp touches (26-adjacent) that lumen.
pub fn classify(vol: &LabelVolume, spec: &LabelSpec, entry: [i64; 3]) -> Result<ClassVolume> {
    spec.validate()?;
    let grid = vol.grid;
    if vol.labels.len() != grid.len() {
        return Err(ModelError::LabelMap {
            reason: format!(
                "{} labels for a volume of {:?} = {} voxels",
                vol.labels.len(),
                grid.dims,
                grid.len()
            ),
        });
    }
    let e = grid.checked_index(entry).ok_or(ModelError::EntryOutside {
        voxel: entry,
        dims: grid.dims,
    })?;
    // Distinct labels are few; map each once.
    let mut cache: Vec<(i64, u8)> = Vec::new();
    let mut raw = Vec::with_capacity(grid.len());
    for &l in &vol.labels {
        let c = match cache.iter().find(|(k, _)| *k == l) {
            Some(&(_, c)) => c,
            None => {
                let c = spec.class_of(l);
                if cache.len() < 64 {
                    cache.push((l, c));
                }
                c
            }
        };
        raw.push(c);
    }
    if raw[e] != LUMEN {
        return Err(ModelError::EntryNotFree {
            voxel: entry,
            label: vol.labels[e],
        });
    }
    if !raw.contains(&POLYP) {
        return Err(ModelError::PolypMissing { label: spec.polyp });
    }
    // Flood fill the lumen from the entry voxel (6-connected).
    const SEEN: u8 = 255;
    let mut stack = vec![e];
    raw[e] = SEEN;
    while let Some(i) = stack.pop() {
        let c = grid.coords(i);
        for d in NEIGHBOURS6 {
            let n = [c[0] as i64 + d[0], c[1] as i64 + d[1], c[2] as i64 + d[2]];
            if let Some(j) = grid.checked_index(n)
                && raw[j] == LUMEN
            {
                raw[j] = SEEN;
                stack.push(j);
            }
        }
    }
    for c in &mut raw {
        *c = match *c {
            SEEN => LUMEN,
            LUMEN => WALL,
            other => other,
        };
    }
    let classes = ClassVolume { grid, classes: raw };
    let touches = (0..grid.len()).any(|i| {
        classes.classes[i] == POLYP && {
            let c = grid.coords(i);
            neighbours26().any(|d| {
                grid.checked_index([c[0] as i64 + d[0], c[1] as i64 + d[1], c[2] as i64 + d[2]])
                    .is_some_and(|j| classes.classes[j] == LUMEN)
            })
        }
    });
    if !touches {
        return Err(ModelError::PolypUnreachable);
    }
    Ok(classes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Grid;
    use nalgebra::Matrix4;

    fn vol(dims: [usize; 3], f: impl Fn(usize, usize, usize) -> i64) -> LabelVolume {
        let grid = Grid {
            dims,
            spacing: [1.0; 3],
            affine: Matrix4::identity(),
        };
        let mut labels = vec![0; grid.len()];
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    labels[grid.index(i, j, k)] = f(i, j, k);
                }
            }
        }
        LabelVolume { grid, labels }
    }

    #[test]
    fn wall_segmentation_removes_the_body_outside() {
        // A box wall (label 5) enclosing a cavity, body (label 0) outside, polyp (7) inside.
        let v = vol([9, 9, 9], |i, j, k| {
            let edge = |x| x == 1 || x == 7;
            if (i, j, k) == (4, 4, 2) {
                7
            } else if (edge(i) && (1..=7).contains(&j) && (1..=7).contains(&k))
                || (edge(j) && (1..=7).contains(&i) && (1..=7).contains(&k))
                || (edge(k) && (1..=7).contains(&i) && (1..=7).contains(&j))
            {
                5
            } else {
                0
            }
        });
        let spec = LabelSpec {
            rule: LabelRule::Obstacle(vec![5]),
            polyp: 7,
        };
        let c = classify(&v, &spec, [4, 4, 4]).unwrap();
        assert_eq!(
            c.classes[c.grid.index(0, 0, 0)],
            WALL,
            "body must become tissue"
        );
        assert_eq!(c.classes[c.grid.index(4, 4, 4)], LUMEN);
        assert_eq!(c.classes[c.grid.index(4, 4, 2)], POLYP);
        // The same map read with free labels.
        let spec2 = LabelSpec {
            rule: LabelRule::Free(vec![0]),
            polyp: 7,
        };
        assert_eq!(classify(&v, &spec2, [4, 4, 4]).unwrap(), c);
    }

    #[test]
    fn refusals() {
        let v = vol([5, 5, 5], |i, _, _| if i == 0 { 2 } else { 0 });
        let obst = |p| LabelSpec {
            rule: LabelRule::Obstacle(vec![1]),
            polyp: p,
        };
        assert!(matches!(
            classify(&v, &obst(2), [9, 0, 0]),
            Err(ModelError::EntryOutside { .. })
        ));
        assert!(matches!(
            classify(&v, &obst(2), [0, 0, 0]),
            Err(ModelError::EntryNotFree { label: 2, .. })
        ));
        assert!(matches!(
            classify(&v, &obst(3), [2, 2, 2]),
            Err(ModelError::PolypMissing { label: 3 })
        ));
        // Polyp sealed off by a wall plane at i = 1.
        let sealed = vol([5, 5, 5], |i, _, _| match i {
            0 => 2,
            1 => 1,
            _ => 0,
        });
        assert!(matches!(
            classify(&sealed, &obst(2), [3, 3, 3]),
            Err(ModelError::PolypUnreachable)
        ));
        let both = LabelSpec {
            rule: LabelRule::Free(vec![0, 2]),
            polyp: 2,
        };
        assert!(classify(&v, &both, [3, 3, 3]).is_err());
    }
}
