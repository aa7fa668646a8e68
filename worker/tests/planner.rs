//! The evaluator's contract: determinism for any thread count, budget extension, the
//! obstacle-free and upper-bound oracles, witnesses, golden scores, refusals.

use std::sync::OnceLock;

use dexopt_common::anatomy::{self, Anatomy, PreprocessSettings, ScopePose};
use dexopt_common::coverage::Coverage;
use dexopt_common::environment::Environment;
use dexopt_common::icosphere::icosphere;
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::robot::{Design, RobotModel};
use dexopt_common::volume::{ClassVolume, Grid, LUMEN};
use dexopt_worker::evaluate::EvalOptions;
use dexopt_worker::{
    EvalRequest, Evaluation, Objective, PlannerSettings, Strategy, evaluate, thread_pool,
};

fn synthetic(n: usize) -> &'static Environment {
    static ENVS: OnceLock<Vec<Environment>> = OnceLock::new();
    &ENVS.get_or_init(|| {
        (0..5)
            .map(|i| Environment::new(&anatomy::load(&format!("synthetic-{i}")).unwrap()))
            .collect()
    })[n]
}

fn run(
    env: &Environment,
    design: [f64; 3],
    budget: u64,
    seed: u64,
    planner: PlannerSettings,
    threads: usize,
) -> Evaluation {
    let req = EvalRequest {
        design: Design::new(design).unwrap(),
        budget,
        seed,
        planner,
        objective: Objective::Rvdsa,
    };
    let opts = EvalOptions {
        checkpoints: EvalOptions::even_checkpoints(budget, 20),
        witnesses: true,
        cancel: None,
        measure_span: false,
    };
    evaluate(
        env,
        &RobotModel::default(),
        &req,
        &opts,
        &thread_pool(threads).unwrap(),
        None,
    )
    .unwrap()
}

/// Everything but timings and memory, as JSON.
fn fingerprint(e: &Evaluation) -> String {
    let mut v = serde_json::to_value(e).unwrap();
    v["elapsed_s"] = 0.into();
    for a in v["arms"].as_array_mut().unwrap() {
        a["timings"] = 0.into();
        a["memory_bytes"] = 0.into();
    }
    let w: Vec<_> = e.arms.iter().map(|a| a.witnesses.clone()).collect();
    format!("{v}{w:?}")
}

#[test]
fn identical_for_any_thread_count() {
    for (n, strategy) in [
        (0, Strategy::Combined),
        (3, Strategy::JacobianOnly),
        (1, Strategy::RandomOnly),
    ] {
        let planner = PlannerSettings {
            strategy,
            batch_size: 64,
            ..PlannerSettings::default()
        };
        let base = run(synthetic(n), [20.0, 20.0, 30.0], 12_000, 5, planner, 1);
        assert!(base.arms.iter().all(|a| a.roadmap_nodes > 100));
        for threads in [2, 3, 8, 128] {
            let other = run(
                synthetic(n),
                [20.0, 20.0, 30.0],
                12_000,
                5,
                planner,
                threads,
            );
            assert_eq!(
                fingerprint(&base),
                fingerprint(&other),
                "synthetic-{n} {strategy} threads {threads}"
            );
        }
    }
}

#[test]
fn a_larger_budget_extends_the_smaller_one() {
    let env = synthetic(2);
    let planner = PlannerSettings::default();
    let big = run(env, [25.0, 15.0, 30.0], 40_000, 9, planner, 2);
    for arm in &big.arms {
        let c = &arm.convergence;
        assert_eq!(c.len(), 20);
        assert!(
            c.windows(2).all(|w| w[1].rvdsa_sr >= w[0].rvdsa_sr),
            "score dropped: {c:?}"
        );
        assert_eq!(c.last().unwrap().rvdsa_sr, arm.rvdsa_sr);
    }
    // Budgets that end mid-batch and mid-walk.
    for j in [3usize, 11] {
        let budget = big.arms[0].convergence[j].budget;
        let small = run(env, [25.0, 15.0, 30.0], budget, 9, planner, 1);
        for (s, b) in small.arms.iter().zip(&big.arms) {
            assert_eq!(
                s.rvdsa_sr, b.convergence[j].rvdsa_sr,
                "budget {budget} {}",
                s.arm
            );
            assert_eq!(s.roadmap_nodes, b.convergence[j].roadmap_nodes);
        }
    }
}

#[test]
fn the_score_never_exceeds_the_coverage_of_all_sampled_rays() {
    for n in 0..5 {
        for strategy in Strategy::ALL {
            let planner = PlannerSettings {
                strategy,
                ..PlannerSettings::default()
            };
            let e = run(synthetic(n), [15.0, 25.0, 35.0], 6_000, 3, planner, 2);
            for a in &e.arms {
                assert!(
                    a.reached_cells <= a.sampled_cells,
                    "synthetic-{n} {strategy}"
                );
                assert!(a.start_component_nodes <= a.roadmap_nodes);
                assert!(a.roadmap_nodes <= a.nodes_evaluated + 1);
                assert_eq!(a.nodes_evaluated, 6_000);
                assert!(a.rvdsa_sr >= 0.0 && a.rvdsa_sr <= 4.0 * std::f64::consts::PI);
                assert!(
                    (a.rvdsa_sr
                        - 4.0 * std::f64::consts::PI * a.reached_cells as f64
                            / (a.goal_voxels as f64 * 320.0))
                        .abs()
                        < 1e-12
                );
            }
        }
    }
}

/// A volume with no obstacles within reach: every configuration and every edge is free, so
/// every node joins the start component and the score equals the coverage of all nodes.
fn obstacle_free() -> Environment {
    let n = 128usize;
    let h = (n / 2) as f64;
    let mut affine = nalgebra::Matrix4::identity();
    for a in 0..3 {
        affine[(a, 3)] = -h;
    }
    let grid = Grid {
        dims: [n; 3],
        spacing: [1.0; 3],
        affine,
    };
    let mut goals = Vec::new();
    for k in 18..30u32 {
        for j in 42..54u32 {
            for i in 40..52u32 {
                goals.push([i + 16, j + 16, k + 64]);
            }
        }
    }
    goals.sort_by_key(|g| (g[2], g[1], g[0]));
    let mut a = Anatomy {
        name: "free".into(),
        source: grid,
        crop_offset: [0; 3],
        crop: ClassVolume {
            grid,
            classes: vec![LUMEN; grid.len()],
        },
        goals,
        entry: [64, 64, 64],
        scope: ScopePose::from_direction([0.0; 3], [0.0, 0.0, 1.0], None).unwrap(),
        scope_auto: false,
        centerline: Vec::new(),
        polyp_voxels: 0,
        target_voxels: 0,
        settings: PreprocessSettings::default(),
        hash: String::new(),
    };
    a.hash = a.compute_hash();
    Environment::new(&a)
}

#[test]
fn obstacle_free_score_equals_brute_force_coverage_of_the_node_set() {
    let env = obstacle_free();
    for strategy in Strategy::ALL {
        let planner = PlannerSettings {
            strategy,
            ..PlannerSettings::default()
        };
        let e = run(&env, [20.0, 20.0, 12.0], 8_000, 4, planner, 2);
        for a in &e.arms {
            assert_eq!(
                a.nodes_evaluated + 1,
                a.roadmap_nodes,
                "{strategy}: everything is free"
            );
            assert_eq!(
                a.start_component_nodes, a.roadmap_nodes,
                "{strategy}: everything connected"
            );
            assert_eq!(a.components, 1);
            assert_eq!(a.reached_cells, a.sampled_cells);
            assert!(a.reached_cells > 0, "{strategy}");
        }
        // Brute force from the witnesses' own kinematics: each cell they claim is real.
        let model = RobotModel::default();
        for a in &e.arms {
            let kin = ArmKinematics::new(&model, a.arm, Design::new(e.design).unwrap());
            let mut cov = Coverage::new(env.goal_count());
            for w in &a.witnesses {
                let sh = kin.shape(&w.q);
                let g = env.goal_at(&sh.tip).expect("witness tip in a goal voxel");
                assert_eq!(env.goal_voxels[g as usize], w.voxel);
                let t = sh.tangent;
                assert_eq!(icosphere().lookup(&[t.x, t.y, t.z]) as u32, w.triangle);
                cov.mark(dexopt_common::coverage::cell(g, w.triangle as usize));
            }
            assert_eq!(cov.reached_cells(), a.reached_cells);
        }
    }
}

#[test]
fn witnesses_are_collision_free_and_reach_their_cells() {
    let env = synthetic(4);
    let e = run(
        env,
        [20.0, 20.0, 30.0],
        20_000,
        2,
        PlannerSettings::default(),
        2,
    );
    let model = RobotModel::default();
    let rule = dexopt_common::collision::CollisionRule::default();
    for a in &e.arms {
        assert_eq!(a.witnesses.len() as u64, a.reached_cells);
        assert!(a.reached_cells > 0);
        let kin = ArmKinematics::new(&model, a.arm, Design::new(e.design).unwrap());
        for w in &a.witnesses {
            let sh = kin.shape(&w.q);
            assert!(!env.clearance.collides(&sh, &rule));
            let g = env.goal_at(&sh.tip).unwrap();
            assert_eq!(env.goal_voxels[g as usize], w.voxel);
            assert_eq!(icosphere().lookup(&w.direction) as u32, w.triangle);
        }
    }
}

#[test]
fn a_colliding_start_scores_zero_with_a_flag() {
    // Fully retracted, the outer pair alone still sticks out 72 mm, far past the polyp.
    let e = run(
        synthetic(0),
        [50.0, 50.0, 50.0],
        1_000,
        1,
        PlannerSettings::default(),
        1,
    );
    for a in &e.arms {
        assert!(a.start_collides);
        assert_eq!(a.rvdsa_sr, 0.0);
        // Nothing was sampled.
        assert_eq!((a.nodes_evaluated, a.roadmap_nodes), (0, 0));
    }
    assert_eq!(e.rvdsa_sr, 0.0);
}

#[test]
fn the_papers_exact_algorithm_runs() {
    let e = run(
        synthetic(1),
        [20.0, 20.0, 30.0],
        3_000,
        1,
        PlannerSettings::paper(),
        2,
    );
    for a in &e.arms {
        assert_eq!(a.nodes_evaluated, 3_000);
        assert!(a.roadmap_nodes > 100);
    }
}

#[test]
fn bad_requests_are_refused() {
    let env = synthetic(0);
    let pool = thread_pool(1).unwrap();
    let model = RobotModel::default();
    let ok = EvalRequest {
        design: Design::new([10.0, 10.0, 10.0]).unwrap(),
        budget: 10,
        seed: 1,
        planner: PlannerSettings::default(),
        objective: Objective::Rvdsa,
    };
    let eval = |r: &EvalRequest| evaluate(env, &model, r, &EvalOptions::default(), &pool, None);
    assert!(eval(&ok).is_ok());
    let mut r = ok.clone();
    r.budget = 0;
    assert!(eval(&r).unwrap_err().to_string().contains("budget"));
    let mut r = ok.clone();
    r.design.d2 = f64::NAN;
    assert!(eval(&r).is_err());
    let mut r = ok.clone();
    r.design.d1 = 60.0;
    assert!(eval(&r).is_err());
    let mut r = ok.clone();
    r.planner.batch_size = 0;
    assert!(eval(&r).unwrap_err().to_string().contains("batch_size"));
    let mut r = ok.clone();
    r.planner.alpha_ik = f64::NAN;
    assert!(eval(&r).is_err());
    for res in [0.0, 1e-9, f64::NAN, f64::INFINITY, 10.5, -1.0] {
        let mut r = ok.clone();
        r.planner.edge_resolution = res;
        assert!(
            eval(&r)
                .unwrap_err()
                .to_string()
                .contains("edge_resolution"),
            "{res}"
        );
    }
    let mut r = ok.clone();
    r.planner.edge_resolution = 10.0;
    assert!(eval(&r).is_ok());
    // Undamped steps are singular at the straight start configuration.
    for damping in [0.0, 1e-200, -1.0, 2e6, f64::NAN, f64::INFINITY] {
        let mut r = ok.clone();
        r.planner.damping = damping;
        assert!(
            eval(&r).unwrap_err().to_string().contains("damping"),
            "{damping}"
        );
    }
    assert!(thread_pool(0).is_err());
}

/// Golden scores: a change to the algorithm that moves them must update them in the same
/// commit, with the reason.
#[test]
fn golden_scores() {
    let e = run(
        synthetic(0),
        [20.0, 20.0, 30.0],
        20_000,
        42,
        PlannerSettings::default(),
        2,
    );
    let got: Vec<(u64, u64)> = e
        .arms
        .iter()
        .map(|a| (a.reached_cells, a.roadmap_nodes))
        .collect();
    let bits: Vec<u64> = e.arms.iter().map(|a| a.rvdsa_sr.to_bits()).collect();
    println!("golden: {got:?} {bits:?}");
    assert_eq!(got, GOLDEN_CELLS_NODES, "golden scores changed");
    assert_eq!(bits, [4593782744784208965, 4595131712515194433]);
    // Raise it with the goldens: coordinators refuse workers of another revision.
    assert_eq!(dexopt_worker::EVALUATOR_REVISION, 16);
}
// Updated when the defaults moved to the sweep's choice (alpha_null 0.1 -> 1) and edge
// checks got per-edge displacement bounds; then when walks gained the origin refresh and
// connections to earlier samples of the same batch (closer to the sequential planner); then
// when sample streams were keyed by the global sample number (paired batch comparisons) and
// the origin refresh was iterated to the sequential planner's choice of origins; then when
// edges took the smaller of the first-order and the second-order displacement bound (fewer
// resolution steps on most edges, so a different set of checked configurations); then when
// the second-order remainder integrated region C's linearly growing terms (a tighter bound)
// and edges whose remainder dominates were halved before stepping (fewer checked
// configurations, a different set of them, so borderline edges can change verdict); then when
// the default alpha_ik moved from 1 to 0.7 (the paired multi-seed sweep: +3.5% at 1e5 nodes,
// +3.2% at 1e6, docs/MODEL.md "Defaults"); then when the origin refresh ran to its fixed point
// and each sample's PRM* k counted the earlier samples' nodes (batches now reproduce the
// sequential planner exactly); then when the second-order edge bound was integrated along
// each piece and its steps graded to equal bounded motion (12% fewer checked edge
// configurations, a different set of them, so borderline edges can change verdict; paired
// mean score change +0.02% +- 0.21% over 20 runs, docs/MODEL.md "Session 18"); then when the
// remainder bound combined each bent segment's rotation and curvature rates as orthogonal
// vectors (a tighter rigorous bound: fewer checked edge configurations, a different set of
// them, so borderline edges can change verdict; docs/MODEL.md "Session 20").
const GOLDEN_CELLS_NODES: &[(u64, u64)] = &[(4413, 14317), (5703, 15679)];

/// Streams are keyed by the global sample number, so a batch draws the same samples as the
/// sequential planner; the origin refresh, run to its fixed point, starts every walk where the
/// sequential planner would; batch neighbours let a sample see the earlier samples' nodes, its
/// PRM* `k` counts them, and the apply drops the neighbour edges of linked walk steps whose
/// origin joined the start component earlier in the batch (the sequential planner never
/// queries those): batches of 2, 256 and 2048 (one batch holding the whole budget) reproduce
/// batch 1 bit for bit, with and without the linked-walk query skip. Before session 7 (the
/// refresh cut at 8 passes, `k` fixed per batch) only batches of 2 did here.
#[test]
fn batches_reproduce_the_sequential_planner() {
    for strategy in [Strategy::JacobianOnly, Strategy::Combined] {
        for (connect, sizes) in [(false, &[2u32, 256, 2048][..]), (true, &[2048][..])] {
            let settings = |batch_size| PlannerSettings {
                strategy,
                batch_size,
                connect_linked_walks: connect,
                ..PlannerSettings::default()
            };
            let one = run(synthetic(2), [20.0, 20.0, 30.0], 20_000, 5, settings(1), 2);
            for &size in sizes {
                let batched = run(
                    synthetic(2),
                    [20.0, 20.0, 30.0],
                    20_000,
                    5,
                    settings(size),
                    2,
                );
                for (a, b) in one.arms.iter().zip(&batched.arms) {
                    assert_eq!(
                        (a.rvdsa_sr.to_bits(), a.reached_cells, a.roadmap_nodes),
                        (b.rvdsa_sr.to_bits(), b.reached_cells, b.roadmap_nodes),
                        "seed 5 {strategy:?} batch {size} connect {connect} arm {:?}",
                        a.arm
                    );
                }
            }
        }
    }
}

/// The same across anatomies, designs, seeds and batch sizes that divide nothing evenly: the
/// batched planner is the sequential planner, only faster on many threads.
#[test]
fn batches_reproduce_the_sequential_planner_across_seeds() {
    let cases = [
        (0usize, [20.0, 20.0, 30.0]),
        (1, [45.0, 5.0, 12.5]),
        (3, [8.0, 33.0, 41.0]),
        (4, [30.0, 30.0, 30.0]),
    ];
    for (i, (anatomy, design)) in cases.into_iter().enumerate() {
        let seed = 100 + i as u64;
        let settings = |batch_size| PlannerSettings {
            batch_size,
            ..PlannerSettings::default()
        };
        let one = run(synthetic(anatomy), design, 8_000, seed, settings(1), 2);
        for size in [7, 256, 2048] {
            let batched = run(synthetic(anatomy), design, 8_000, seed, settings(size), 2);
            for (a, b) in one.arms.iter().zip(&batched.arms) {
                assert_eq!(
                    (
                        a.rvdsa_sr.to_bits(),
                        a.reached_cells,
                        a.roadmap_nodes,
                        a.components
                    ),
                    (
                        b.rvdsa_sr.to_bits(),
                        b.reached_cells,
                        b.roadmap_nodes,
                        b.components
                    ),
                    "seed {seed} synthetic-{anatomy} design {design:?} batch {size} arm {:?}",
                    a.arm
                );
            }
        }
    }
}

#[test]
fn a_cancelled_evaluation_stops_within_a_batch() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    let env = synthetic(0);
    let budget = 1_000_000;
    let req = EvalRequest {
        design: Design::new([20.0, 20.0, 30.0]).unwrap(),
        budget,
        seed: 1,
        planner: PlannerSettings::default(),
        objective: Objective::Rvdsa,
    };
    let cancel = Arc::new(AtomicBool::new(false));
    let opts = EvalOptions {
        cancel: Some(cancel.clone()),
        measure_span: false,
        ..EvalOptions::default()
    };
    let most = AtomicU64::new(0);
    let progress = |done: u64, _total: u64| {
        most.fetch_max(done, Ordering::Relaxed);
        // Cancel once both arms have planned a little.
        if done >= 2_000 {
            cancel.store(true, Ordering::Relaxed);
        }
    };
    let pool = thread_pool(2).unwrap();
    let got = evaluate(
        env,
        &RobotModel::default(),
        &req,
        &opts,
        &pool,
        Some(&progress),
    );
    assert!(
        matches!(got, Err(dexopt_worker::WorkerError::Cancelled)),
        "{got:?}"
    );
    // The count is the sum over both arms. After the batch that crossed 2,000, each arm
    // finishes at most the batch it is in when the flag is set: three batches of at most
    // `batch_size * walk_length` nodes each (a bound of 4 * 256 failed under load, when the
    // other arm's batch in flight happened to be a long one).
    let s = PlannerSettings::default();
    let batch = u64::from(s.batch_size) * u64::from(s.walk_length);
    assert!(
        most.load(Ordering::Relaxed) < 2_000 + 3 * batch,
        "planned {} nodes in all (both arms), cancelled after 2,000",
        most.load(Ordering::Relaxed)
    );
    // Cancelled before it starts: nothing is planned.
    let opts = EvalOptions {
        cancel: Some(Arc::new(AtomicBool::new(true))),
        measure_span: false,
        ..EvalOptions::default()
    };
    let got = evaluate(env, &RobotModel::default(), &req, &opts, &pool, None);
    assert!(matches!(got, Err(dexopt_worker::WorkerError::Cancelled)));
}

/// The neighbour search's start-component shortcut (a prefix of the k nearest, then only
/// the nodes outside the start component that rank among them) changes nothing: every field
/// of every arm's result, witnesses and edge counts included, equals the exhaustive search's,
/// for each strategy (random-only has too many components for the shortcut and takes the
/// exhaustive path), for small `k` (the prefix is all of it), for batch size 1, and with
/// linked walk steps queried too and no origin refresh.
#[test]
fn the_neighbour_shortcut_changes_nothing() {
    use dexopt_worker::planner::{RunOptions, run_arm};
    let cases = [
        (0, Strategy::Combined, PlannerSettings::default()),
        (2, Strategy::Combined, PlannerSettings::default()),
        (4, Strategy::JacobianOnly, PlannerSettings::default()),
        (1, Strategy::RandomOnly, PlannerSettings::default()),
        (
            3,
            Strategy::Combined,
            PlannerSettings {
                max_neighbours: 3,
                ..PlannerSettings::default()
            },
        ),
        (
            1,
            Strategy::Combined,
            PlannerSettings {
                batch_size: 1,
                ..PlannerSettings::default()
            },
        ),
        (
            2,
            Strategy::Combined,
            PlannerSettings {
                connect_linked_walks: true,
                refresh_origins: false,
                ..PlannerSettings::default()
            },
        ),
    ];
    let pool = thread_pool(2).unwrap();
    for (n, strategy, settings) in cases {
        let settings = PlannerSettings {
            strategy,
            ..settings
        };
        let kin = ArmKinematics::new(
            &RobotModel::default(),
            dexopt_common::robot::Arm::Left,
            Design::new([20.0, 20.0, 30.0]).unwrap(),
        );
        let result = |exhaustive: bool| {
            let opts = RunOptions {
                budget: 12_000,
                seed: 9,
                checkpoints: vec![3_000, 6_000, 12_000],
                witnesses: true,
                progress: None,
                cancel: None,
                exhaustive_neighbours: exhaustive,
                eager_batch_edges: false,
                single_refresh_window: false,
                fixed_batches: false,
                measure_span: false,
            };
            let a = pool.install(|| run_arm(synthetic(n), &kin, &settings, &opts));
            let mut v = serde_json::to_value(&a).unwrap();
            v["timings"] = 0.into();
            v["memory_bytes"] = 0.into();
            format!("{v}{:?}", a.witnesses)
        };
        assert_eq!(
            result(false),
            result(true),
            "synthetic-{n} {strategy:?} k<={} batch {}",
            settings.max_neighbours,
            settings.batch_size
        );
    }
}

/// Runs each case `(anatomy, strategy, settings, budget)` on both arms of design (20, 20, 30),
/// on two threads, with witnesses and the score recorded at a seventh, a third and all of the
/// budget: once with the default run options (`base` applied) and once with `base` and then
/// `reference` applied to them. Hands `check` the case's description and the two results.
fn against_reference(
    cases: Vec<(usize, Strategy, PlannerSettings, u64)>,
    seed: u64,
    base: impl Fn(&mut dexopt_worker::planner::RunOptions<'static>),
    reference: impl Fn(&mut dexopt_worker::planner::RunOptions<'static>),
    mut check: impl FnMut(&str, &dexopt_worker::result::ArmResult, &dexopt_worker::result::ArmResult),
) {
    use dexopt_worker::planner::{RunOptions, run_arm};
    let pool = thread_pool(2).unwrap();
    for (n, strategy, settings, budget) in cases {
        let settings = PlannerSettings {
            strategy,
            ..settings
        };
        for arm in dexopt_common::robot::Arm::BOTH {
            let kin = ArmKinematics::new(
                &RobotModel::default(),
                arm,
                Design::new([20.0, 20.0, 30.0]).unwrap(),
            );
            let result = |as_reference: bool| {
                let mut opts = RunOptions {
                    checkpoints: vec![budget / 7, budget / 3, budget],
                    witnesses: true,
                    ..RunOptions::new(budget, seed)
                };
                base(&mut opts);
                if as_reference {
                    reference(&mut opts);
                }
                pool.install(|| run_arm(synthetic(n), &kin, &settings, &opts))
            };
            let what = format!(
                "synthetic-{n} {arm:?} {strategy:?} k<={} batch {} walk {}{}{}",
                settings.max_neighbours,
                settings.batch_size,
                settings.walk_length,
                if settings.connect_linked_walks {
                    " linked queried"
                } else {
                    ""
                },
                if settings.refresh_origins {
                    ""
                } else {
                    " no refresh"
                }
            );
            check(&what, &result(false), &result(true));
        }
    }
}

/// Every field of an arm's result, witnesses included, but timings, memory and the edge
/// counters.
fn without_edge_counters(a: &dexopt_worker::result::ArmResult) -> String {
    let mut v = serde_json::to_value(a).unwrap();
    v["timings"] = 0.into();
    v["memory_bytes"] = 0.into();
    v["edges_checked"] = 0.into();
    v["edge_configurations_checked"] = 0.into();
    format!("{v}{:?}", a.witnesses)
}

/// [`without_edge_counters`], the neighbour-query count left out too.
fn without_work_counters(a: &dexopt_worker::result::ArmResult) -> String {
    let mut a = a.clone();
    a.neighbour_queries = 0;
    without_edge_counters(&a)
}

/// Deferring the edges to earlier nodes of the batch whose component the frozen roadmap
/// cannot tell (phase 3b checks only those the apply may need) changes nothing but the edge
/// counters: every other field of every arm's result, witnesses and convergence included,
/// equals that of checking them all with the node's other edges, for each strategy, for
/// batches of 1, 256 and 2048, small `k`, and with linked walk steps queried and no origin
/// refresh. And it checks fewer edges. (Debug builds also assert that the apply never meets
/// a deferred edge that matters without a verdict.)
#[test]
fn deferred_batch_edges_change_nothing_but_the_edge_count() {
    let cases = [
        (0, Strategy::Combined, PlannerSettings::default(), 3_000),
        (2, Strategy::Combined, PlannerSettings::default(), 12_000),
        (4, Strategy::JacobianOnly, PlannerSettings::default(), 6_000),
        (1, Strategy::RandomOnly, PlannerSettings::default(), 6_000),
        (
            3,
            Strategy::Combined,
            PlannerSettings {
                max_neighbours: 3,
                ..PlannerSettings::default()
            },
            6_000,
        ),
        (
            1,
            Strategy::Combined,
            PlannerSettings {
                batch_size: 1,
                ..PlannerSettings::default()
            },
            3_000,
        ),
        (
            3,
            Strategy::Combined,
            PlannerSettings {
                batch_size: 2048,
                ..PlannerSettings::default()
            },
            6_000,
        ),
        (
            2,
            Strategy::Combined,
            PlannerSettings {
                connect_linked_walks: true,
                refresh_origins: false,
                ..PlannerSettings::default()
            },
            6_000,
        ),
    ];
    against_reference(
        cases.to_vec(),
        5,
        |o| o.fixed_batches = true,
        |o| o.eager_batch_edges = true,
        |what, deferred, eager| {
            assert_eq!(
                without_edge_counters(deferred),
                without_edge_counters(eager),
                "{what}"
            );
            let fewer = (deferred.edges_checked, deferred.edge_configurations_checked);
            let all = (eager.edges_checked, eager.edge_configurations_checked);
            assert!(
                fewer.0 <= all.0 && fewer.1 <= all.1,
                "{what}: {fewer:?} > {all:?}"
            );
        },
    );
}

/// The origin refresh runs a batch's walks in windows that grow with the roadmap (the first
/// batch, on a one-node roadmap, in windows of 8, then about as many samples as there are
/// nodes), so that most walks first run from their final origin: the windows change nothing
/// but the edge counters (every other field, witnesses and convergence included, equals that
/// of one window per batch, for each strategy, several batch sizes and walk lengths, on both
/// arms), and over these cases, small budgets where the first batch is most of the run,
/// they check far fewer edge configurations (the walks run again less).
#[test]
fn refresh_windows_change_nothing_but_the_edge_count() {
    let cases = [
        (0, Strategy::Combined, PlannerSettings::default(), 1_000),
        (2, Strategy::Combined, PlannerSettings::default(), 3_000),
        (4, Strategy::JacobianOnly, PlannerSettings::default(), 2_000),
        (
            1,
            Strategy::Combined,
            PlannerSettings {
                batch_size: 2048,
                ..PlannerSettings::default()
            },
            3_000,
        ),
        (
            3,
            Strategy::Combined,
            PlannerSettings {
                batch_size: 64,
                walk_length: 4,
                ..PlannerSettings::default()
            },
            2_000,
        ),
    ];
    let (mut windowed, mut single) = (0u64, 0u64);
    against_reference(
        cases.to_vec(),
        3,
        |o| o.fixed_batches = true,
        |o| o.single_refresh_window = true,
        |what, w, s| {
            assert_eq!(without_edge_counters(w), without_edge_counters(s), "{what}");
            windowed += w.edge_configurations_checked;
            single += s.edge_configurations_checked;
        },
    );
    println!("edge configurations: windows {windowed}, one window {single}");
    assert!(
        windowed < single,
        "windows {windowed} vs one window {single}"
    );
}

/// The batch schedule (`planner::batch_len`: batches in proportion to the roadmap until it
/// holds `RAMP_NODES` nodes) changes nothing but the work counters (edges, edge
/// configurations and neighbour queries, which count the batches' spare work): every other
/// field of every arm's result, witnesses and convergence included, equals that of batches
/// of the full `batch_size` from the start, for each strategy, batches of 7, 16, 256 and
/// 2048, walks of 1 and 16, and with linked walk steps queried, with and without the origin
/// refresh (without it, where the batches move results, the run keeps full batches: equal
/// counters included). And over these cases, small budgets where the full batches are large
/// against the roadmap, it checks far fewer edge configurations.
#[test]
fn the_batch_schedule_changes_nothing_but_the_work_counters() {
    let with = |batch_size, walk_length| PlannerSettings {
        batch_size,
        walk_length,
        ..PlannerSettings::default()
    };
    let cases = [
        (0, Strategy::Combined, PlannerSettings::default(), 1_000),
        (2, Strategy::Combined, PlannerSettings::default(), 6_000),
        (4, Strategy::JacobianOnly, PlannerSettings::default(), 2_000),
        (1, Strategy::RandomOnly, PlannerSettings::default(), 2_000),
        (3, Strategy::Combined, with(2048, 16), 5_000),
        (1, Strategy::Combined, with(7, 16), 2_000),
        (0, Strategy::Combined, with(16, 1), 1_000),
        (4, Strategy::Combined, with(256, 1), 3_000),
        (
            0,
            Strategy::Combined,
            PlannerSettings {
                connect_linked_walks: true,
                ..PlannerSettings::default()
            },
            3_000,
        ),
        (
            2,
            Strategy::Combined,
            PlannerSettings {
                connect_linked_walks: true,
                refresh_origins: false,
                ..PlannerSettings::default()
            },
            3_000,
        ),
    ];
    let (mut ramped, mut fixed) = (0u64, 0u64);
    against_reference(
        cases.to_vec(),
        11,
        |_| {},
        |o| o.fixed_batches = true,
        |what, r, f| {
            assert_eq!(without_work_counters(r), without_work_counters(f), "{what}");
            if what.ends_with("no refresh") {
                assert_eq!(
                    (r.edge_configurations_checked, r.neighbour_queries),
                    (f.edge_configurations_checked, f.neighbour_queries),
                    "{what}"
                );
            }
            ramped += r.edge_configurations_checked;
            fixed += f.edge_configurations_checked;
        },
    );
    println!("edge configurations: schedule {ramped}, full batches {fixed}");
    assert!(
        10 * ramped < 8 * fixed,
        "schedule {ramped} vs full batches {fixed}"
    );
}

/// The schedule itself: in proportion to the roadmap (rounded up), at least `BATCH_MIN`, at
/// most the setting, and the setting from `RAMP_NODES` nodes on.
#[test]
fn batches_grow_with_the_roadmap_up_to_the_setting() {
    use dexopt_worker::planner::{BATCH_MIN, RAMP_NODES, batch_len};
    let ramp = RAMP_NODES as usize;
    assert_eq!(batch_len(256, 1), BATCH_MIN);
    assert_eq!(batch_len(256, 1000), 32);
    assert_eq!(batch_len(256, ramp / 2), 128);
    assert_eq!(batch_len(256, ramp / 2 + 1), 129);
    assert_eq!(batch_len(2048, ramp / 2), 1024);
    for cap in [1usize, 2, 3, 4, 7, 256, 2048, 65_536] {
        let first = cap.div_ceil(ramp).max(BATCH_MIN).min(cap);
        assert_eq!(batch_len(cap, 1), first, "cap {cap}");
        assert_eq!(batch_len(cap, ramp), cap, "cap {cap}");
        assert_eq!(batch_len(cap, 100 * ramp), cap, "cap {cap}");
        let mut last = 0;
        for nodes in (1..3 * ramp).step_by(97) {
            let len = batch_len(cap, nodes);
            let exact = (cap * nodes).div_ceil(ramp);
            assert_eq!(
                len,
                exact.clamp(BATCH_MIN.min(cap), cap),
                "cap {cap} nodes {nodes}"
            );
            assert!(len >= last, "cap {cap} nodes {nodes}: not monotone");
            last = len;
        }
    }
}

/// The last batch runs only the samples its budget can take: at a budget of one node, a
/// default batch does exactly the sequential planner's work (one sample, the same stream),
/// counters included, not a full batch's (before, 92 neighbour queries and 1,219 checked
/// edges for a one-node roadmap).
#[test]
fn a_budget_below_the_batch_size_does_only_its_own_work() {
    for seed in 1..=6 {
        let batched = run(
            synthetic(1),
            [20.0, 20.0, 30.0],
            1,
            seed,
            PlannerSettings::default(),
            2,
        );
        let sequential = run(
            synthetic(1),
            [20.0, 20.0, 30.0],
            1,
            seed,
            PlannerSettings {
                batch_size: 1,
                ..PlannerSettings::default()
            },
            2,
        );
        for (b, s) in batched.arms.iter().zip(&sequential.arms) {
            let counters = |a: &dexopt_worker::result::ArmResult| {
                (
                    a.rvdsa_sr.to_bits(),
                    a.nodes_evaluated,
                    a.roadmap_nodes,
                    a.neighbour_queries,
                    a.edges_checked,
                    a.edge_configurations_checked,
                )
            };
            assert_eq!(counters(b), counters(s), "seed {seed} arm {}", b.arm);
        }
    }
}

/// Measuring work and span (`dexopt bench evaluate`, section A2) changes no result, on one
/// thread and on two, and its figures are consistent: the work is the run's wall time, the
/// span is positive and at most the work, and every batch enters a parallel region.
#[test]
fn measuring_the_span_changes_no_result() {
    use dexopt_worker::planner::{RunOptions, run_arm};
    let kin = ArmKinematics::new(
        &RobotModel::default(),
        dexopt_common::robot::Arm::Right,
        Design::new([20.0, 20.0, 30.0]).unwrap(),
    );
    for (n, batch, threads) in [(2, 256, 1), (4, 64, 2)] {
        let settings = PlannerSettings {
            batch_size: batch,
            ..PlannerSettings::default()
        };
        let pool = thread_pool(threads).unwrap();
        let result = |measure_span: bool| {
            let opts = RunOptions {
                budget: 6_000,
                seed: 5,
                checkpoints: vec![1_000, 6_000],
                witnesses: true,
                progress: None,
                cancel: None,
                exhaustive_neighbours: false,
                eager_batch_edges: false,
                single_refresh_window: false,
                fixed_batches: false,
                measure_span,
            };
            pool.install(|| run_arm(synthetic(n), &kin, &settings, &opts))
        };
        let print = |a: &dexopt_worker::result::ArmResult| {
            let mut v = serde_json::to_value(a).unwrap();
            v["timings"] = 0.into();
            v["memory_bytes"] = 0.into();
            format!("{v}{:?}", a.witnesses)
        };
        let (plain, measured) = (result(false), result(true));
        assert_eq!(
            print(&plain),
            print(&measured),
            "synthetic-{n} batch {batch}"
        );
        assert!(plain.timings.span.is_unmeasured());
        assert!(
            !serde_json::to_string(&plain.timings)
                .unwrap()
                .contains("span")
        );
        let s = measured.timings.span;
        // Every batch holds at least `BATCH_MIN` samples of one node or more (the schedule
        // starts there), so there are at most this many batches.
        let fewest = dexopt_worker::planner::BATCH_MIN.min(batch as usize) as u64;
        let batches = 6_000u64.div_ceil(fewest);
        assert_eq!(s.work_s, measured.timings.total_s);
        assert!(s.span_s > 0.0 && s.span_s <= s.work_s, "{s:?}");
        assert!(s.serial_s > 0.0 && s.serial_s < s.span_s, "{s:?}");
        assert!(s.batches >= 1 && s.batches <= batches, "{s:?}");
        assert!(s.regions >= 2 * s.batches, "{s:?}");
    }
}
