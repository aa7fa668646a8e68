//! The anatomy manifest (TOML): a label file, its label values, the entry voxel and an
//! optional scope pose.
//!
//! ```toml
//! name = "patient-07"              # optional; defaults to the file stem
//! label_file = "patient-07.nii.gz" # .nii, .nii.gz, .nrrd or .nhdr; relative to this file
//! obstacle_labels = [1]            # or: free_labels = [0]  (exactly one of the two)
//! polyp_label = 2
//! entry_voxel = [80, 75, 2]        # index (i, j, k) of a lumen voxel at the rectum end
//!
//! [scope]                          # optional: overrides the automatic pose
//! position = [12.0, -40.5, 88.0]   # world mm
//! direction = [0.0, 0.3, 1.0]      # scope axis, world
//! x_axis = [1.0, 0.0, 0.0]         # optional roll
//!
//! [preprocess]                     # optional: PreprocessSettings
//! resection_margin = 5.0
//! ```

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{
    Anatomy, LabelRule, LabelSpec, PreprocessSettings, ScopeOverride, classify, preprocess,
};
use crate::error::{ModelError, Result};
use crate::volume::LabelVolume;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    pub label_file: PathBuf,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub free_labels: Option<Vec<i64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obstacle_labels: Option<Vec<i64>>,
    pub polyp_label: i64,
    pub entry_voxel: [i64; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scope: Option<ScopeOverride>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub preprocess: Option<PreprocessSettings>,
}

impl Manifest {
    pub fn label_spec(&self, path: &Path) -> Result<LabelSpec> {
        let rule = match (&self.free_labels, &self.obstacle_labels) {
            (Some(f), None) => LabelRule::Free(f.clone()),
            (None, Some(o)) => LabelRule::Obstacle(o.clone()),
            _ => {
                return Err(ModelError::Manifest {
                    path: path.to_path_buf(),
                    reason: "give exactly one of free_labels and obstacle_labels".into(),
                });
            }
        };
        Ok(LabelSpec {
            rule,
            polyp: self.polyp_label,
        })
    }

    pub fn parse(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        let m: Self = toml::from_str(&text).map_err(|e| ModelError::Manifest {
            path: path.to_path_buf(),
            reason: e
                .to_string()
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" "),
        })?;
        if let Some(p) = &m.preprocess {
            p.validate().map_err(|reason| ModelError::Manifest {
                path: path.to_path_buf(),
                reason: format!("[preprocess] {reason}"),
            })?;
        }
        Ok(m)
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let text = toml::to_string_pretty(self).map_err(|e| ModelError::Write {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        std::fs::write(path, text).map_err(|e| ModelError::Write {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })
    }
}

/// Reads a label map by extension.
pub fn read_label_file(path: &Path) -> Result<LabelVolume> {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
    if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        crate::nifti::read(path)
    } else if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
        crate::nrrd::read(path)
    } else {
        Err(ModelError::Unsupported {
            format: "label map",
            path: path.to_path_buf(),
            reason: "expected .nii, .nii.gz, .nrrd or .nhdr".into(),
        })
    }
}

/// Loads and preprocesses the anatomy a manifest describes.
pub fn load(path: &Path) -> Result<Anatomy> {
    let m = Manifest::parse(path)?;
    let spec = m.label_spec(path)?;
    let label_path = path.parent().unwrap_or(Path::new(".")).join(&m.label_file);
    // The labels (8 bytes a voxel) go before preprocessing allocates its own fields.
    let classes = {
        let vol = read_label_file(&label_path)?;
        classify(&vol, &spec, m.entry_voxel)?
    };
    let name = m.name.clone().unwrap_or_else(|| {
        path.file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("anatomy")
            .to_string()
    });
    preprocess(
        &name,
        &classes,
        m.entry_voxel,
        m.scope,
        &m.preprocess.unwrap_or_default(),
    )
}
