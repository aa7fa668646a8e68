//! Benchmark tables (`dexopt bench ...`). Targets live here, never in timed unit tests.

use std::hint::black_box;
use std::io::Write;
use std::time::Instant;

use dexopt_common::anatomy::{self, synthetic};
use dexopt_common::collision::{ClearanceGrid, CollisionRule};
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::rng::Stream;
use dexopt_common::robot::{Arm, Config, Design, RobotModel};

/// Random (design, arm, configuration) triples, one design per 256 configurations.
fn workload(n: usize, seed: u64) -> Vec<(ArmKinematics, Config)> {
    let model = RobotModel::default();
    let mut rng = Stream::new(&[seed]);
    let mut out = Vec::with_capacity(n);
    let mut kin = ArmKinematics::new(&model, Arm::Left, Design::new([30.0; 3]).unwrap());
    for i in 0..n {
        if i % 256 == 0 {
            let d = Design::new([
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
                rng.range(0.0, 50.0),
            ])
            .unwrap();
            let arm = if (i / 256) % 2 == 0 {
                Arm::Left
            } else {
                Arm::Right
            };
            kin = ArmKinematics::new(&model, arm, d);
        }
        out.push((kin, kin.limits.sample(&mut rng)));
    }
    out
}

/// A batch with 16 samples per thread at 128 threads, compared with the sequential planner in
/// section D alongside the default (section A2 shows that one job still cannot use 128
/// threads: its critical path was about 1/35-1/40 of its work at this batch size, measured
/// with full batches before the schedule of `planner::batch_len`).
const MANY_CORE_BATCH: u32 = 2048;

fn ns_per(start: Instant, n: usize) -> f64 {
    start.elapsed().as_secs_f64() * 1e9 / n as f64
}

/// The machine a table was measured on: throughput figures from different CPUs differ by
/// up to 2x for the same binary (docs/bench-evaluate.txt), so every table names its CPU.
pub fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| cpu_description(&s))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string());
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!(
        "machine: {cpu}, {cpus} logical CPUs available; binary built for {}",
        build_level()
    )
}

/// The first CPU's model name from `/proc/cpuinfo` text, with its family, model and stepping
/// where given: virtual machines often show a bare "AMD EPYC", and the family tells a Zen 5
/// (26) from a Zen 3 (25), whose speeds differ by more than 1.5x (docs/MODEL.md, "Session 33").
fn cpu_description(cpuinfo: &str) -> Option<String> {
    let first = cpuinfo.split("\n\n").next()?;
    let field = |name: &str| {
        first.lines().find_map(|l| {
            let (k, v) = l.split_once(':')?;
            (k.trim() == name).then(|| v.trim().to_string())
        })
    };
    let name = field("model name")?;
    let ids: Vec<String> = [
        ("family", "cpu family"),
        ("model", "model"),
        ("stepping", "stepping"),
    ]
    .iter()
    .filter_map(|(label, key)| field(key).map(|v| format!("{label} {v}")))
    .collect();
    Some(if ids.is_empty() {
        name
    } else {
        format!("{name} ({})", ids.join(", "))
    })
}

/// The instruction-set level the binary was compiled for (`.cargo/config.toml`, or
/// `RUSTFLAGS`): it moves throughput by a few percent and no score (docs/DEPLOY.md).
fn build_level() -> &'static str {
    if cfg!(not(target_arch = "x86_64")) {
        std::env::consts::ARCH
    } else if cfg!(all(
        target_feature = "avx2",
        target_feature = "fma",
        target_feature = "bmi2"
    )) {
        "x86-64-v3 or above"
    } else if cfg!(all(target_feature = "sse4.2", target_feature = "popcnt")) {
        "x86-64-v2"
    } else {
        "x86-64 (baseline)"
    }
}

/// `dexopt bench model`: ns per call of tip FK, centerline sampling and collision checks.
pub fn model_table(samples: usize, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(out, "{}", machine())?;
    let samples = samples.max(1000);
    let work = workload(samples, 0xbe4c);
    let start = Instant::now();
    for (k, q) in &work {
        black_box(k.shape(black_box(q)).tip);
    }
    let fk = ns_per(start, work.len());
    let start = Instant::now();
    for (k, q) in &work {
        black_box(k.jacobian(black_box(q)));
    }
    let jac = ns_per(start, work.len());
    writeln!(
        out,
        "forward kinematics (tip)      {fk:8.1} ns/call   (target < 100 ns)"
    )?;
    writeln!(out, "analytic Jacobian             {jac:8.1} ns/call")?;
    writeln!(out)?;
    writeln!(
        out,
        "{:<12} {:>10} {:>12} {:>13} {:>13} {:>13} {:>9}",
        "anatomy", "points", "centerline", "collide", "collide", "speedup", "free"
    )?;
    writeln!(
        out,
        "{:<12} {:>10} {:>12} {:>13} {:>13} {:>13} {:>9}",
        "", "per call", "ns/call", "plain ns", "accel ns", "", "fraction"
    )?;
    let rule = CollisionRule::default();
    let mut buf = Vec::with_capacity(1024);
    for n in 0..5 {
        let a = anatomy::load(&synthetic::name(n)).map_err(std::io::Error::other)?;
        let grid = ClearanceGrid::new(&a);
        let shapes: Vec<_> = work.iter().map(|(k, q)| k.shape(q)).collect();
        let start = Instant::now();
        let mut points = 0usize;
        for s in &shapes {
            s.centerline(grid.step, &mut buf);
            points += buf.len();
        }
        let cl = ns_per(start, shapes.len());
        let start = Instant::now();
        let mut free_plain = 0usize;
        for s in &shapes {
            free_plain += usize::from(!grid.collides_plain(black_box(s), &rule));
        }
        let plain = ns_per(start, shapes.len());
        let start = Instant::now();
        let mut free = 0usize;
        for s in &shapes {
            free += usize::from(!grid.collides(black_box(s), &rule));
        }
        let accel = ns_per(start, shapes.len());
        assert_eq!(
            free, free_plain,
            "accelerated and plain collision checks disagree"
        );
        writeln!(
            out,
            "{:<12} {:>10.1} {:>12.1} {:>13.1} {:>13.1} {:>12.1}x {:>9.3}",
            a.name,
            points as f64 / shapes.len() as f64,
            cl,
            plain,
            accel,
            plain / accel,
            free as f64 / shapes.len() as f64
        )?;
    }
    writeln!(
        out,
        "\ncollision check target: < 1000 ns per random configuration (accelerated)"
    )?;
    Ok(())
}

/// Settings of `dexopt bench evaluate`.
#[derive(Clone, Debug)]
pub struct EvaluateBench {
    pub design: Design,
    /// Budget per arm of the throughput runs.
    pub throughput_budget: u64,
    /// Thread counts of the throughput runs.
    pub threads: Vec<usize>,
    /// Each throughput figure is the best of this many runs, the thread counts taking turns
    /// (shared machines are noisy; the fastest run is the one least disturbed).
    pub throughput_repeats: usize,
    /// Largest budget of the score-versus-budget runs (checkpoints at every power of ten).
    pub max_budget: u64,
    /// Budget of the step-size / walk-length sweep.
    pub sweep_budget: u64,
    /// Seeds of the sweep (`seed ..= seed + sweep_seeds - 1`), paired against the defaults.
    pub sweep_seeds: u64,
    /// Budget of the batch-versus-sequential comparison.
    pub batch_budget: u64,
    /// Seeds of the batch-versus-sequential comparison (`seed ..= seed + batch_seeds - 1`).
    pub batch_seeds: u64,
    pub anatomies: Vec<u64>,
    pub seed: u64,
    pub out_dir: std::path::PathBuf,
    /// Random short edges per arm and anatomy that section E checks at each resolution and
    /// against [`AUDIT_RESOLUTION`].
    pub edge_audit: usize,
    /// Run section A (throughput and scaling) only.
    pub throughput_only: bool,
}

impl EvaluateBench {
    pub fn full(out_dir: std::path::PathBuf) -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        let mut threads = vec![1];
        let mut t = 2;
        while t <= cores {
            threads.push(t);
            t *= 2;
        }
        if *threads.last().unwrap() != cores {
            threads.push(cores);
        }
        Self {
            design: Design::new([20.0, 20.0, 30.0]).unwrap(),
            throughput_budget: 100_000,
            threads,
            throughput_repeats: 5,
            max_budget: 1_000_000,
            sweep_budget: 100_000,
            sweep_seeds: 4,
            batch_budget: 100_000,
            batch_seeds: 8,
            anatomies: (0..5).collect(),
            seed: 1,
            edge_audit: 2000,
            out_dir,
            throughput_only: false,
        }
    }

    pub fn quick(out_dir: std::path::PathBuf) -> Self {
        Self {
            throughput_budget: 20_000,
            max_budget: 100_000,
            sweep_budget: 20_000,
            sweep_seeds: 1,
            batch_budget: 30_000,
            batch_seeds: 2,
            edge_audit: 400,
            ..Self::full(out_dir)
        }
    }
}

/// The fine resolution (mm) that section E checks each resolution's verdicts against.
pub const AUDIT_RESOLUTION: f64 = 0.1;

/// Section E's audit of one resolution on one anatomy: `edges` random short edges per arm
/// between collision-free configurations (ends up to 2% or 10% of each joint's range apart,
/// like roadmap neighbours and walk steps), checked at `res` and at [`AUDIT_RESOLUTION`].
/// Returns (accepted at `res`, of those rejected at the fine resolution). The same edges for
/// every `res`: the stream depends on `key` (seed, anatomy number) only.
fn audit_edges(
    env: &dexopt_common::environment::Environment,
    model: &RobotModel,
    design: Design,
    res: f64,
    edges: usize,
    key: [u64; 2],
) -> (u64, u64) {
    use crate::edge::{EdgeChecker, EdgeStats, random_short_edge};
    use dexopt_common::collision::CollisionRule;
    use dexopt_common::rng::Stream;
    let grid = &env.clearance;
    let rule = CollisionRule::default();
    let (mut accepted, mut missed) = (0, 0);
    for (ai, arm) in [Arm::Left, Arm::Right].into_iter().enumerate() {
        let kin = ArmKinematics::new(model, arm, design);
        let (coarse, fine) = (
            EdgeChecker::new(&kin, grid, res),
            EdgeChecker::new(&kin, grid, AUDIT_RESOLUTION),
        );
        let mut rng = Stream::new(&[0xed6e_a0d1, key[0], key[1], ai as u64]);
        let mut stats = EdgeStats::default();
        let mut done = 0;
        // Random configurations are free ~10% of the time; the cap only guards a closed lumen.
        for attempt in 0..edges * 1000 {
            if done == edges {
                break;
            }
            let scale = [0.02, 0.1][attempt % 2];
            let Some((qa, sa, qb, sb)) = random_short_edge(&kin, grid, &rule, &mut rng, scale)
            else {
                continue;
            };
            done += 1;
            if coarse.check(&kin, grid, &rule, &qa, &sa, &qb, &sb, &mut stats) {
                accepted += 1;
                missed += u64::from(!fine.check(&kin, grid, &rule, &qa, &sa, &qb, &sb, &mut stats));
            }
        }
    }
    (accepted, missed)
}

/// Mean and standard error of the relative changes `run / base - 1`, paired by position.
fn paired_change(runs: &[f64], base: &[f64]) -> (f64, f64) {
    let changes: Vec<f64> = runs
        .iter()
        .zip(base)
        .map(|(r, d)| r / d.max(1e-12) - 1.0)
        .collect();
    let n = changes.len() as f64;
    let mean = changes.iter().sum::<f64>() / n;
    let se = if changes.len() > 1 {
        (changes.iter().map(|c| (c - mean) * (c - mean)).sum::<f64>() / (n - 1.0) / n).sqrt()
    } else {
        f64::NAN
    };
    (mean, se)
}

fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// `dexopt bench evaluate`: throughput and scaling, score versus budget for the three
/// strategies, the step-size and walk-length sweep, batch versus sequential, and the edge
/// resolution. Tables go to `out`, CSV files to `cfg.out_dir`.
pub fn evaluate_table(cfg: &EvaluateBench, out: &mut dyn Write) -> std::io::Result<()> {
    use crate::planner::{RunOptions, run_arm};
    use crate::settings::{Objective, PlannerSettings, Strategy};
    use crate::{EvalOptions, EvalRequest, evaluate, thread_pool};
    use dexopt_common::environment::Environment;

    std::fs::create_dir_all(&cfg.out_dir)?;
    let model = RobotModel::default();
    let envs: Vec<Environment> = cfg
        .anatomies
        .iter()
        .map(|&n| {
            anatomy::load(&synthetic::name(n))
                .map(|a| Environment::new(&a))
                .map_err(std::io::Error::other)
        })
        .collect::<std::io::Result<_>>()?;
    let cores = *cfg.threads.iter().max().unwrap_or(&1);
    let big_pool = thread_pool(cores).map_err(std::io::Error::other)?;
    let run = |env: &Environment,
               planner: PlannerSettings,
               budget: u64,
               checkpoints: Vec<u64>,
               pool: &rayon::ThreadPool| {
        let req = EvalRequest {
            design: cfg.design,
            budget,
            seed: cfg.seed,
            planner,
            objective: Objective::Rvdsa,
        };
        let opts = EvalOptions {
            checkpoints,
            witnesses: false,
            cancel: None,
            measure_span: false,
        };
        evaluate(env, &model, &req, &opts, pool, None).map_err(std::io::Error::other)
    };
    let d = cfg.design;
    writeln!(out, "{}", machine())?;
    writeln!(
        out,
        "design ({}, {}, {}), seed {}, synthetic anatomies {:?}\n",
        d.d1, d.d2, d.d3, cfg.seed, cfg.anatomies
    )?;

    // A. Throughput and parallel efficiency: a design evaluation (both arms at once, as every
    // job runs, wall clock) and one arm alone (the planner's own scaling).
    writeln!(
        out,
        "A. throughput: combined strategy, default settings, budget {} per arm, best of {} runs",
        cfg.throughput_budget, cfg.throughput_repeats
    )?;
    write!(out, "{:<12} {:<9}", "anatomy", "run")?;
    for t in &cfg.threads {
        write!(out, " {:>18}", format!("{t} thr nodes/s/thr"))?;
    }
    writeln!(out, " {:>11}", "efficiency")?;
    let mut csv = String::from(
        "anatomy,run,threads,nodes_per_second,nodes_per_second_per_thread,efficiency\n",
    );
    // [run kind][thread count] -> per-anatomy nodes/s/thread.
    let mut rates_all: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); cfg.threads.len()]; 2];
    let kinds = ["design", "left arm"];
    // One timed run: `(nodes evaluated, seconds)`; kind 0 a design evaluation (wall clock),
    // kind 1 the left arm alone.
    let once = |env: &Environment, kind: usize, pool: &rayon::ThreadPool| {
        let settings = PlannerSettings::default();
        if kind == 0 {
            let e = run(env, settings, cfg.throughput_budget, vec![], pool)?;
            let nodes: u64 = e.arms.iter().map(|a| a.nodes_evaluated).sum();
            return Ok::<_, std::io::Error>((nodes, e.elapsed_s));
        }
        let kin = ArmKinematics::new(&model, Arm::Left, cfg.design);
        let opts = RunOptions::new(cfg.throughput_budget, cfg.seed);
        let a = pool.install(|| run_arm(env, &kin, &settings, &opts));
        Ok((a.nodes_evaluated, a.timings.total_s))
    };
    for env in &envs {
        for (kind, label) in kinds.iter().enumerate() {
            write!(out, "{:<12} {:<9}", env.name, label)?;
            let mut base = 0.0;
            let mut last_eff = 0.0;
            let pools: Vec<rayon::ThreadPool> = cfg
                .threads
                .iter()
                .map(|&t| thread_pool(t).map_err(std::io::Error::other))
                .collect::<std::io::Result<_>>()?;
            // Repeats cycle through the thread counts, so that the machine's drift (a shared
            // machine speeds up and slows down over minutes) falls on every count alike.
            let mut best = vec![(0u64, f64::INFINITY); cfg.threads.len()];
            for _ in 0..cfg.throughput_repeats.max(1) {
                for (ti, pool) in pools.iter().enumerate() {
                    let (nodes, secs) = once(env, kind, pool)?;
                    if secs < best[ti].1 {
                        best[ti] = (nodes, secs);
                    }
                }
            }
            for (ti, &t) in cfg.threads.iter().enumerate() {
                let (nodes, secs) = best[ti];
                let rate = nodes as f64 / secs.max(1e-9);
                let per = rate / t as f64;
                if ti == 0 {
                    base = per;
                }
                last_eff = per / base;
                rates_all[kind][ti].push(per);
                write!(out, " {per:>18.0}")?;
                csv += &format!(
                    "{},{label},{t},{rate:.0},{per:.0},{last_eff:.4}\n",
                    env.name
                );
            }
            writeln!(out, " {:>10.1}%", 100.0 * last_eff)?;
        }
    }
    for (kind, label) in kinds.iter().enumerate() {
        let rates = &rates_all[kind];
        write!(out, "{:<12} {:<9}", "mean", label)?;
        for r in rates {
            write!(out, " {:>18.0}", r.iter().sum::<f64>() / r.len() as f64)?;
        }
        let eff = rates.last().unwrap().iter().sum::<f64>() / rates[0].iter().sum::<f64>();
        writeln!(out, " {:>10.1}%", 100.0 * eff)?;
    }
    writeln!(
        out,
        "(target: 200000 nodes/s/thread, 90% at 2 threads; \"design\" runs both arms at once on the pool, wall clock)\n"
    )?;
    std::fs::write(cfg.out_dir.join("throughput.csv"), csv)?;

    // A2. Work and span on one thread: what more threads than this machine has could give.
    let one = thread_pool(1).map_err(std::io::Error::other)?;
    writeln!(
        out,
        "A2. work and span: both arms side by side on one thread, budget {} per arm; projected",
        cfg.throughput_budget
    )?;
    writeln!(
        out,
        "    efficiency on P threads lies in [1/(1 + P S/W), min(1, W/(P S))] (Brent's bound for a"
    )?;
    writeln!(
        out,
        "    greedy scheduler; hand-over between threads at each parallel region not included)"
    )?;
    write!(
        out,
        "{:<12} {:>6} {:>8} {:>8} {:>8} {:>6} {:>9}",
        "anatomy", "batch", "W s", "S s", "serial s", "W/S", "regions/b"
    )?;
    for p in crate::span::PROJECTED_THREADS {
        write!(out, " {:>12}", format!("eff {p} thr"))?;
    }
    writeln!(out)?;
    let mut csv =
        String::from("anatomy,batch_size,work_s,span_s,serial_s,parallelism,regions,batches");
    for p in crate::span::PROJECTED_THREADS {
        csv += &format!(",efficiency_low_{p},efficiency_high_{p}");
    }
    csv += "\n";
    for env in &envs {
        for batch in [PlannerSettings::default().batch_size, MANY_CORE_BATCH] {
            let settings = PlannerSettings {
                batch_size: batch,
                ..PlannerSettings::default()
            };
            let mut span = crate::span::Span::default();
            for arm in [Arm::Left, Arm::Right] {
                let kin = ArmKinematics::new(&model, arm, cfg.design);
                let opts = RunOptions {
                    measure_span: true,
                    ..RunOptions::new(cfg.throughput_budget, cfg.seed)
                };
                let a = one.install(|| run_arm(env, &kin, &settings, &opts));
                span = span.beside(a.timings.span);
            }
            write!(
                out,
                "{:<12} {:>6} {:>8.3} {:>8.3} {:>8.3} {:>6.0} {:>9.1}",
                env.name,
                batch,
                span.work_s,
                span.span_s,
                span.serial_s,
                span.parallelism(),
                span.regions as f64 / span.batches.max(1) as f64
            )?;
            csv += &format!(
                "{},{batch},{:.6},{:.6},{:.6},{:.2},{},{}",
                env.name,
                span.work_s,
                span.span_s,
                span.serial_s,
                span.parallelism(),
                span.regions,
                span.batches
            );
            for p in crate::span::PROJECTED_THREADS {
                let (lo, hi) = span.efficiency(p);
                write!(
                    out,
                    " {:>12}",
                    format!("{:.0}-{:.0}%", 100.0 * lo, 100.0 * hi)
                )?;
                csv += &format!(",{lo:.4},{hi:.4}");
            }
            writeln!(out)?;
            csv += "\n";
        }
    }
    writeln!(
        out,
        "(W: wall time on one thread; S: its serial steps (\"serial\") plus each parallel region's longest\n task; two arms side by side: S and serial of the longer arm)\n"
    )?;
    std::fs::write(cfg.out_dir.join("span.csv"), csv)?;

    if cfg.throughput_only {
        writeln!(out, "CSV files in {}", cfg.out_dir.display())?;
        return Ok(());
    }

    // B. Score versus budget for the three strategies.
    let mut budgets = Vec::new();
    let mut b = 1000u64;
    while b < cfg.max_budget {
        budgets.push(b);
        b *= 10;
    }
    budgets.push(cfg.max_budget);
    writeln!(
        out,
        "B. RVDSA (sr, mean of both arms) versus node budget per arm, {cores} threads"
    )?;
    write!(out, "{:<12} {:<14}", "anatomy", "strategy")?;
    for b in &budgets {
        write!(out, " {:>9}", b)?;
    }
    writeln!(out, " {:>8} {:>9}", "voxels", "MB peak")?;
    // (Scores are the arms' mean; the roadmap column is both arms' nodes together.)
    let mut csv =
        String::from("anatomy,strategy,budget,rvdsa_sr,voxel_coverage,roadmap_nodes_both_arms\n");
    let mut means: Vec<(Strategy, Vec<f64>)> = Vec::new();
    let mut largest_roadmap = (0u64, 0usize);
    for strategy in Strategy::ALL {
        let mut sums = vec![0.0; budgets.len()];
        for env in &envs {
            let planner = PlannerSettings {
                strategy,
                ..PlannerSettings::default()
            };
            let e = run(env, planner, cfg.max_budget, budgets.clone(), &big_pool)?;
            write!(out, "{:<12} {:<14}", env.name, strategy.as_str())?;
            for (i, b) in budgets.iter().enumerate() {
                let pts: Vec<_> = e
                    .arms
                    .iter()
                    .filter_map(|a| a.convergence.iter().find(|c| c.budget == *b))
                    .collect();
                let s = pts.iter().map(|c| c.rvdsa_sr).sum::<f64>() / e.arms.len() as f64;
                let v = pts.iter().map(|c| c.voxel_coverage).sum::<f64>() / e.arms.len() as f64;
                let nodes: u64 = pts.iter().map(|c| c.roadmap_nodes).sum();
                sums[i] += s;
                write!(out, " {s:>9.4}")?;
                csv += &format!(
                    "{},{},{b},{s:.6},{v:.6},{nodes}\n",
                    env.name,
                    strategy.as_str()
                );
            }
            for a in &e.arms {
                if a.roadmap_nodes > largest_roadmap.0 {
                    largest_roadmap = (a.roadmap_nodes, a.memory_bytes);
                }
            }
            writeln!(
                out,
                " {:>8.3} {:>9.0}",
                e.voxel_coverage,
                peak_rss_mb().unwrap_or(f64::NAN)
            )?;
        }
        means.push((
            strategy,
            sums.iter().map(|s| s / envs.len() as f64).collect(),
        ));
    }
    for (strategy, m) in &means {
        write!(out, "{:<12} {:<14}", "mean", strategy.as_str())?;
        for s in m {
            write!(out, " {s:>9.4}")?;
        }
        writeln!(out)?;
    }
    writeln!(
        out,
        "(MB peak: the process's peak resident memory up to that row, not the row's own)\n\
         largest roadmap: {} nodes, {:.0} MB estimated (target: 1e6 nodes in < 512 MB); peak RSS {:.0} MB\n",
        largest_roadmap.0,
        largest_roadmap.1 as f64 / 1e6,
        peak_rss_mb().unwrap_or(f64::NAN)
    )?;
    std::fs::write(cfg.out_dir.join("score_vs_budget.csv"), csv)?;

    // C. Step sizes and walk length, one at a time around the defaults, paired by seed and
    // anatomy (single runs differ by ~10% between seeds, the effects sought are a few %).
    let sweep_seeds: Vec<u64> = (cfg.seed..cfg.seed + cfg.sweep_seeds.max(1)).collect();
    writeln!(
        out,
        "C. sweep at budget {} per arm, seeds {}..={}: mean RVDSA over the anatomies and seeds \
         (score per evaluated node), and the mean of the paired changes against the defaults",
        cfg.sweep_budget,
        sweep_seeds[0],
        sweep_seeds[sweep_seeds.len() - 1]
    )?;
    let def = PlannerSettings::default();
    // One run of sections C and E: the sweep budget, one seed, a variant's settings.
    let sweep_run = |env: &Environment, seed: u64, planner: PlannerSettings| {
        let req = EvalRequest {
            design: cfg.design,
            budget: cfg.sweep_budget,
            seed,
            planner,
            objective: Objective::Rvdsa,
        };
        evaluate(env, &model, &req, &EvalOptions::default(), &big_pool, None)
            .map_err(std::io::Error::other)
    };
    let mut variants: Vec<(String, PlannerSettings)> = vec![
        ("defaults".into(), def),
        (
            "paper (alpha 0.01; walk 1)".into(),
            PlannerSettings {
                batch_size: def.batch_size,
                ..PlannerSettings::paper()
            },
        ),
    ];
    for a in [0.01, 0.1, 0.5, 0.7, 1.0, 2.0] {
        if a == def.alpha_ik {
            continue;
        }
        variants.push((
            format!("alpha_ik {a}"),
            PlannerSettings { alpha_ik: a, ..def },
        ));
    }
    for a in [0.01, 0.1, 0.3, 2.0] {
        variants.push((
            format!("alpha_null {a}"),
            PlannerSettings {
                alpha_null: a,
                ..def
            },
        ));
    }
    for w in [1, 4, 8, 32] {
        variants.push((
            format!("walk_length {w}"),
            PlannerSettings {
                walk_length: w,
                ..def
            },
        ));
    }
    writeln!(
        out,
        "{:<28} {:>9} {:>9} {:>10} {:>8} {:>8} {:>8}",
        "variant", "RVDSA sr", "voxels", "vs default", "paired", "+- s.e.", "seconds"
    )?;
    let mut csv = String::from(
        "variant,alpha_ik,alpha_null,walk_length,anatomy,seed,rvdsa_sr,voxel_coverage,seconds\n",
    );
    let (mut default_score, mut default_runs) = (0.0, Vec::new());
    for (name, p) in &variants {
        let (mut s, mut v, mut secs) = (0.0, 0.0, 0.0);
        let mut runs = Vec::new();
        for env in &envs {
            for &seed in &sweep_seeds {
                let e = sweep_run(env, seed, *p)?;
                s += e.rvdsa_sr;
                v += e.voxel_coverage;
                secs += e.elapsed_s;
                runs.push(e.rvdsa_sr);
                csv += &format!(
                    "{name},{},{},{},{},{seed},{:.6},{:.6},{:.2}\n",
                    p.alpha_ik,
                    p.alpha_null,
                    p.walk_length,
                    env.name,
                    e.rvdsa_sr,
                    e.voxel_coverage,
                    e.elapsed_s
                );
            }
        }
        let n = runs.len() as f64;
        s /= n;
        v /= n;
        if name == "defaults" {
            default_score = s;
            default_runs = runs.clone();
        }
        let (mean, se) = paired_change(&runs, &default_runs);
        writeln!(
            out,
            "{:<28} {:>9.4} {:>9.3} {:>9.2}x {:>7.1}% {:>7.1}% {:>8.1}",
            name,
            s,
            v,
            s / default_score.max(1e-12),
            100.0 * mean,
            100.0 * se,
            secs
        )?;
    }
    writeln!(out)?;
    std::fs::write(cfg.out_dir.join("sweep.csv"), csv)?;

    // D. Batch versus sequential, paired by seed: streams are keyed by the global sample
    // number, so both runs draw the same samples; what separates them is the batching alone,
    // plus the chaotic divergence of two roadmaps that differ anywhere.
    let sizes = [def.batch_size, MANY_CORE_BATCH];
    writeln!(
        out,
        "D. batching: default batch ({} samples) and {} (one job on 128 threads, 16 samples \
         each) versus sequential (batch 1), budget {} per arm, seeds {}..={} (paired)",
        def.batch_size,
        MANY_CORE_BATCH,
        cfg.batch_budget,
        cfg.seed,
        cfg.seed + cfg.batch_seeds - 1
    )?;
    writeln!(
        out,
        "{:<12} {:>6} {:>11} {:>11} {:>10} {:>10} {:>10}",
        "anatomy", "batch", "sequential", "batched", "change", "+- s.e.", "of means"
    )?;
    let mut csv = String::from(
        "anatomy,batch_size,seed,sequential_rvdsa_sr,batched_rvdsa_sr,relative_change\n",
    );
    let mut worst = [f64::INFINITY; 2];
    for env in &envs {
        let at = |seed, batch_size| {
            let req = EvalRequest {
                design: cfg.design,
                budget: cfg.batch_budget,
                seed,
                planner: PlannerSettings { batch_size, ..def },
                objective: Objective::Rvdsa,
            };
            evaluate(env, &model, &req, &EvalOptions::default(), &big_pool, None)
                .map(|e| e.rvdsa_sr)
                .map_err(std::io::Error::other)
        };
        let seeds: Vec<u64> = (cfg.seed..cfg.seed + cfg.batch_seeds).collect();
        let seq: Vec<f64> = seeds.iter().map(|&s| at(s, 1)).collect::<Result<_, _>>()?;
        let seq_sum: f64 = seq.iter().sum();
        for (w, &size) in worst.iter_mut().zip(&sizes) {
            let mut bats = Vec::new();
            for (&seed, &sq) in seeds.iter().zip(&seq) {
                let bat = at(seed, size)?;
                let change = bat / sq.max(1e-12) - 1.0;
                bats.push(bat);
                csv += &format!("{},{size},{seed},{sq:.6},{bat:.6},{change:.6}\n", env.name);
            }
            let n = bats.len() as f64;
            let bat_sum: f64 = bats.iter().sum();
            let (mean, se) = paired_change(&bats, &seq);
            // The change of the means, the figure the target is about.
            let ratio = bat_sum / seq_sum.max(1e-12) - 1.0;
            *w = w.min(ratio);
            writeln!(
                out,
                "{:<12} {:>6} {:>11.4} {:>11.4} {:>9.1}% {:>9.1}% {:>9.1}%",
                env.name,
                size,
                seq_sum / n,
                bat_sum / n,
                100.0 * mean,
                100.0 * se,
                100.0 * ratio
            )?;
        }
    }
    for (w, size) in worst.iter().zip(sizes) {
        writeln!(
            out,
            "batch {size}: largest loss of the mean score {:.1}% (target: within 5%; \"change\" is \
             the mean of the per-seed changes; single runs of different seeds differ by ~10%)",
            100.0 * w
        )?;
    }
    std::fs::write(cfg.out_dir.join("batch.csv"), csv)?;

    // E. Edge resolution: what a coarser local-path check buys in speed and costs in
    // strictness (a coarser check accepts edges a finer one rejects, so the score rises).
    writeln!(
        out,
        "\nE. edge resolution at budget {} per arm, seeds {}..={}, {cores} threads: mean RVDSA, \
         paired change against the default ({} mm), edge configurations checked per node",
        cfg.sweep_budget,
        sweep_seeds[0],
        sweep_seeds[sweep_seeds.len() - 1],
        def.edge_resolution
    )?;
    writeln!(
        out,
        "{:<10} {:>9} {:>8} {:>8} {:>13} {:>14} {:>8} {:>9}",
        "res. mm",
        "RVDSA sr",
        "paired",
        "+- s.e.",
        "edge cfg/node",
        "nodes/s/thread",
        "seconds",
        "unsafe"
    )?;
    let mut audit_csv = String::from("edge_resolution,anatomy,accepted,rejected_at_fine\n");
    let mut csv = String::from(
        "edge_resolution,anatomy,seed,rvdsa_sr,voxel_coverage,edge_configurations,nodes,seconds\n",
    );
    let mut base_runs: Vec<f64> = Vec::new();
    for res in [def.edge_resolution, 0.5, 2.0, 4.0] {
        let p = PlannerSettings {
            edge_resolution: res,
            ..def
        };
        let (mut score, mut secs, mut nodes, mut configs) = (0.0, 0.0, 0u64, 0u64);
        let mut runs = Vec::new();
        for env in &envs {
            for &seed in &sweep_seeds {
                let e = sweep_run(env, seed, p)?;
                let n: u64 = e.arms.iter().map(|a| a.nodes_evaluated).sum();
                let c: u64 = e.arms.iter().map(|a| a.edge_configurations_checked).sum();
                score += e.rvdsa_sr;
                secs += e.elapsed_s;
                nodes += n;
                configs += c;
                runs.push(e.rvdsa_sr);
                csv += &format!(
                    "{res},{},{seed},{:.6},{:.6},{c},{n},{:.3}\n",
                    env.name, e.rvdsa_sr, e.voxel_coverage, e.elapsed_s
                );
            }
        }
        if base_runs.is_empty() {
            base_runs = runs.clone();
        }
        let (mean, se) = paired_change(&runs, &base_runs);
        let (mut accepted, mut missed) = (0, 0);
        for (env, &n) in envs.iter().zip(&cfg.anatomies) {
            let (a, m) = audit_edges(env, &model, cfg.design, res, cfg.edge_audit, [cfg.seed, n]);
            accepted += a;
            missed += m;
            audit_csv += &format!("{res},{},{a},{m}\n", env.name);
        }
        writeln!(
            out,
            "{:<10} {:>9.4} {:>7.1}% {:>7.1}% {:>13.2} {:>14.0} {:>8.1} {:>8.2}%",
            res,
            score / runs.len() as f64,
            100.0 * mean,
            100.0 * se,
            configs as f64 / nodes.max(1) as f64,
            nodes as f64 / secs.max(1e-9) / cores as f64,
            secs,
            100.0 * missed as f64 / accepted.max(1) as f64
        )?;
    }
    writeln!(
        out,
        "(an accepted edge's configurations are each within the resolution, in arm motion, of \
         a checked free one; \"unsafe\": of {} random short edges per arm and anatomy between \
         free configurations, the share of those accepted that a {AUDIT_RESOLUTION} mm check \
         rejects)",
        cfg.edge_audit
    )?;
    std::fs::write(cfg.out_dir.join("edge_resolution.csv"), csv)?;
    std::fs::write(cfg.out_dir.join("edge_audit.csv"), audit_csv)?;
    writeln!(out, "\nCSV files in {}", cfg.out_dir.display())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_description_names_the_first_cpu_with_its_family() {
        let two = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 26\nmodel\t\t: 2\n\
                   model name\t: AMD EPYC\nstepping\t: 1\n\nprocessor\t: 1\ncpu family\t: 25\n\
                   model\t\t: 1\nmodel name\t: Other\nstepping\t: 0\n";
        assert_eq!(
            cpu_description(two).as_deref(),
            Some("AMD EPYC (family 26, model 2, stepping 1)")
        );
        // No identifiers (e.g. an ARM kernel's format): the name alone; no name: nothing.
        assert_eq!(
            cpu_description("model name\t: Some CPU\n").as_deref(),
            Some("Some CPU")
        );
        assert_eq!(cpu_description("processor\t: 0\nBogoMIPS\t: 50\n"), None);
    }

    /// Every section runs and writes its table and CSV file (tiny budgets: a smoke test of
    /// the plumbing, not a measurement).
    #[test]
    fn evaluate_bench_writes_every_section() {
        let dir = std::env::temp_dir().join(format!("dexopt-bench-{}", std::process::id()));
        let cfg = EvaluateBench {
            throughput_budget: 300,
            threads: vec![1, 2],
            throughput_repeats: 1,
            max_budget: 1000,
            sweep_budget: 300,
            sweep_seeds: 1,
            batch_budget: 300,
            batch_seeds: 2,
            edge_audit: 30,
            anatomies: vec![1],
            ..EvaluateBench::full(dir.clone())
        };
        let mut out = Vec::new();
        evaluate_table(&cfg, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        for head in [
            "A. throughput",
            "A2. work and span",
            "B. RVDSA",
            "C. sweep",
            "D. batching",
            "E. edge",
        ] {
            assert!(text.contains(head), "no section {head:?} in\n{text}");
        }
        for f in [
            "throughput.csv",
            "span.csv",
            "score_vs_budget.csv",
            "sweep.csv",
            "batch.csv",
            "edge_resolution.csv",
            "edge_audit.csv",
        ] {
            let csv = std::fs::read_to_string(dir.join(f)).unwrap();
            assert!(csv.lines().count() > 1, "{f} is empty");
            let cols = csv.lines().next().unwrap().split(',').count();
            assert!(
                csv.lines().all(|l| l.split(',').count() == cols),
                "{f}: ragged rows"
            );
        }
        // Section E's default row is the default itself: no change against it.
        let e = text.split("E. edge").nth(1).unwrap();
        let row = e.lines().find(|l| l.starts_with("1 ")).unwrap();
        assert!(row.contains(" 0.0%"), "{row}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn paired_change_is_the_mean_relative_change() {
        let (m, se) = paired_change(&[1.1, 0.9, 1.0], &[1.0, 1.0, 1.0]);
        assert!(m.abs() < 1e-12);
        assert!((se - (0.01f64 / 3.0).sqrt()).abs() < 1e-12, "{se}");
        let (m, se) = paired_change(&[2.0], &[1.0]);
        assert!((m - 1.0).abs() < 1e-12 && se.is_nan());
    }
}
