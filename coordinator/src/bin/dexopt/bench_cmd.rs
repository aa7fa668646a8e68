//! `dexopt bench ...`.

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Forward kinematics, centerline sampling and collision checks, ns per call.
    Model {
        /// Random configurations per measurement.
        #[arg(long, default_value_t = 200_000)]
        samples: usize,
    },
}

pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Model { samples } => {
            dexopt_worker::bench::model_table(samples, &mut std::io::stdout())?
        }
    }
    Ok(())
}
