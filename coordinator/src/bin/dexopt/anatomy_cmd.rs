//! `dexopt anatomy ...`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Subcommand;
use dexopt_common::anatomy::{self, render, synthetic};

#[derive(Subcommand)]
pub enum AnatomyCmd {
    /// Summary of an anatomy (synthetic-N, a manifest .toml, or a preprocessed .dxa).
    Info {
        name: String,
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Write a synthetic anatomy's label map (.nii.gz, .nii or .nrrd) and a manifest beside it.
    Generate {
        name: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Render projections of an anatomy to a PNG.
    Render {
        name: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the preprocessed anatomy (the form workers receive) to a .dxa file.
    Export {
        name: String,
        #[arg(long)]
        out: PathBuf,
    },
    /// List the built-in synthetic anatomies.
    List,
}

pub fn run(cmd: AnatomyCmd) -> Result<()> {
    match cmd {
        AnatomyCmd::Info { name, json } => {
            let a = anatomy::load(&name)?;
            let info = a.info();
            if json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                println!("anatomy        {}", info.name);
                println!("hash           {}", info.hash);
                println!(
                    "volume         {:?} voxels, spacing {:?} mm",
                    info.dims, info.spacing
                );
                println!(
                    "crop           offset {:?}, dims {:?} ({} bytes shipped)",
                    info.crop.offset, info.crop.dims, info.blob_bytes
                );
                println!(
                    "goal voxels    {} (polyp {}, target surface {})",
                    info.goal_voxels, info.polyp_voxels, info.target_voxels
                );
                let s = &info.scope;
                println!(
                    "scope          position [{:.2}, {:.2}, {:.2}] direction [{:.4}, {:.4}, {:.4}] ({})",
                    s.position[0],
                    s.position[1],
                    s.position[2],
                    s.direction[0],
                    s.direction[1],
                    s.direction[2],
                    if s.automatic {
                        "automatic"
                    } else {
                        "from manifest"
                    }
                );
                println!("centerline     {} points", info.centerline_points);
                println!(
                    "robots         reaching up to {} mm from the scope, tubes up to {} mm in \
                     radius (the preprocessing's reach and crop margin; see --robot)",
                    info.preprocess.reach, info.preprocess.crop_margin
                );
            }
        }
        AnatomyCmd::Generate { name, out } => {
            let n = synthetic::parse_name(&name).with_context(|| {
                format!("'{name}' is not a synthetic anatomy (expected synthetic-N)")
            })?;
            let manifest = synthetic::export(n, &out)?;
            println!("wrote {} and {}", out.display(), manifest.display());
        }
        AnatomyCmd::Render { name, out } => {
            let a = anatomy::load(&name)?;
            render::render_png(&a, &out)?;
            println!("wrote {}", out.display());
        }
        AnatomyCmd::Export { name, out } => {
            let a = anatomy::load(&name)?;
            a.save(&out)?;
            println!("wrote {} ({})", out.display(), a.hash);
        }
        AnatomyCmd::List => {
            for n in 0..5 {
                let p = synthetic::SyntheticParams::for_index(n);
                println!(
                    "synthetic-{n}  lumen radius {:.0} mm, folds {:.1} mm every {:.0} mm, {:?} polyp radius {:.0} mm",
                    p.radius, p.fold_depth, p.fold_period, p.polyp_kind, p.polyp_radius
                );
            }
            println!("synthetic-N (N >= 5): random parameters from seed N");
        }
    }
    Ok(())
}
