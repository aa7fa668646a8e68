//! Anatomies (SPEC section 2): import of label maps, preprocessing, synthetic colons, the
//! manifest format, the shippable preprocessed form with its content hash, and rendering.
//!
//! Everywhere an anatomy is named, [`load`] accepts `synthetic-N`, a manifest (`.toml`) or a
//! preprocessed blob (`.dxa`, as shipped to workers).

mod frontier;
pub mod import;
pub mod manifest;
pub mod preprocess;
pub mod render;
pub mod scope;
pub mod synthetic;

use std::io::{Read, Write};
use std::path::Path;

use flate2::Compression;
use flate2::read::GzDecoder;
use flate2::write::GzEncoder;
use nalgebra::Matrix4;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

pub use import::{LabelRule, LabelSpec, classify};
pub use preprocess::{PreprocessSettings, preprocess};
pub use scope::{ScopeOverride, ScopePose};

use crate::error::{ModelError, Result};
use crate::volume::{ClassVolume, Grid};

/// A preprocessed anatomy: everything an evaluator needs, small enough to ship.
#[derive(Clone, Debug, PartialEq)]
pub struct Anatomy {
    /// Display name (not part of the hash).
    pub name: String,
    /// Geometry of the label volume it came from.
    pub source: Grid,
    /// Index of the crop's first voxel in the source volume.
    pub crop_offset: [usize; 3],
    /// The region of interest: classes and geometry (affine of the crop's own indices).
    pub crop: ClassVolume,
    /// Goal voxels, as indices into the source volume, ascending in linear index.
    pub goals: Vec<[u32; 3]>,
    /// Entry (rectum) voxel, source indices.
    pub entry: [i64; 3],
    pub scope: ScopePose,
    /// Whether the scope pose was chosen automatically (else given in the manifest).
    pub scope_auto: bool,
    /// The lumen centerline from the entry to the polyp region, world mm.
    pub centerline: Vec<[f64; 3]>,
    pub polyp_voxels: usize,
    pub target_voxels: usize,
    pub settings: PreprocessSettings,
    /// Hex SHA-256 of the canonical form of everything above but the name.
    pub hash: String,
}

fn affine_rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut r = [[0.0; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    r
}

fn affine_from_rows(r: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| r[i][j])
}

/// The metadata part of a blob (everything but the class voxels).
#[derive(Serialize, Deserialize)]
struct BlobMeta {
    format: u32,
    name: String,
    source_dims: [usize; 3],
    spacing: [f64; 3],
    source_affine: [[f64; 4]; 4],
    crop_offset: [usize; 3],
    crop_dims: [usize; 3],
    goals: Vec<[u32; 3]>,
    entry: [i64; 3],
    scope: ScopePose,
    scope_auto: bool,
    centerline: Vec<[f64; 3]>,
    polyp_voxels: usize,
    target_voxels: usize,
    settings: PreprocessSettings,
    hash: String,
}

const BLOB_MAGIC: &[u8; 8] = b"DXANAT1\n";

impl Anatomy {
    /// SHA-256 over a canonical little-endian encoding of every field but the name.
    pub fn compute_hash(&self) -> String {
        let mut h = Sha256::new();
        let mut f = |x: f64| h.update(x.to_bits().to_le_bytes());
        for v in self.source.spacing {
            f(v);
        }
        for row in affine_rows(&self.source.affine) {
            for v in row {
                f(v);
            }
        }
        for v in self.scope.position {
            f(v);
        }
        for row in self.scope.rotation {
            for v in row {
                f(v);
            }
        }
        for p in &self.centerline {
            for v in p {
                f(*v);
            }
        }
        let s = &self.settings;
        for v in [
            s.resection_margin,
            s.scope_max_distance,
            s.centerline_power,
            s.crop_margin,
            s.reach,
        ] {
            f(v);
        }
        h.update(b"dexopt-anatomy-v1");
        for v in self
            .source
            .dims
            .iter()
            .chain(&self.crop_offset)
            .chain(&self.crop.grid.dims)
        {
            h.update((*v as u64).to_le_bytes());
        }
        for v in self.entry {
            h.update(v.to_le_bytes());
        }
        h.update([u8::from(self.scope_auto)]);
        h.update((self.polyp_voxels as u64).to_le_bytes());
        h.update((self.target_voxels as u64).to_le_bytes());
        h.update((self.goals.len() as u64).to_le_bytes());
        for g in &self.goals {
            for v in g {
                h.update(v.to_le_bytes());
            }
        }
        h.update(&self.crop.classes);
        hex::encode(h.finalize())
    }

    /// The shippable binary form: magic, JSON metadata, gzip-compressed class voxels.
    pub fn to_bytes(&self) -> Vec<u8> {
        let meta = BlobMeta {
            format: 1,
            name: self.name.clone(),
            source_dims: self.source.dims,
            spacing: self.source.spacing,
            source_affine: affine_rows(&self.source.affine),
            crop_offset: self.crop_offset,
            crop_dims: self.crop.grid.dims,
            goals: self.goals.clone(),
            entry: self.entry,
            scope: self.scope,
            scope_auto: self.scope_auto,
            centerline: self.centerline.clone(),
            polyp_voxels: self.polyp_voxels,
            target_voxels: self.target_voxels,
            settings: self.settings,
            hash: self.hash.clone(),
        };
        let json = serde_json::to_vec(&meta).expect("metadata serialises");
        let mut out = BLOB_MAGIC.to_vec();
        out.extend_from_slice(&(json.len() as u64).to_le_bytes());
        out.extend_from_slice(&json);
        let mut enc = GzEncoder::new(out, Compression::new(6));
        enc.write_all(&self.crop.classes).expect("in-memory write");
        enc.finish().expect("in-memory write")
    }

    /// Parses and verifies a blob: the recomputed hash must equal the stored one.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let bad = |reason: String| ModelError::Blob { reason };
        if bytes.len() < 16 || &bytes[..8] != BLOB_MAGIC {
            return Err(bad("not a dexopt anatomy (bad magic)".into()));
        }
        // (Checked: the length is read from the file, and `16 + len` must not wrap.)
        let meta_end = usize::try_from(u64::from_le_bytes(bytes[8..16].try_into().unwrap()))
            .ok()
            .and_then(|len| len.checked_add(16))
            .filter(|&end| end <= bytes.len())
            .ok_or_else(|| bad("truncated metadata".into()))?;
        let meta: BlobMeta = serde_json::from_slice(&bytes[16..meta_end])
            .map_err(|e| bad(format!("bad metadata: {e}")))?;
        if meta.format != 1 {
            return Err(bad(format!("unsupported format version {}", meta.format)));
        }
        let source = Grid {
            dims: meta.source_dims,
            spacing: meta.spacing,
            affine: affine_from_rows(&meta.source_affine),
        };
        source.validate().map_err(bad)?;
        let mut crop_affine = source.affine;
        let o = meta.crop_offset;
        let shift = source.to_world([o[0] as f64, o[1] as f64, o[2] as f64]);
        for r in 0..3 {
            crop_affine[(r, 3)] = shift[r];
        }
        let crop_grid = Grid {
            dims: meta.crop_dims,
            spacing: meta.spacing,
            affine: crop_affine,
        };
        crop_grid.validate().map_err(bad)?;
        for a in 0..3 {
            if o[a]
                .checked_add(meta.crop_dims[a])
                .is_none_or(|end| end > meta.source_dims[a])
            {
                return Err(bad("crop lies outside the source volume".into()));
            }
        }
        // Inflated only up to one byte past the crop's voxel count: a small blob cannot
        // expand into gigabytes before the length test (and a blob of the right length is
        // read to its end, where gzip's checksum is verified).
        let mut classes = Vec::new();
        GzDecoder::new(&bytes[meta_end..])
            .take(crop_grid.len() as u64 + 1)
            .read_to_end(&mut classes)
            .map_err(|e| bad(format!("corrupt voxel data: {e}")))?;
        if classes.len() != crop_grid.len() || classes.iter().any(|&c| c > 2) {
            return Err(bad("voxel data does not match the crop dimensions".into()));
        }
        let a = Anatomy {
            name: meta.name,
            source,
            crop_offset: meta.crop_offset,
            crop: ClassVolume {
                grid: crop_grid,
                classes,
            },
            goals: meta.goals,
            entry: meta.entry,
            scope: meta.scope,
            scope_auto: meta.scope_auto,
            centerline: meta.centerline,
            polyp_voxels: meta.polyp_voxels,
            target_voxels: meta.target_voxels,
            settings: meta.settings,
            hash: meta.hash,
        };
        if a.goals.is_empty() || a.goals.len() > crate::coverage::MAX_GOALS {
            return Err(bad(format!(
                "{} goal voxels (1 to {} are possible)",
                a.goals.len(),
                crate::coverage::MAX_GOALS
            )));
        }
        let h = a.compute_hash();
        if h != a.hash {
            return Err(bad(format!(
                "content hash mismatch: stored {}, computed {h}",
                a.hash
            )));
        }
        for g in &a.goals {
            let local = a.to_crop(*g);
            if local.is_none() {
                return Err(bad(format!("goal voxel {g:?} lies outside the crop")));
            }
        }
        // The hash proves integrity, not meaning (anyone can recompute it), so what
        // preprocessing guarantees is checked too: a repeated goal would be counted but never
        // found (coverage capped below 1), and the scope frame is inverted by transposing.
        let linear = |g: &[u32; 3]| a.source.index(g[0] as usize, g[1] as usize, g[2] as usize);
        if let Some(w) = a.goals.windows(2).find(|w| linear(&w[0]) >= linear(&w[1])) {
            return Err(bad(format!(
                "goal voxels are not in ascending order without repeats ({:?} before {:?})",
                w[0], w[1]
            )));
        }
        if !scope::is_rotation(&a.scope.rotation) || a.scope.position.iter().any(|x| !x.is_finite())
        {
            return Err(bad(
                "the scope pose is not a rotation and a finite position".into(),
            ));
        }
        Ok(a)
    }

    /// Crop-local index of a source voxel, if inside the crop.
    pub fn to_crop(&self, v: [u32; 3]) -> Option<usize> {
        let o = self.crop_offset;
        self.crop.grid.checked_index([
            i64::from(v[0]) - o[0] as i64,
            i64::from(v[1]) - o[1] as i64,
            i64::from(v[2]) - o[2] as i64,
        ])
    }

    /// The summary `dexopt anatomy info` prints.
    pub fn info(&self) -> AnatomyInfo {
        let polyp_distance = {
            let p = self.scope.position;
            self.centerline
                .last()
                .map(|c| {
                    ((c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2) + (c[2] - p[2]).powi(2)).sqrt()
                })
                .unwrap_or(0.0)
        };
        AnatomyInfo {
            name: self.name.clone(),
            hash: self.hash.clone(),
            goal_voxels: self.goals.len(),
            polyp_voxels: self.polyp_voxels,
            target_voxels: self.target_voxels,
            dims: self.source.dims,
            spacing: self.source.spacing,
            affine: affine_rows(&self.source.affine),
            entry_voxel: self.entry,
            crop: CropInfo {
                offset: self.crop_offset,
                dims: self.crop.grid.dims,
            },
            scope: ScopeInfo {
                position: self.scope.position,
                direction: self.scope.direction(),
                rotation: self.scope.rotation,
                automatic: self.scope_auto,
            },
            centerline_points: self.centerline.len(),
            scope_to_centerline_end_mm: polyp_distance,
            blob_bytes: self.to_bytes().len(),
            preprocess: self.settings,
        }
    }

    /// Writes the blob to a file.
    pub fn save(&self, path: &Path) -> Result<()> {
        std::fs::write(path, self.to_bytes()).map_err(|e| ModelError::Write {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
    }
}

/// `dexopt anatomy info --json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct AnatomyInfo {
    pub name: String,
    pub hash: String,
    pub goal_voxels: usize,
    pub polyp_voxels: usize,
    pub target_voxels: usize,
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    /// Voxel index to world (mm), row-major.
    pub affine: [[f64; 4]; 4],
    pub entry_voxel: [i64; 3],
    pub crop: CropInfo,
    pub scope: ScopeInfo,
    pub centerline_points: usize,
    pub scope_to_centerline_end_mm: f64,
    pub blob_bytes: usize,
    /// How it was preprocessed: which robots it admits (`PreprocessSettings::admits`).
    #[serde(default)]
    pub preprocess: PreprocessSettings,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CropInfo {
    pub offset: [usize; 3],
    pub dims: [usize; 3],
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ScopeInfo {
    pub position: [f64; 3],
    pub direction: [f64; 3],
    /// Row-major; columns are the scope x, y, z axes in world.
    pub rotation: [[f64; 3]; 3],
    pub automatic: bool,
}

/// Loads an anatomy by name: `synthetic-N`, a manifest path (`.toml`), or a blob (`.dxa`).
pub fn load(name: &str) -> Result<Anatomy> {
    if let Some(n) = synthetic::parse_name(name) {
        return synthetic::build(n);
    }
    let path = Path::new(name);
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext {
        "toml" => manifest::load(path),
        "dxa" => {
            let bytes = std::fs::read(path).map_err(|e| ModelError::io(path, e))?;
            Anatomy::from_bytes(&bytes)
        }
        _ => Err(ModelError::UnknownAnatomy {
            name: name.to_string(),
        }),
    }
}
