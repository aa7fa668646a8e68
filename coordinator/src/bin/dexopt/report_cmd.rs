//! `dexopt report`: writes the plots and tables of `dexopt_coordinator::report` to a folder.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Subcommand;
use dexopt_coordinator::report::{Files, evaluation_report, run_report};
use dexopt_coordinator::storage::AnyStore;
use dexopt_worker::Evaluation;

use crate::optimize_cmd::runtime;

#[derive(Subcommand)]
pub enum ReportCmd {
    /// Convergence curves, per-arm coverage maps and CSV tables of one evaluation (the output
    /// of `dexopt evaluate --json`).
    Evaluation {
        /// The JSON file `dexopt evaluate --json` printed.
        file: PathBuf,
        /// Folder for the SVG and CSV files (created if needed).
        #[arg(long, default_value = "report")]
        out: PathBuf,
    },
    /// The optimiser's trajectory (objective, designs, budget per iteration) of a stored run.
    Run {
        name: String,
        #[arg(long, default_value = "dexopt.db", env = "DEXOPT_DB")]
        db: String,
        #[arg(long, default_value = "report")]
        out: PathBuf,
    },
}

pub fn run(cmd: ReportCmd) -> Result<()> {
    let (files, out) = match cmd {
        ReportCmd::Evaluation { file, out } => {
            let text = std::fs::read_to_string(&file)
                .with_context(|| format!("cannot read {}", file.display()))?;
            let e: Evaluation = serde_json::from_str(&text).with_context(|| {
                format!(
                    "{} is not the output of `dexopt evaluate --json`",
                    file.display()
                )
            })?;
            for a in &e.arms {
                let n = a.triangle_coverage.len();
                anyhow::ensure!(
                    n == dexopt_common::icosphere::TRIANGLES,
                    "{}: the {:?} arm has {n} triangle coverages, not {}",
                    file.display(),
                    a.arm,
                    dexopt_common::icosphere::TRIANGLES
                );
            }
            (evaluation_report(&e), out)
        }
        ReportCmd::Run { name, db, out } => {
            let export = runtime()?.block_on(async {
                let store = AnyStore::connect_existing(&db).await?;
                dexopt_coordinator::export::export(
                    &store,
                    &name,
                    dexopt_coordinator::export::Results::Omit,
                )
                .await
            })?;
            (run_report(&export), out)
        }
    };
    write_all(&files, &out)
}

fn write_all(files: &Files, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    for (name, text) in files {
        let path = out.join(name);
        std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
        println!("{}", path.display());
    }
    Ok(())
}
