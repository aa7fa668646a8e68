//! The planner's hot path allocates nothing per sample: allocations grow with the number of
//! batches (index rebuilds, batch query results, amortised vector growth), not with the number
//! of evaluated nodes. Counted with a wrapping global allocator.

// The only unsafe code in the workspace: a counting wrapper around the system allocator, in a
// test binary.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicU64, Ordering};

use dexopt_common::anatomy;
use dexopt_common::environment::Environment;
use dexopt_common::robot::{Design, RobotModel};
use dexopt_worker::evaluate::EvalOptions;
use dexopt_worker::{EvalRequest, Objective, PlannerSettings, evaluate, thread_pool};

struct Counting;

static ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// The counter is global and the test harness runs tests on parallel threads: each test holds
/// this lock, so no other test's allocations fall inside its measurements.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn allocations_per_node_are_negligible() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let env = Environment::new(&anatomy::load("synthetic-0").unwrap());
    let pool = thread_pool(2).unwrap();
    let count = |budget: u64| {
        let req = EvalRequest {
            design: Design::new([20.0, 20.0, 30.0]).unwrap(),
            budget,
            seed: 3,
            planner: PlannerSettings::default(),
            objective: Objective::Rvdsa,
        };
        let before = ALLOCATIONS.load(Ordering::Relaxed);
        let e = evaluate(
            &env,
            &RobotModel::default(),
            &req,
            &EvalOptions::default(),
            &pool,
            None,
        )
        .unwrap();
        (ALLOCATIONS.load(Ordering::Relaxed) - before, e)
    };
    let (a1, _) = count(20_000);
    let (a2, e2) = count(60_000);
    let nodes = 2 * 40_000;
    // Allocations are per run and per batch, not per node: the larger run may even allocate
    // a little less (its index merges fall differently), so the difference saturates at 0.
    let per_node = a2.saturating_sub(a1) as f64 / nodes as f64;
    let batches: f64 = e2
        .arms
        .iter()
        .map(|a| a.nodes_evaluated as f64 / 2000.0)
        .sum();
    println!("{a1} and {a2} allocations; {per_node:.4} per extra node; ~{batches:.0} batches");
    // A sample evaluates about five nodes on average, so one allocation per sample would show
    // as 0.2 per node; what remains is per batch (index rebuilds, rayon jobs), about 150 per
    // batch of ~2000 nodes.
    assert!(per_node < 0.1, "{per_node} allocations per evaluated node");
}

#[test]
fn kd_forest_queries() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    use dexopt_worker::forest::{ConfigForest, Neighbours, TipForest};
    let mut f3 = TipForest::new(128);
    let mut f8 = ConfigForest::new(128);
    let mut rng = dexopt_common::rng::Stream::new(&[5]);
    for b in 0..20u32 {
        let p3: Vec<(u32, [f64; 3])> = (0..1000)
            .map(|i| (b * 1000 + i, [rng.uniform(), rng.uniform(), rng.uniform()]))
            .collect();
        let p8: Vec<(u32, [f64; 8])> = p3
            .iter()
            .map(|(i, p)| (*i, [p[0], p[1], p[2], p[0], p[1], p[2], p[0], p[1]]))
            .collect();
        f3.insert(&p3);
        f8.insert(&p8);
    }
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    for _ in 0..1000 {
        std::hint::black_box(f3.nearest_one(&[0.5, 0.5, 0.5]));
    }
    let one = ALLOCATIONS.load(Ordering::Relaxed) - before;
    let qs: Vec<[f64; 8]> = (0..1000).map(|_| [rng.uniform(); 8]).collect();
    let mut out = vec![Neighbours::default(); qs.len()];
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    f8.nearest_n_batch(&qs, 32, &mut out);
    let batch = ALLOCATIONS.load(Ordering::Relaxed) - before;
    println!(
        "nearest_one: {one} allocations per 1000 queries ({} trees); nearest_n_batch: {batch} for 1000 queries ({} trees)",
        f3.tree_count(),
        f8.tree_count()
    );
    assert_eq!(one, 0);
    assert!(
        batch < 100,
        "{batch} allocations for 1000 neighbour queries"
    );
    // The planner's index: queries allocate nothing, insertions only per chunk of buckets.
    let mut g = dexopt_worker::growtree::GrowTree::<8>::new();
    let pts: Vec<(u32, [f64; 8])> = (0..20_000u32)
        .map(|i| (i, std::array::from_fn(|_| rng.uniform())))
        .collect();
    g.insert(&pts[..10_000]);
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    g.insert(&pts[10_000..]);
    let inserts = ALLOCATIONS.load(Ordering::Relaxed) - before;
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut n = Neighbours::default();
    for q in &qs {
        g.nearest_n(q, 32, &mut n);
        std::hint::black_box(g.count_better(q, n.items[10], 32));
    }
    let queries = ALLOCATIONS.load(Ordering::Relaxed) - before;
    println!("grown tree: {inserts} allocations for 10,000 insertions, {queries} for 1000 queries");
    assert_eq!(queries, 0);
    assert!(inserts < 20, "{inserts} allocations for 10,000 insertions");
}
