//! `dexopt evaluate`: score one design on one anatomy.

use std::io::Write;
use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use dexopt_common::anatomy;
use dexopt_common::environment::Environment;
use dexopt_common::robot::{Design, RobotModel};
use dexopt_worker::span::Span;
use dexopt_worker::{
    EvalOptions, EvalRequest, Objective, PlannerSettings, Strategy, evaluate, thread_pool,
};

#[derive(Args, Clone)]
pub struct PlannerArgs {
    /// combined | random-only | jacobian-only
    #[arg(long, env = "DEXOPT_STRATEGY", default_value = "combined")]
    pub strategy: Strategy,
    /// Samples per batch once the roadmap holds 8,192 nodes, in proportion to the roadmap
    /// before (part of the evaluation's identity; no score depends on it, only the work and
    /// how many threads a batch keeps busy).
    #[arg(long, env = "DEXOPT_BATCH_SIZE")]
    pub batch_size: Option<u32>,
    /// Steps per goal-directed walk.
    #[arg(long, env = "DEXOPT_WALK_LENGTH")]
    pub walk_length: Option<u32>,
    /// Damped-least-squares step size.
    #[arg(long, env = "DEXOPT_ALPHA_IK")]
    pub alpha_ik: Option<f64>,
    /// Self-motion step size.
    #[arg(long, env = "DEXOPT_ALPHA_NULL")]
    pub alpha_null: Option<f64>,
    /// Largest arm-point motion (mm) between two checked configurations of an edge (default
    /// 1; coarser is faster and less strict, see `dexopt bench evaluate`, section E).
    #[arg(long, env = "DEXOPT_EDGE_RESOLUTION")]
    pub edge_resolution: Option<f64>,
    /// Query neighbours for every new node, walk steps joined to the start component included.
    #[arg(long, env = "DEXOPT_CONNECT_LINKED_WALKS")]
    pub connect_linked_walks: bool,
    /// The paper's Algorithm 1 exactly (batch 1, walk 1, alpha 0.01); other flags override it.
    #[arg(long, env = "DEXOPT_PAPER")]
    pub paper: bool,
}

impl PlannerArgs {
    pub fn settings(&self) -> PlannerSettings {
        let mut s = if self.paper {
            PlannerSettings::paper()
        } else {
            PlannerSettings::default()
        };
        s.strategy = self.strategy;
        if let Some(v) = self.batch_size {
            s.batch_size = v;
        }
        if let Some(v) = self.walk_length {
            s.walk_length = v;
        }
        if let Some(v) = self.alpha_ik {
            s.alpha_ik = v;
        }
        if let Some(v) = self.alpha_null {
            s.alpha_null = v;
        }
        if let Some(v) = self.edge_resolution {
            s.edge_resolution = v;
        }
        s.connect_linked_walks |= self.connect_linked_walks;
        s
    }
}

#[derive(Args)]
pub struct EvaluateArgs {
    /// Design D1,D2,D3 in mm, each in [0, 50].
    #[arg(long, allow_hyphen_values = true)]
    design: String,
    /// synthetic-N, a manifest (.toml) or a preprocessed anatomy (.dxa).
    #[arg(long)]
    anatomy: String,
    /// Node budget per arm (every collision-checked configuration counts).
    #[arg(long)]
    budget: u64,
    #[command(flatten)]
    planner: PlannerArgs,
    /// rvdsa | voxel
    #[arg(long, default_value = "rvdsa")]
    objective: Objective,
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Robot file (TOML, see `dexopt optimize --help`); default: the SPEC's robot.
    #[arg(long)]
    robot: Option<PathBuf>,
    /// Worker threads (default: all cores). Never changes the scores.
    #[arg(long)]
    threads: Option<usize>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Write one JSON line per reached (goal voxel, triangle) cell with a configuration that
    /// reaches it.
    #[arg(long)]
    witnesses: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Measure the evaluation's work and critical path on one thread (the default thread
    /// count then) and print how far it would scale: bounds on its parallel efficiency at
    /// 2, 8, 16, 32 and 128 threads, for sizing `dexopt worker --jobs` (docs/DEPLOY.md,
    /// "Sizing"). Run it on an otherwise idle machine: load lengthens the longest tasks more
    /// than the work. With `--json`, each arm's `timings.span` holds `work_s`, `span_s`,
    /// `serial_s`, `regions` and `batches`. Never changes the scores.
    #[arg(long)]
    span: bool,
}

pub fn run(a: EvaluateArgs) -> Result<()> {
    let design = Design::parse(&a.design)?;
    let threads = match a.threads {
        Some(t) if a.span && t != 1 => anyhow::bail!(
            "--span measures on one thread (its task times must be their own): drop --threads or pass --threads 1"
        ),
        Some(t) => t,
        None if a.span => 1,
        None => std::thread::available_parallelism().map_or(1, |n| n.get()),
    };
    let pool = thread_pool(threads)?;
    let req = EvalRequest {
        design,
        budget: a.budget,
        seed: a.seed,
        planner: a.planner.settings(),
        objective: a.objective,
    };
    req.validate()?;
    let robot = RobotModel::load_or_spec(a.robot.as_deref())?;
    // Opened first, so that an unwritable path fails before the evaluation, not after it.
    let witness_file = a
        .witnesses
        .as_ref()
        .map(|path| {
            std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))
        })
        .transpose()?;
    // On the evaluation's pool too, so that `--threads` also bounds the preprocessing.
    let anat = pool.install(|| anatomy::load(&a.anatomy))?;
    let env = pool.install(|| Environment::new(&anat));
    let bar = (!a.quiet && a.budget >= 20_000).then(|| {
        let b = indicatif::ProgressBar::new(2 * a.budget);
        b.set_style(
            indicatif::ProgressStyle::with_template(
                "{spinner} {bar:40} {pos}/{len} nodes  {per_sec}  eta {eta}",
            )
            .expect("valid template"),
        );
        b
    });
    let progress = |done: u64, _total: u64| {
        if let Some(b) = &bar {
            b.set_position(done);
        }
    };
    let opts = EvalOptions {
        checkpoints: Vec::new(),
        witnesses: a.witnesses.is_some(),
        cancel: None,
        measure_span: a.span,
    };
    let ev = evaluate(&env, &robot, &req, &opts, &pool, Some(&progress))?;
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    if let Some(f) = witness_file {
        let mut w = std::io::BufWriter::new(f);
        for arm in &ev.arms {
            for wit in &arm.witnesses {
                serde_json::to_writer(&mut w, wit)?;
                w.write_all(b"\n")?;
            }
        }
        w.flush()?;
    }
    if a.json {
        println!("{}", serde_json::to_string(&ev)?);
        return Ok(());
    }
    println!(
        "design ({}, {}, {}) on {} [{}], budget {} per arm, strategy {}, seed {}",
        ev.design[0],
        ev.design[1],
        ev.design[2],
        ev.anatomy,
        &ev.anatomy_hash[..12],
        ev.budget,
        ev.strategy,
        ev.seed
    );
    println!(
        "{:<6} {:>9} {:>9} {:>8} {:>8} {:>9} {:>9} {:>9} {:>10} {:>8}",
        "arm",
        "RVDSA sr",
        "area sr",
        "cone deg",
        "vox cov",
        "cells",
        "roadmap",
        "in start",
        "components",
        "edges"
    );
    for r in &ev.arms {
        println!(
            "{:<6} {:>9.4} {:>9.4} {:>8.2} {:>8.3} {:>9} {:>9} {:>9} {:>10} {:>8}{}",
            r.arm.as_str(),
            r.rvdsa_sr,
            r.rvdsa_area_sr,
            r.cone_angle_deg,
            r.voxel_coverage,
            r.reached_cells,
            r.roadmap_nodes,
            r.start_component_nodes,
            r.components,
            r.edges_checked,
            if r.start_collides {
                "  (start configuration collides)"
            } else {
                ""
            }
        );
    }
    println!(
        "mean   {:>9.4} {:>9.4} {:>8.2} {:>8.3}",
        ev.rvdsa_sr, ev.rvdsa_area_sr, ev.cone_angle_deg, ev.voxel_coverage
    );
    let t = |f: fn(&dexopt_worker::result::PhaseTimes) -> f64| {
        ev.arms.iter().map(|a| f(&a.timings)).sum::<f64>()
    };
    let nodes: u64 = ev.arms.iter().map(|a| a.nodes_evaluated).sum();
    println!(
        "time {:.2} s on {threads} threads ({:.0} nodes/s; both arms at once); per-arm phase times, summed over arms: sampling {:.2} s, collision {:.2} s, neighbours {:.2} s, edges {:.2} s, bookkeeping {:.2} s",
        ev.elapsed_s,
        nodes as f64 / ev.elapsed_s.max(1e-9),
        t(|p| p.sampling_s),
        t(|p| p.collision_s),
        t(|p| p.neighbours_s),
        t(|p| p.edges_s),
        t(|p| p.bookkeeping_s),
    );
    if a.span {
        let span = ev
            .arms
            .iter()
            .map(|r| r.timings.span)
            .fold(Span::default(), Span::beside);
        let bounds: Vec<String> = dexopt_worker::span::PROJECTED_THREADS
            .iter()
            .map(|&p| {
                let (lo, hi) = span.efficiency(p);
                format!("{p} threads {:.0}-{:.0}%", 100.0 * lo, 100.0 * hi)
            })
            .collect();
        println!(
            "work {:.3} s, critical path {:.3} s (serial {:.3} s), W/S {:.1}, {} batches; one job's parallel efficiency (Brent's bound): {}",
            span.work_s,
            span.span_s,
            span.serial_s,
            span.parallelism(),
            span.batches,
            bounds.join(", ")
        );
    }
    Ok(())
}
