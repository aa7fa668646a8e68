//! Seeded synthetic colon segments (SPEC section 2) and the fixed set `synthetic-0..4`.
//!
//! A tube of radius 20-30 mm follows a smooth 3D curve `c(t) = (ax sin(wx t + px),
//! ay sin(wy t + py), t)`; haustral folds are periodic inward ridges (Gaussian in the axial
//! coordinate, modulated around the circumference by the three taeniae); a 3 mm wall surrounds
//! the lumen and the body outside is background, as in a wall segmentation. A sessile (dome) or
//! pedunculated (stalk and head) polyp sits on the wall. Each voxel's distance to the curve is
//! found by Newton's method on the exact curve, so walls are smooth at any curvature.

use std::collections::HashMap;
use std::f64::consts::{PI, TAU};
use std::sync::{Arc, Mutex, OnceLock};

use nalgebra::{Matrix4, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::manifest::Manifest;
use super::{Anatomy, LabelRule, LabelSpec, PreprocessSettings, classify, preprocess};
use crate::error::{ModelError, Result};
use crate::rng::Stream;
use crate::volume::{Grid, LabelVolume};

/// Raw label values written by the generator (a wall segmentation).
pub const LABEL_BACKGROUND: i64 = 0;
pub const LABEL_WALL: i64 = 1;
pub const LABEL_POLYP: i64 = 2;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PolypKind {
    Sessile,
    Pedunculated,
}

/// One sinusoidal bend of the curve along one axis.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Bend {
    pub amplitude: f64,
    pub wavelength: f64,
    pub phase: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SyntheticParams {
    /// Axial extent of the segment, mm.
    pub length: f64,
    /// Lumen radius between folds, mm.
    pub radius: f64,
    /// Wall thickness, mm.
    pub wall: f64,
    pub bend_x: Bend,
    pub bend_y: Bend,
    pub fold_depth: f64,
    pub fold_period: f64,
    pub fold_width: f64,
    pub fold_offset: f64,
    pub fold_twist: f64,
    pub polyp_kind: PolypKind,
    pub polyp_radius: f64,
    /// Axial position of the polyp base.
    pub polyp_t: f64,
    /// Angle of the polyp base around the tube.
    pub polyp_angle: f64,
    /// Axial position of the entry voxel.
    pub entry_t: f64,
}

impl SyntheticParams {
    /// The fixed five, mirroring the paper's five-anatomy study: varied lumen radius,
    /// curvature, folds, polyp size, kind and placement.
    pub fn fixed(i: u64) -> Option<Self> {
        let b = |amplitude, wavelength, phase| Bend {
            amplitude,
            wavelength,
            phase,
        };
        // (radius, bend x, bend y, fold depth, period, width, polyp kind, radius, t, angle)
        let p = match i {
            0 => (
                25.0,
                b(15.0, 260.0, 0.3),
                b(8.0, 300.0, 1.1),
                4.0,
                30.0,
                3.0,
                PolypKind::Sessile,
                8.0,
                130.0,
                0.5,
            ),
            1 => (
                21.0,
                b(22.0, 220.0, -0.7),
                b(12.0, 280.0, 2.0),
                5.0,
                26.0,
                2.5,
                PolypKind::Pedunculated,
                6.0,
                125.0,
                2.4,
            ),
            2 => (
                29.0,
                b(10.0, 320.0, 1.9),
                b(18.0, 240.0, -0.4),
                3.0,
                34.0,
                3.5,
                PolypKind::Sessile,
                11.0,
                135.0,
                -1.2,
            ),
            3 => (
                23.0,
                b(18.0, 200.0, 0.0),
                b(16.0, 260.0, 0.8),
                6.0,
                24.0,
                2.5,
                PolypKind::Sessile,
                5.0,
                120.0,
                3.0,
            ),
            4 => (
                27.0,
                b(6.0, 300.0, 2.6),
                b(25.0, 230.0, -1.5),
                4.5,
                28.0,
                3.0,
                PolypKind::Pedunculated,
                9.0,
                140.0,
                -2.5,
            ),
            _ => return None,
        };
        Some(Self {
            length: 200.0,
            radius: p.0,
            wall: 3.0,
            bend_x: p.1,
            bend_y: p.2,
            fold_depth: p.3,
            fold_period: p.4,
            fold_width: p.5,
            fold_offset: 7.0 + i as f64 * 3.0,
            fold_twist: 0.4 * i as f64,
            polyp_kind: p.6,
            polyp_radius: p.7,
            polyp_t: p.8,
            polyp_angle: p.9,
            entry_t: 3.0,
        })
    }

    /// Random parameters from a seed, within the SPEC ranges.
    pub fn from_seed(seed: u64) -> Self {
        let mut r = Stream::new(&[0x5eed_c010, seed]);
        let radius = r.range(20.0, 30.0);
        // Keep the curve's radius of curvature above twice the tube radius.
        let bend = |r: &mut Stream| {
            let wavelength = r.range(200.0, 320.0);
            let w = TAU / wavelength;
            let amax = (0.5 / (2.0 * (radius + 3.0)) / (w * w)).min(25.0);
            Bend {
                amplitude: r.range(0.0, amax),
                wavelength,
                phase: r.range(-PI, PI),
            }
        };
        let bend_x = bend(&mut r);
        let bend_y = bend(&mut r);
        let kind = if r.uniform() < 0.5 {
            PolypKind::Sessile
        } else {
            PolypKind::Pedunculated
        };
        let polyp_radius = match kind {
            PolypKind::Sessile => r.range(4.0, 12.0),
            PolypKind::Pedunculated => r.range(4.0, 9.0),
        };
        Self {
            length: 200.0,
            radius,
            wall: 3.0,
            bend_x,
            bend_y,
            fold_depth: r.range(2.0, 6.0),
            fold_period: r.range(22.0, 36.0),
            fold_width: r.range(2.0, 3.5),
            fold_offset: r.range(0.0, 20.0),
            fold_twist: r.range(-3.0, 3.0),
            polyp_kind: kind,
            polyp_radius,
            polyp_t: r.range(115.0, 145.0),
            polyp_angle: r.range(-PI, PI),
            entry_t: 3.0,
        }
    }

    pub fn for_index(i: u64) -> Self {
        Self::fixed(i).unwrap_or_else(|| Self::from_seed(i))
    }

    /// The curve, its first and second derivatives at `t`.
    #[inline]
    fn curve(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let ax = |b: &Bend| {
            let w = TAU / b.wavelength;
            let (s, c) = libm::sincos(w * t + b.phase);
            (
                b.amplitude * s,
                b.amplitude * w * c,
                -b.amplitude * w * w * s,
            )
        };
        let (x, x1, x2) = ax(&self.bend_x);
        let (y, y1, y2) = ax(&self.bend_y);
        (
            Vector3::new(x, y, t),
            Vector3::new(x1, y1, 1.0),
            Vector3::new(x2, y2, 0.0),
        )
    }

    /// The local frame (tangent, normal, binormal) at `t`.
    #[inline]
    fn frame(&self, d1: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
        let t = d1.normalize();
        let n = (Vector3::x() - t * t.x).normalize();
        (t, n, t.cross(&n))
    }

    /// Lumen radius at axial position `t` and angle `theta` around the tube.
    #[inline]
    fn lumen_radius(&self, t: f64, theta: f64) -> f64 {
        let u0 = t - self.fold_offset;
        let u = u0 - self.fold_period * libm::round(u0 / self.fold_period);
        let ridge = libm::exp(-(u / self.fold_width) * (u / self.fold_width));
        let around = 0.65 + 0.35 * libm::cos(3.0 * theta + self.fold_twist);
        self.radius - self.fold_depth * ridge * around
    }

    /// Distance to the curve, the nearest axial parameter and the angle around the tube.
    #[inline]
    fn locate(&self, p: &Vector3<f64>) -> (f64, f64, f64) {
        let mut t = p.z;
        for _ in 0..6 {
            let (c, c1, c2) = self.curve(t);
            let d = c - p;
            let f1 = d.dot(&c1);
            let f2 = c1.dot(&c1) + d.dot(&c2);
            if f2 <= 0.0 {
                break;
            }
            let step = f1 / f2;
            t = (t - step).clamp(p.z - 60.0, p.z + 60.0);
            if step.abs() < 1e-9 {
                break;
            }
        }
        let (c, c1, _) = self.curve(t);
        let (_, n, b) = self.frame(&c1);
        let v = p - c;
        (v.norm(), t, libm::atan2(v.dot(&b), v.dot(&n)))
    }

    /// Generates the label map, its label values and the entry voxel.
    pub fn generate(&self) -> (LabelVolume, LabelSpec, [i64; 3]) {
        let outer = self.radius + self.wall + 3.0;
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        let mut max_slope: f64 = 0.0;
        let mut t = -10.0;
        while t <= self.length + 10.0 {
            let (c, c1, _) = self.curve(t);
            for a in 0..2 {
                lo[a] = lo[a].min(c[a]);
                hi[a] = hi[a].max(c[a]);
            }
            max_slope = max_slope.max((c1.x * c1.x + c1.y * c1.y).sqrt());
            t += 0.5;
        }
        let origin = [libm::floor(lo[0] - outer), libm::floor(lo[1] - outer), 0.0];
        let dims = [
            (libm::ceil(hi[0] + outer) - origin[0]) as usize + 1,
            (libm::ceil(hi[1] + outer) - origin[1]) as usize + 1,
            self.length as usize + 1,
        ];
        let mut affine = Matrix4::identity();
        for a in 0..3 {
            affine[(a, 3)] = origin[a];
        }
        let grid = Grid {
            dims,
            spacing: [1.0; 3],
            affine,
        };
        // Polyp geometry.
        let (cp, c1p, _) = self.curve(self.polyp_t);
        let (_, np, bp) = self.frame(&c1p);
        let out = np * libm::cos(self.polyp_angle) + bp * libm::sin(self.polyp_angle);
        let base = cp + out * self.lumen_radius(self.polyp_t, self.polyp_angle);
        let r = self.polyp_radius;
        let (head, head_r, stalk) = match self.polyp_kind {
            PolypKind::Sessile => (base - out * (0.3 * r), r, None),
            PolypKind::Pedunculated => {
                let h = base - out * (1.7 * r);
                (h, r, Some((base + out, h, (0.4 * r).max(1.5))))
            }
        };
        let in_polyp = |p: &Vector3<f64>| {
            if (p - head).norm() <= head_r {
                return true;
            }
            if let Some((a, b, rad)) = stalk {
                let ab: Vector3<f64> = b - a;
                let s = ((p - a).dot(&ab) / ab.norm_squared()).clamp(0.0, 1.0);
                return (p - (a + ab * s)).norm() <= rad;
            }
            false
        };
        // A slice's xy distance bounds the true distance from below by cos(slope).
        let reject = (self.radius + self.wall + 1.0) * (1.0 + max_slope * max_slope).sqrt();
        let mut labels = vec![LABEL_BACKGROUND; grid.len()];
        // Slices are independent (each voxel's label is a function of its centre alone).
        labels
            .par_chunks_mut(dims[0] * dims[1])
            .enumerate()
            .for_each(|(k, slice)| {
                let z = k as f64;
                let (cz, _, _) = self.curve(z);
                for j in 0..dims[1] {
                    let y = origin[1] + j as f64;
                    for i in 0..dims[0] {
                        let x = origin[0] + i as f64;
                        if ((x - cz.x) * (x - cz.x) + (y - cz.y) * (y - cz.y)).sqrt() > reject + 2.0
                        {
                            continue;
                        }
                        let p = Vector3::new(x, y, z);
                        let (dist, t, theta) = self.locate(&p);
                        let rl = self.lumen_radius(t, theta);
                        let idx = i + dims[0] * j;
                        if dist < rl + 0.5 * self.wall && in_polyp(&p) {
                            slice[idx] = LABEL_POLYP;
                        } else if dist >= rl && dist < rl + self.wall {
                            slice[idx] = LABEL_WALL;
                        }
                    }
                }
            });
        let (ce, _, _) = self.curve(self.entry_t);
        let entry = [
            libm::round(ce.x - origin[0]) as i64,
            libm::round(ce.y - origin[1]) as i64,
            libm::round(ce.z - origin[2]) as i64,
        ];
        let spec = LabelSpec {
            rule: LabelRule::Obstacle(vec![LABEL_WALL]),
            polyp: LABEL_POLYP,
        };
        (LabelVolume { grid, labels }, spec, entry)
    }
}

/// `synthetic-N` to `N`.
pub fn parse_name(name: &str) -> Option<u64> {
    name.strip_prefix("synthetic-")?.parse().ok()
}

/// The canonical name of synthetic anatomy `n`.
pub fn name(n: u64) -> String {
    format!("synthetic-{n}")
}

/// Builds (and caches for the process) the preprocessed synthetic anatomy `n`.
pub fn build(n: u64) -> Result<Anatomy> {
    static CACHE: OnceLock<Mutex<HashMap<u64, Arc<Anatomy>>>> = OnceLock::new();
    let cache = CACHE.get_or_init(Default::default);
    if let Some(a) = cache.lock().unwrap().get(&n) {
        return Ok((**a).clone());
    }
    let (vol, spec, entry) = SyntheticParams::for_index(n).generate();
    let classes = classify(&vol, &spec, entry)?;
    let a = preprocess(
        &name(n),
        &classes,
        entry,
        None,
        &PreprocessSettings::default(),
    )?;
    cache.lock().unwrap().insert(n, Arc::new(a.clone()));
    Ok(a)
}

/// Writes synthetic anatomy `n` as a label map plus a manifest beside it (same stem,
/// `.toml`), so that importing the manifest reproduces the same anatomy and hash.
pub fn export(n: u64, out: &std::path::Path) -> Result<std::path::PathBuf> {
    let fname = out
        .file_name()
        .and_then(|f| f.to_str())
        .unwrap_or("")
        .to_string();
    // Only the names the manifest reader takes (`manifest::read_label_file`), so that the
    // manifest written beside the file loads.
    if !(fname.ends_with(".nrrd") || fname.ends_with(".nii") || fname.ends_with(".nii.gz")) {
        return Err(ModelError::Unsupported {
            format: "label map",
            path: out.to_path_buf(),
            reason: "write .nii, .nii.gz or .nrrd".into(),
        });
    }
    let (vol, spec, entry) = SyntheticParams::for_index(n).generate();
    if fname.ends_with(".nrrd") {
        crate::nrrd::write(out, &vol)?;
    } else {
        crate::nifti::write(out, &vol)?;
    }
    let stem = fname
        .trim_end_matches(".gz")
        .trim_end_matches(".nii")
        .trim_end_matches(".nrrd")
        .to_string();
    let manifest_path = out.with_file_name(format!("{stem}.toml"));
    let LabelRule::Obstacle(obstacles) = spec.rule else {
        unreachable!("the generator writes a wall segmentation")
    };
    Manifest {
        name: Some(name(n)),
        label_file: fname.into(),
        free_labels: None,
        obstacle_labels: Some(obstacles),
        polyp_label: spec.polyp,
        entry_voxel: entry,
        scope: None,
        preprocess: None,
    }
    .write(&manifest_path)?;
    Ok(manifest_path)
}
