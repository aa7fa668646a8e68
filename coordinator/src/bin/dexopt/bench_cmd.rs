//! `dexopt bench ...`.

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCmd {
    /// The evaluator: throughput and scaling, score versus budget for the three strategies,
    /// the step-size and walk-length sweep, batch versus sequential; tables and CSV files.
    Evaluate {
        /// Small budgets (about two minutes on two cores).
        #[arg(long)]
        quick: bool,
        /// Directory for the CSV files.
        #[arg(long, default_value = "bench-out")]
        out: std::path::PathBuf,
        /// Largest budget of the score-versus-budget runs.
        #[arg(long)]
        max_budget: Option<u64>,
    },
    /// Forward kinematics, centerline sampling and collision checks, ns per call.
    Model {
        /// Random configurations per measurement.
        #[arg(long, default_value_t = 200_000)]
        samples: usize,
    },
}

pub fn run(cmd: BenchCmd) -> Result<()> {
    match cmd {
        BenchCmd::Evaluate {
            quick,
            out,
            max_budget,
        } => {
            let mut cfg = if quick {
                dexopt_worker::bench::EvaluateBench::quick(out)
            } else {
                dexopt_worker::bench::EvaluateBench::full(out)
            };
            if let Some(m) = max_budget {
                cfg.max_budget = m;
            }
            dexopt_worker::bench::evaluate_table(&cfg, &mut std::io::stdout())?
        }
        BenchCmd::Model { samples } => {
            dexopt_worker::bench::model_table(samples, &mut std::io::stdout())?
        }
    }
    Ok(())
}
