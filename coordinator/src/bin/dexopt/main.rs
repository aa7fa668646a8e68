//! `dexopt`: the one user-facing binary. Parses the command line, sets up logging, and calls
//! the library crates; every error ends the process with a one-line message and status 2.

mod anatomy_cmd;
mod bench_cmd;
mod evaluate_cmd;
mod fk_cmd;
mod optimize_cmd;
mod report_cmd;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "dexopt",
    version,
    about = "Anatomy-aware dexterity-driven design optimisation of surgical continuum robots"
)]
struct Cli {
    /// Log filter (also RUST_LOG), e.g. `info` or `dexopt=debug`.
    #[arg(long, global = true, default_value = "warn")]
    log: String,
    /// Log as JSON lines.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Forward kinematics of one arm: prints {"tip":[x,y,z],"tangent":[x,y,z]} (scope frame).
    Fk(fk_cmd::FkArgs),
    /// Score one design on one anatomy (both arms).
    Evaluate(evaluate_cmd::EvaluateArgs),
    /// Run (or resume) a design optimisation with coordinator and workers in this process.
    Optimize(optimize_cmd::OptimizeArgs),
    /// Serve a run to remote workers over gRPC.
    Coordinator(optimize_cmd::CoordinatorArgs),
    /// Evaluate jobs for a coordinator.
    Worker(optimize_cmd::WorkerArgs),
    /// Health check for containers: a coordinator's gRPC health, or a worker's liveness file.
    Health(optimize_cmd::HealthArgs),
    /// Inspect stored runs.
    #[command(subcommand)]
    Runs(optimize_cmd::RunsCmd),
    /// Plots (SVG) and CSV tables of an evaluation or of a stored run.
    #[command(subcommand)]
    Report(report_cmd::ReportCmd),
    /// Anatomies: info, generate, render, list.
    #[command(subcommand)]
    Anatomy(anatomy_cmd::AnatomyCmd),
    /// Benchmarks that print tables.
    #[command(subcommand)]
    Bench(bench_cmd::BenchCmd),
}

fn init_tracing(filter: &str, json: bool) {
    use tracing_subscriber::EnvFilter;
    let env = std::env::var("RUST_LOG").unwrap_or_else(|_| filter.to_string());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(EnvFilter::new(env))
        .with_writer(std::io::stderr);
    if json {
        builder.json().init();
    } else {
        builder.init();
    }
}

/// Every option that takes a value accepts a negative number, so that `--budget -5` is
/// refused by the option's own check with its reason rather than read as an unknown flag;
/// boolean flags set from the environment accept `1`/`0`, `yes`/`no`, `on`/`off` besides
/// `true`/`false`.
fn relax(cmd: clap::Command) -> clap::Command {
    use clap::ArgAction;
    use clap::builder::BoolishValueParser;
    cmd.mut_args(|a| {
        if a.get_action().takes_values() {
            a.allow_negative_numbers(true)
        } else if matches!(a.get_action(), ArgAction::SetTrue) && a.get_env().is_some() {
            a.value_parser(BoolishValueParser::new())
        } else {
            a
        }
    })
    .mut_subcommands(relax)
}

/// Parses the command line; usage errors become one line on stderr and status 2.
fn parse() -> Cli {
    use clap::error::ErrorKind;
    use clap::{CommandFactory, FromArgMatches};
    let parsed = relax(Cli::command())
        .try_get_matches()
        .and_then(|m| Cli::from_arg_matches(&m));
    match parsed {
        Ok(cli) => cli,
        Err(e) => {
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            ) {
                e.exit();
            }
            let text = e.to_string();
            let msg: Vec<&str> = text
                .lines()
                .take_while(|l| !l.trim().is_empty())
                .map(str::trim)
                .collect();
            eprintln!("{} (see --help)", msg.join(" "));
            std::process::exit(2);
        }
    }
}

fn main() {
    let cli = parse();
    init_tracing(&cli.log, cli.log_json);
    let result = match cli.command {
        Command::Fk(a) => fk_cmd::run(a),
        Command::Evaluate(a) => evaluate_cmd::run(a),
        Command::Optimize(a) => optimize_cmd::run_optimize(a),
        Command::Coordinator(a) => optimize_cmd::run_coordinator(a),
        Command::Worker(a) => optimize_cmd::run_worker_cmd(a),
        Command::Runs(c) => optimize_cmd::run_runs(c),
        Command::Report(c) => report_cmd::run(c),
        Command::Health(a) => optimize_cmd::run_health(a),
        Command::Anatomy(a) => anatomy_cmd::run(a),
        Command::Bench(b) => bench_cmd::run(b),
    };
    if let Err(e) = result {
        let msg = format!("{e:#}").replace('\n', " ");
        eprintln!("error: {msg}");
        std::process::exit(2);
    }
}
