//! `dexopt bench ...`.

use anyhow::Result;
use clap::Subcommand;

#[derive(Subcommand)]
pub enum BenchCmd {
    /// Coordinator throughput: jobs per second through gRPC and the database with trivial
    /// evaluations.
    Coordinator {
        /// Concurrent fake workers.
        #[arg(long, default_value_t = 100)]
        workers: usize,
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Database (default: a fresh SQLite file in the temp directory).
        #[arg(long)]
        db: Option<String>,
    },
    /// The evaluator: throughput and scaling, score versus budget for the three strategies,
    /// the step-size and walk-length sweep, batch versus sequential, the edge resolution;
    /// tables and CSV files.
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
        /// Only the throughput and scaling table (section A), e.g. on a new machine.
        #[arg(long)]
        throughput_only: bool,
        /// Budget per arm of the throughput runs (section A; default 100000, 20000 with
        /// `--quick`): the target is stated for budgets up to 1e5.
        #[arg(long, value_parser = clap::value_parser!(u64).range(1..=100_000_000))]
        throughput_budget: Option<u64>,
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
            throughput_only,
            throughput_budget,
        } => {
            let mut cfg = if quick {
                dexopt_worker::bench::EvaluateBench::quick(out)
            } else {
                dexopt_worker::bench::EvaluateBench::full(out)
            };
            if let Some(m) = max_budget {
                cfg.max_budget = m;
            }
            cfg.throughput_only = throughput_only;
            if let Some(b) = throughput_budget {
                cfg.throughput_budget = b;
            }
            dexopt_worker::bench::evaluate_table(&cfg, &mut std::io::stdout())?
        }
        BenchCmd::Coordinator {
            workers,
            seconds,
            db,
        } => {
            let db = db.unwrap_or_else(|| {
                std::env::temp_dir()
                    .join(format!("dexopt-bench-{}.db", std::process::id()))
                    .display()
                    .to_string()
            });
            let cfg = dexopt_coordinator::bench::CoordinatorBench {
                db: db.clone(),
                workers,
                seconds,
            };
            let rt = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()?;
            let r = rt.block_on(dexopt_coordinator::bench::run(&cfg))?;
            println!("database         {db}");
            println!("fake workers     {}", r.workers);
            println!(
                "results          {} in {:.1} s: {:.0} jobs/s",
                r.results,
                r.seconds,
                r.results as f64 / r.seconds
            );
            println!(
                "stored           {} evaluations, {} iterations decided",
                r.stored, r.iterations
            );
            println!(
                "a 100-worker cluster whose jobs take 10 s asks for 10 jobs/s: headroom {:.0}x",
                r.results as f64 / r.seconds / 10.0
            );
        }
        BenchCmd::Model { samples } => {
            dexopt_worker::bench::model_table(samples, &mut std::io::stdout())?
        }
    }
    Ok(())
}
