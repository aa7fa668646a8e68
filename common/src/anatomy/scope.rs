//! The scope pose: where the colonoscope face sits and how its frame is oriented in the world.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Scope frame in world coordinates: origin at the centre of the scope face, `z` along the
/// scope axis. `rotation` is row-major; its columns are the scope x, y, z axes in world.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScopePose {
    pub position: [f64; 3],
    pub rotation: [[f64; 3]; 3],
}

/// Whether `r` is a proper rotation to 1e-9: orthonormal rows and determinant +1 (a blob's
/// pose is checked with it; poses made here are orthonormal to rounding).
pub fn is_rotation(r: &[[f64; 3]; 3]) -> bool {
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let orthonormal = (0..3).all(|i| {
        (0..3).all(|j| {
            let want = if i == j { 1.0 } else { 0.0 };
            (dot(&r[i], &r[j]) - want).abs() <= 1e-9
        })
    });
    let det = r[0][0] * (r[1][1] * r[2][2] - r[1][2] * r[2][1])
        - r[0][1] * (r[1][0] * r[2][2] - r[1][2] * r[2][0])
        + r[0][2] * (r[1][0] * r[2][1] - r[1][1] * r[2][0]);
    orthonormal && det > 0.0
}

/// A user-given pose (manifest `[scope]` table): a position, an axis direction, and
/// optionally the x axis (otherwise the roll rule of SPEC section 2 picks it).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScopeOverride {
    pub position: [f64; 3],
    pub direction: [f64; 3],
    #[serde(default)]
    pub x_axis: Option<[f64; 3]>,
}

impl ScopePose {
    /// A pose from a position and axis direction. The x axis is `x_hint` made orthogonal to
    /// `z`, or else `normalize(z x e)` with `e` the world axis least aligned with `z` (lowest
    /// axis index on ties); `y = z x x`.
    pub fn from_direction(
        position: [f64; 3],
        direction: [f64; 3],
        x_hint: Option<[f64; 3]>,
    ) -> Result<Self> {
        let bad = |reason: &str| ModelError::BadScopePose {
            reason: reason.to_string(),
        };
        if position
            .iter()
            .chain(direction.iter())
            .any(|v| !v.is_finite())
        {
            return Err(bad("position and direction must be finite"));
        }
        let d = Vector3::from(direction);
        let n = d.norm();
        if n < 1e-9 {
            return Err(bad("direction is zero"));
        }
        let z = d / n;
        let x = match x_hint {
            Some(h) => {
                let h = Vector3::from(h);
                if h.iter().any(|v| !v.is_finite()) {
                    return Err(bad("x_axis must be finite"));
                }
                let o = h - z * h.dot(&z);
                if o.norm() < 1e-6 {
                    return Err(bad("x_axis is parallel to the direction"));
                }
                o.normalize()
            }
            None => {
                let mut axis = 0;
                for a in 1..3 {
                    if z[a].abs() < z[axis].abs() {
                        axis = a;
                    }
                }
                let mut e = Vector3::zeros();
                e[axis] = 1.0;
                z.cross(&e).normalize()
            }
        };
        let y = z.cross(&x);
        let r = Matrix3::from_columns(&[x, y, z]);
        let mut rotation = [[0.0; 3]; 3];
        for (i, row) in rotation.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = r[(i, j)];
            }
        }
        Ok(Self { position, rotation })
    }

    pub fn matrix(&self) -> Matrix3<f64> {
        let r = &self.rotation;
        Matrix3::new(
            r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2], r[2][0], r[2][1], r[2][2],
        )
    }

    /// The scope axis (z) in world.
    pub fn direction(&self) -> [f64; 3] {
        [
            self.rotation[0][2],
            self.rotation[1][2],
            self.rotation[2][2],
        ]
    }

    /// A scope-frame point in world coordinates.
    pub fn to_world(&self, p: [f64; 3]) -> [f64; 3] {
        let w = self.matrix() * Vector3::from(p) + Vector3::from(self.position);
        w.into()
    }

    /// A world point in the scope frame.
    pub fn to_scope(&self, w: [f64; 3]) -> [f64; 3] {
        let s = self.matrix().transpose() * (Vector3::from(w) - Vector3::from(self.position));
        s.into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_is_right_handed_and_orthonormal() {
        for dir in [
            [0.0, 0.0, 1.0],
            [1.0, 2.0, -3.0],
            [0.0, -1.0, 0.0],
            [1.0, 1.0, 1.0],
        ] {
            let p = ScopePose::from_direction([1.0, 2.0, 3.0], dir, None).unwrap();
            let m = p.matrix();
            assert!((m.transpose() * m - Matrix3::identity()).norm() < 1e-12);
            assert!((m.determinant() - 1.0).abs() < 1e-12);
            let z = Vector3::from(p.direction());
            assert!((z - Vector3::from(dir).normalize()).norm() < 1e-12);
            let back = p.to_scope(p.to_world([0.3, -2.0, 7.0]));
            assert!((Vector3::from(back) - Vector3::new(0.3, -2.0, 7.0)).norm() < 1e-12);
        }
        // z along world z: least aligned axis is x, so scope x = z cross e_x = e_y.
        let p = ScopePose::from_direction([0.0; 3], [0.0, 0.0, 2.0], None).unwrap();
        assert_eq!(p.matrix().column(0), Vector3::new(0.0, 1.0, 0.0));
        assert!(ScopePose::from_direction([0.0; 3], [0.0; 3], None).is_err());
        assert!(
            ScopePose::from_direction([0.0; 3], [0.0, 0.0, 1.0], Some([0.0, 0.0, 5.0])).is_err()
        );
    }
}
