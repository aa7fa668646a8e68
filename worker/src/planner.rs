//! The batch-parallel, deterministic PRM of SPEC section 5 for one arm.
//!
//! Each batch of samples (`batch_size` of them once the roadmap holds [`RAMP_NODES`] nodes,
//! in proportion to the roadmap before: [`batch_len`]) runs in five phases:
//! 1. *sample* (parallel): each sample draws from its own stream keyed by `(seed, arm, s)`,
//!    `s` its global sample number (the samples of the earlier batches plus its index),
//!    and is either a uniformly random configuration or a goal-directed walk of up to
//!    `walk_length` damped-least-squares / self-motion steps from the roadmap node whose end
//!    effector is nearest the goal; every step is collision-checked, and joined to the previous
//!    one by a checked edge; the origin refresh then starts every walk from the node the
//!    sequential planner would (the earlier walks of the batch count), window by window
//!    (`refresh_origins`);
//! 2. *neighbours* and 3. *edges* (parallel, one task per new free node): its PRM* k nearest
//!    neighbours in the roadmap frozen at the batch start and among the batch's earlier nodes,
//!    then edges to them, skipping neighbours whose component is already joined (once the
//!    node is in the start component, only the few nodes outside it are sought among the k
//!    nearest, by a rank count instead of the full search: the same neighbours, in order);
//!    an edge to an earlier batch node whose component is unknown is deferred;
//!
//!    3b. *precheck* (parallel): of the deferred edges, those the apply may need are checked
//!    (`precheck_deferred`);
//! 4. *apply* (sequential, in sample order): nodes and unions, stopping at exactly the budget;
//! 5. *index*: the new nodes enter the goal table (during phase 3, on a task of its own: the
//!    apply's ids are known in advance; not in the run's last batch, as only the next
//!    batch's walks read it) and the configuration index, a kd-tree grown in place (during
//!    the next batch's phase 1, which does not read it).
//!
//! Nothing depends on the thread count, and a run with a larger budget applies the same events
//! in the same order past a smaller one's end, so scores never drop as the budget grows.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

use dexopt_common::collision::CollisionRule;
use dexopt_common::coverage::{Cell, NO_CELL};
use dexopt_common::environment::Environment;
use dexopt_common::kinematics::{ArmKinematics, ArmShape};
use dexopt_common::nullspace::{dls_step, null_space};
use dexopt_common::rng::Stream;
use dexopt_common::robot::Config;
use rayon::prelude::*;

use crate::edge::{EdgeChecker, EdgeStats};
use crate::forest::{MAX_K, Neighbours, sq_dist};
use crate::goals::NearestToGoals;
use crate::growtree::GrowTree;
use crate::result::{ArmResult, ConvergencePoint, PhaseTimes, Witness};
use crate::roadmap::{Roadmap, START};
use crate::settings::{PlannerSettings, Strategy};
use crate::span::SpanMeter;

const NONE: u32 = u32::MAX;

/// Marks a neighbour that is a node of the current batch (flat index of the batch's free
/// nodes) rather than a frozen roadmap node.
pub(crate) const BATCH: u32 = 1 << 31;

/// Neighbours found before the rest are sought only outside the start component, and the
/// most frozen nodes outside it for which that is done (docs/MODEL.md, "Neighbour search").
const NEIGHBOUR_PREFIX: usize = 1;
const OUTSIDE_MAX: usize = 256;

/// One evaluated configuration.
#[derive(Clone, Copy)]
struct Step {
    q: Config,
    shape: ArmShape,
    free: bool,
    cell: Cell,
    /// Joined to the walk's previous node (or its origin) by an accepted edge.
    linked: bool,
}

/// Where a walk starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Origin {
    /// A random sample.
    None,
    /// A node of the roadmap frozen at the batch start.
    Frozen(u32),
    /// Step `step` of an earlier walk of the same batch (see the origin refresh).
    Batch { slot: u32, step: u32 },
}

/// One sample's output, reused across batches (no allocation per sample).
struct Slot {
    origin: Origin,
    /// The goal voxel of a walk.
    goal: u32,
    /// The frozen roadmap's node nearest the goal: `(squared distance, id)`.
    frozen: (f64, u32),
    /// The sample's random stream just after its kind and goal were drawn (a walk that is
    /// re-run from a fresher origin replays the same draws).
    rng: Stream,
    /// The origin configuration a refreshed walk restarts from.
    restart: Option<(Config, ArmShape)>,
    /// Bumped whenever the walk is re-run (its steps change).
    version: u32,
    /// For an origin in an earlier walk of the batch: that walk's version when it was chosen.
    origin_version: u32,
    /// Whether the origin is known to be in the start component.
    origin_in_start: bool,
    /// Node ids of the steps, filled when the batch is applied.
    ids: Vec<u32>,
    steps: Vec<Step>,
    collide_ns: u64,
    edge_ns: u64,
    total_ns: u64,
    edges: EdgeStats,
}

/// Edges accepted for one new node.
#[derive(Clone, Copy)]
struct Accepted {
    len: usize,
    ids: [u32; MAX_K],
    /// Bit `i` set: `ids[i]` is an earlier node of the batch whose component the frozen
    /// roadmap cannot tell, and its edge was not checked with the others: it matters only if
    /// the two nodes are not yet connected when the apply reaches it (see [`precheck_deferred`]).
    deferred: u64,
    /// Deferred edges checked before the apply, and those of them that are free.
    checked: u64,
    passed: u64,
    edges: EdgeStats,
    /// Time in the neighbour query, and in the whole task.
    neighbour_ns: u64,
    total_ns: u64,
}

impl Default for Accepted {
    fn default() -> Self {
        Self {
            len: 0,
            ids: [NONE; MAX_K],
            deferred: 0,
            checked: 0,
            passed: 0,
            edges: EdgeStats::default(),
            neighbour_ns: 0,
            total_ns: 0,
        }
    }
}

/// The chordal embedding of a configuration for the neighbour index.
#[inline]
pub fn embed(q: &Config, w_rot: f64, w_k: f64) -> [f64; 8] {
    embed_with(q, libm::sincos(q[1]), libm::sincos(q[4]), w_rot, w_k)
}

/// [`embed`] from the rotations' sines and cosines that the configuration's shape has
/// already computed (its arcs' `sin_phi`, `cos_phi`: `common::trig::sincos`, which has
/// `libm::sincos`'s bits, of the same angles).
#[inline]
pub fn embed_shape(q: &Config, shape: &ArmShape, w_rot: f64, w_k: f64) -> [f64; 8] {
    let (a, c) = (&shape.arc_a, &shape.arc_c);
    let e = embed_with(
        q,
        (a.sin_phi, a.cos_phi),
        (c.sin_phi, c.cos_phi),
        w_rot,
        w_k,
    );
    debug_assert_eq!(e.map(f64::to_bits), embed(q, w_rot, w_k).map(f64::to_bits));
    e
}

#[inline]
fn embed_with(
    q: &Config,
    (s2, c2): (f64, f64),
    (s5, c5): (f64, f64),
    w_rot: f64,
    w_k: f64,
) -> [f64; 8] {
    [
        q[0],
        w_rot * c2,
        w_rot * s2,
        w_k * q[2],
        q[3],
        w_rot * c5,
        w_rot * s5,
        w_k * q[5],
    ]
}

/// Roadmap nodes at which a batch reaches its full `batch_size` ([`batch_len`]).
pub const RAMP_NODES: u64 = 1 << 13;

/// The fewest samples of a batch (unless `batch_size` is smaller).
pub const BATCH_MIN: usize = 4;

/// The samples of a batch that starts on a roadmap of `nodes` nodes, for the `batch_size`
/// setting `cap`: in proportion to the roadmap until it holds [`RAMP_NODES`] nodes (`cap *
/// nodes / RAMP_NODES`, rounded up), at least [`BATCH_MIN`], then `cap`.
///
/// The batched planner is the sequential one (`batches_reproduce_the_sequential_planner`),
/// so the schedule moves no result but the work counters (edges, edge configurations and
/// neighbour queries); what it changes is the work. (Not so without the origin refresh,
/// whose walks see only the frozen roadmap: such runs keep full batches throughout.) A
/// batch checks the edges of its new nodes against the roadmap frozen at its start, and the
/// sequential planner skips those whose ends an earlier node of the batch has already joined:
/// the larger the batch against the roadmap, the more such spare edges (and walks run again,
/// and deferred edges prechecked). A run of 1e3 nodes per arm, one or two batches of 256
/// samples from a one-node roadmap, checked 2.3-2.7 times the sequential planner's edge
/// configurations (synthetic-0, -1 and -4; docs/MODEL.md, "Session 39"). The schedule
/// depends on the roadmap and the setting alone, never on the thread count.
pub fn batch_len(cap: usize, nodes: usize) -> usize {
    let grown = (cap as u64 * nodes as u64).div_ceil(RAMP_NODES);
    (grown.min(cap as u64) as usize).max(BATCH_MIN.min(cap))
}

/// PRM* neighbour count `ceil(e (1 + 1/6) ln(n + 1))`.
pub fn prm_star_k(n: usize, cap: usize) -> usize {
    let k = (std::f64::consts::E * (1.0 + 1.0 / 6.0) * libm::log(n as f64 + 1.0)).ceil() as usize;
    k.clamp(1, cap)
}

/// Options of one arm's run that are not part of the planner settings.
pub struct RunOptions<'a> {
    pub budget: u64,
    pub seed: u64,
    /// Budgets at which to record the score (ascending; those above the budget are ignored).
    pub checkpoints: Vec<u64>,
    pub witnesses: bool,
    /// Called after every batch with `(evaluated, budget)`.
    pub progress: Option<&'a (dyn Fn(u64, u64) + Sync)>,
    /// Checked before every batch: once set, the run stops early and its result is partial
    /// (the caller discards it).
    pub cancel: Option<&'a std::sync::atomic::AtomicBool>,
    /// Every neighbour query finds all `k` nearest, without the start-component shortcut:
    /// the reference that tests hold the shortcut to (the same results, more slowly).
    pub exhaustive_neighbours: bool,
    /// Every edge to an earlier node of the batch is checked with the node's other edges,
    /// none deferred to phase 3b: the reference that tests hold the deferral to (the same
    /// results, with more edges checked).
    pub eager_batch_edges: bool,
    /// The origin refresh runs a batch's walks as one window, whatever the roadmap's size:
    /// the reference that tests hold the windows to (the same results, with more walks run
    /// again).
    pub single_refresh_window: bool,
    /// Every batch holds `batch_size` samples, however small the roadmap, instead of
    /// [`batch_len`]'s schedule: the reference that tests hold the schedule to (the same
    /// results, with more edges checked).
    pub fixed_batches: bool,
    /// Measure the run's work and span ([`crate::span`], reported in
    /// [`PhaseTimes::span`](crate::result::PhaseTimes)): a few more clock reads per task,
    /// meaningful on one thread. Changes no result.
    pub measure_span: bool,
}

impl RunOptions<'_> {
    /// A plain run: no checkpoints, witnesses, progress, cancellation or test references.
    pub fn new(budget: u64, seed: u64) -> Self {
        Self {
            budget,
            seed,
            checkpoints: Vec::new(),
            witnesses: false,
            progress: None,
            cancel: None,
            exhaustive_neighbours: false,
            eager_batch_edges: false,
            single_refresh_window: false,
            fixed_batches: false,
            measure_span: false,
        }
    }
}

/// Runs the planner for one arm on the current rayon pool.
pub fn run_arm(
    env: &Environment,
    kin: &ArmKinematics,
    settings: &PlannerSettings,
    opts: &RunOptions<'_>,
) -> ArmResult {
    let t_start = Instant::now();
    let rule = CollisionRule {
        tip_contact: settings.tip_contact,
    };
    let grid = &env.clearance;
    let arm = kin.arm;
    let goals = env.goal_count();
    let q0 = [0.0; 6];
    let s0 = kin.shape(&q0);
    let start_collides = grid.collides(&s0, &rule);
    if start_collides || goals == 0 {
        // Nothing is sampled: no node counts as evaluated (throughput figures stay honest).
        return ArmResult::empty(arm, goals, start_collides);
    }
    let edge = EdgeChecker::new(kin, grid, settings.edge_resolution);
    let cx = WalkContext {
        env,
        kin,
        settings,
        rule: &rule,
        edge: &edge,
    };
    let batch = settings.batch_size as usize;
    let walk = settings.walk_length as usize;
    let mut roadmap = Roadmap::new(goals, 0, opts.witnesses);
    roadmap.add(q0, s0.tip.into(), env.cell_of(&s0));
    let mut config_index = GrowTree::<8>::new();
    let goal_points: Vec<[f64; 3]> = env.goals.iter().map(|g| [g.x, g.y, g.z]).collect();
    let mut nearest = NearestToGoals::new(&goal_points);
    config_index.insert(&[(START, embed(&q0, settings.w_rot, settings.w_k))]);
    nearest.insert(START, &s0.tip.into());

    // A batch never needs more samples than the budget has candidates left (each sample is
    // at least one), so a budget below the batch size holds fewer slots.
    let slot_count = (batch as u64).min(opts.budget) as usize;
    let mut slot_store: Vec<Slot> = (0..slot_count)
        .map(|_| Slot {
            origin: Origin::None,
            goal: 0,
            frozen: (f64::INFINITY, NONE),
            rng: Stream::new(&[0]),
            restart: None,
            version: 0,
            origin_version: 0,
            origin_in_start: false,
            ids: Vec::with_capacity(walk),
            steps: Vec::with_capacity(walk),
            collide_ns: 0,
            edge_ns: 0,
            total_ns: 0,
            edges: EdgeStats::default(),
        })
        .collect();
    let max_new = slot_count * walk;
    let mut free_index: Vec<(u32, u32)> = Vec::with_capacity(max_new);
    let mut refresh = RefreshScratch {
        tips: Vec::with_capacity(max_new),
        changed_tips: Vec::with_capacity(max_new),
        ..RefreshScratch::default()
    };
    let mut queried: Vec<bool> = Vec::with_capacity(max_new);
    let mut free_base: Vec<u32> = Vec::with_capacity(max_new);
    let mut slot_base: Vec<u32> = Vec::with_capacity(slot_count);
    let mut precheck = PrecheckScratch::default();
    let mut free_emb: Vec<[f64; 8]> = Vec::with_capacity(max_new);
    let mut free_in_start: Vec<bool> = Vec::with_capacity(max_new);
    let mut accepted: Vec<Accepted> = vec![Accepted::default(); max_new];
    // A batch's new nodes, inserted into `config_index` during the next batch's sampling.
    let mut new8: Vec<(u32, [f64; 8])> = Vec::with_capacity(max_new);
    let mut outside: Vec<(u32, [f64; 8])> = Vec::new();
    let mut batch_out: Vec<u32> = Vec::with_capacity(max_new);
    // A batch's free nodes as `(id, tip)`, for the goal table.
    let mut goal_items: Vec<(u32, [f64; 3])> = Vec::with_capacity(max_new);

    let checkpoints: Vec<u64> = opts
        .checkpoints
        .iter()
        .copied()
        .filter(|&c| c >= 1 && c <= opts.budget)
        .collect();
    let mut next_cp = 0usize;
    let mut convergence = Vec::with_capacity(checkpoints.len());
    let mut times = PhaseTimes::default();
    let mut meter = SpanMeter::new(opts.measure_span);
    let mut edge_stats = EdgeStats::default();
    let mut evaluated: u64 = 0;
    let mut neighbour_queries: u64 = 0;
    // Samples of the batches before this one (all applied: only the last batch is cut).
    let mut samples_before: u64 = 0;

    while evaluated < opts.budget {
        if opts
            .cancel
            .is_some_and(|c| c.load(std::sync::atomic::Ordering::Relaxed))
        {
            break;
        }
        // The last batch runs only the samples the budget can still take: sample `i`
        // depends on the earlier samples of its batch alone (its origin, its batch
        // neighbours), so the first ones come out as in the full batch, and the work (and
        // the work counters) of samples the apply would cut off is not spent.
        // Without the origin refresh a walk starts from a node of the frozen roadmap only, so
        // where the batches end moves results: those runs keep their full batches.
        let this_batch = if opts.fixed_batches || !settings.refresh_origins {
            batch
        } else {
            batch_len(batch, roadmap.len())
        };
        let active = (this_batch as u64).min(opts.budget - evaluated) as usize;
        let slots = &mut slot_store[..active];
        let refresh_on = settings.refresh_origins && this_batch > 1;
        let first_end = if refresh_on && !opts.single_refresh_window {
            window_end(0, roadmap.len(), 0, active)
        } else {
            active
        };
        // Phase 1: samples and walks against the frozen roadmap.
        let t1 = Instant::now();
        let index_ns = meter.region(|tasks| {
            let cx = &cx;
            let roadmap = &roadmap;
            let nearest = &nearest;
            let (config_index, new8) = (&mut config_index, &new8);
            // The previous batch's nodes join the configuration index while this batch
            // samples: nothing in this phase reads it, and the insertion is serial (it was a
            // tree build in most batches, the largest serial step, until session 29). One
            // task inserts, the other threads sample, and the inserter joins them when done.
            let ((build_ns, build_span_ns), ()) = rayon::join(
                || {
                    let t = Instant::now();
                    let span = config_index.insert(new8);
                    (t.elapsed().as_nanos() as u64, span)
                },
                || {
                    // Single-sample leaves: a walk costs up to hundreds of times a random
                    // sample, and rayon's default leaves (up to a quarter of the batch on two
                    // threads) left one thread idle while the other finished a leaf of long
                    // walks (docs/MODEL.md).
                    slots
                        .par_iter_mut()
                        .with_max_len(1)
                        .enumerate()
                        .for_each(|(i, slot)| {
                            // Keyed by the global sample number, so runs with different batch
                            // sizes (or schedules) draw the same samples.
                            let key = samples_before + i as u64;
                            let rng = Stream::new(&[opts.seed, arm.index(), key]);
                            sample(cx, roadmap, nearest, rng, slot, i < first_end);
                            tasks.report(slot.total_ns);
                        });
                },
            );
            // A large build splits over tasks itself: its critical path, not its wall time.
            tasks.report(build_span_ns);
            build_ns
        });
        let run = if refresh_on {
            let remaining = opts.budget - evaluated;
            refresh_origins(
                &cx,
                &roadmap,
                slots,
                first_end,
                remaining,
                &mut refresh,
                &mut meter,
            )
        } else {
            active
        };
        let phase1 = t1.elapsed().as_secs_f64();
        let (mut c_ns, mut e_ns, mut all_ns) = (0u64, 0u64, 0u64);
        for s in slots.iter() {
            c_ns += s.collide_ns;
            e_ns += s.edge_ns;
            all_ns += s.total_ns;
            edge_stats.edges += s.edges.edges;
            edge_stats.configurations += s.edges.configurations;
        }
        // The walks are final now, so the apply's cut is known: the samples past the one
        // whose steps reach the budget are never applied, and no earlier sample reads them
        // (neighbours, deferred edges and origins look only at earlier samples). Their
        // neighbours and edges are not computed (a small saving, docs/MODEL.md "Session
        // 34"). A batch whose steps reach the budget is the run's last.
        let (needed, last_batch) = {
            let (remaining, mut steps) = (opts.budget - evaluated, 0u64);
            slots
                .iter()
                .position(|s| {
                    steps += s.steps.len() as u64;
                    steps >= remaining
                })
                .map_or((slots.len(), false), |i| (i + 1, true))
        };
        // The refresh stops once its final walks reach the budget: the cut is among them.
        debug_assert!(needed <= run);
        debug_assert!(
            slots[..needed]
                .iter()
                .all(|s| matches!(s.origin, Origin::None) || !s.steps.is_empty()),
            "a walk before the cut was not run"
        );
        let slots = &mut slots[..needed];
        // The phase's wall time, shared out in proportion to the busy time of each kind.
        let all = (all_ns + index_ns).max(1) as f64;
        times.collision_s += phase1 * c_ns as f64 / all;
        times.edges_s += phase1 * e_ns as f64 / all;
        times.sampling_s += phase1 * (all_ns - c_ns - e_ns) as f64 / all;
        times.bookkeeping_s += phase1 * index_ns as f64 / all;

        // Phases 2 and 3: neighbours and edges of every new free node. One parallel region
        // for both: on this scale (a batch takes a few milliseconds) every region costs tens of
        // microseconds of hand-over between threads, measured in docs/MODEL.md.
        let t3 = Instant::now();
        free_index.clear();
        queried.clear();
        free_base.clear();
        slot_base.clear();
        let start_root = roadmap.find_frozen(START);
        // The frozen nodes outside the start component: last batch's list, less those that
        // joined it, plus last batch's new nodes that did not.
        outside.retain(|&(id, _)| roadmap.find_frozen(id) != start_root);
        outside.extend(
            new8.iter()
                .filter(|&&(id, _)| roadmap.find_frozen(id) != start_root),
        );
        for si in 0..slots.len() {
            let in_start = match slots[si].origin {
                Origin::None => false,
                Origin::Frozen(id) => roadmap.find_frozen(id) == start_root,
                Origin::Batch { slot, step } => {
                    let o = &slots[slot as usize];
                    o.origin_in_start && o.steps[..=step as usize].iter().all(|s| s.linked)
                }
            };
            slots[si].origin_in_start = in_start;
        }
        for (si, slot) in slots.iter().enumerate() {
            // Walk steps joined link by link to an origin in the start component are in the
            // start component already; their neighbours could only merge other components,
            // which the other samples' connections do. They skip the query (docs/MODEL.md).
            let in_start = slot.origin_in_start && !settings.connect_linked_walks;
            let mut chain = true;
            let base = free_index.len() as u32;
            slot_base.push(base);
            for (j, st) in slot.steps.iter().enumerate() {
                chain &= st.linked;
                if st.free {
                    free_index.push((si as u32, j as u32));
                    queried.push(!(in_start && chain));
                    free_base.push(base);
                }
            }
        }
        // Every free node of the batch, for connections to earlier samples of the same batch.
        free_emb.clear();
        free_in_start.clear();
        for &(si, j) in &free_index {
            let slot = &slots[si as usize];
            let st = &slot.steps[j as usize];
            free_emb.push(embed_shape(&st.q, &st.shape, settings.w_rot, settings.w_k));
            free_in_start
                .push(slot.origin_in_start && slot.steps[..=j as usize].iter().all(|s| s.linked));
        }
        // The batch's free nodes outside the start component, ascending.
        batch_out.clear();
        batch_out.extend(
            free_in_start
                .iter()
                .enumerate()
                .filter(|&(_, &s)| !s)
                .map(|(m, _)| m as u32),
        );
        neighbour_queries += queried.iter().filter(|&&q| q).count() as u64;
        let longest_node = AtomicU64::new(0);
        let measure_span = opts.measure_span;
        let goals_ns = {
            let roadmap = &roadmap;
            let slots = &slots;
            let free_index = &free_index;
            let queried = &queried;
            let free_base = &free_base;
            let config_index = &config_index;
            let free_emb = &free_emb;
            let free_in_start = &free_in_start;
            let eager_batch_edges = opts.eager_batch_edges;
            let outside = (!opts.exhaustive_neighbours && outside.len() <= OUTSIDE_MAX)
                .then_some(&outside[..]);
            let batch_out = &batch_out;
            // The goal table takes this batch's free nodes while the edges are checked: the
            // apply gives them the next ids in this order (checked there), the edges never
            // read the table, and the next batch's walks do. So the run's last batch (the
            // only one whose nodes the apply may cut off) does not update it.
            let base_id = roadmap.len() as u32;
            let nearest = &mut nearest;
            let goal_items = &mut goal_items;
            let longest_node = &longest_node;
            // Small leaves for the same reason: a few nodes query and check edges, most return
            // at once.
            let mut edges = || {
                accepted[..free_index.len()]
                    .par_iter_mut()
                    .with_max_len(4)
                    .enumerate()
                    .for_each(|(n, acc)| {
                        let (si, j) = free_index[n];
                        let slot = &slots[si as usize];
                        let st = &slot.steps[j as usize];
                        *acc = Accepted::default();
                        if !queried[n] {
                            return;
                        }
                        let t = Instant::now();
                        // PRM* `k` of the roadmap as the sequential planner has it at this sample:
                        // the frozen nodes and the earlier samples' free nodes.
                        let k = prm_star_k(
                            roadmap.len() + free_base[n] as usize,
                            settings.max_neighbours as usize,
                        );
                        let me = &free_emb[n];
                        // The earlier samples' free nodes are candidates too (the slots' nodes
                        // are contiguous, so these are the ones before this slot's).
                        let earlier = &free_emb[..free_base[n] as usize];
                        let offer_earlier = |cands: &mut Neighbours, k: usize| {
                            for (m, e) in earlier.iter().enumerate() {
                                // (Most are farther than the k-th: skip the call.)
                                let d = sq_dist(e, me);
                                if d <= cands.worst(k) {
                                    cands.offer(k, (d, BATCH | m as u32));
                                }
                            }
                        };
                        // The k nearest are visited in order, and once the node has joined
                        // the start component only those outside it can matter: so first only
                        // a prefix (docs/MODEL.md, "Neighbour search").
                        let prefix = if outside.is_some() {
                            k.min(NEIGHBOUR_PREFIX)
                        } else {
                            k
                        };
                        let mut cands = Neighbours::default();
                        config_index.nearest_n(me, prefix, &mut cands);
                        offer_earlier(&mut cands, prefix);
                        let mut nb_ns = t.elapsed().as_nanos() as u64;
                        // Roots of the components the node has joined.
                        let mut joined = ([NONE; MAX_K + 1], 0usize);
                        // A walk step linked all the way back to its origin is in its component.
                        if slot.steps[..=j as usize].iter().all(|s| s.linked) {
                            let root = match slot.origin {
                                Origin::Frozen(id) => Some(roadmap.find_frozen(id)),
                                Origin::Batch { .. } if slot.origin_in_start => Some(start_root),
                                _ => None,
                            };
                            if let Some(r) = root {
                                joined.0[0] = r;
                                joined.1 = 1;
                            }
                        }
                        let consider = |nb: u32,
                                        (joined, nj): &mut ([u32; MAX_K + 1], usize),
                                        acc: &mut Accepted| {
                            let root = if nb & BATCH == 0 {
                                roadmap.find_frozen(nb)
                            } else if free_in_start[(nb & !BATCH) as usize] {
                                start_root
                            } else {
                                nb
                            };
                            // Most candidates are already joined: their shapes are never needed.
                            if joined[..*nj].contains(&root) {
                                return;
                            }
                            // A batch node whose component is unknown here is its own root:
                            // joining it suppresses no other candidate, so its edge can wait
                            // for the apply, which knows whether it still matters.
                            if root == nb && nb & BATCH != 0 && !eager_batch_edges {
                                acc.deferred |= 1 << acc.len;
                                acc.ids[acc.len] = nb;
                                acc.len += 1;
                                return;
                            }
                            let (qn, sn) = if nb & BATCH == 0 {
                                let qn = roadmap.q[nb as usize];
                                (qn, kin.shape(&qn))
                            } else {
                                let (sm, km) = free_index[(nb & !BATCH) as usize];
                                let o = &slots[sm as usize].steps[km as usize];
                                (o.q, o.shape)
                            };
                            if edge.check(
                                kin,
                                grid,
                                &rule,
                                &st.q,
                                &st.shape,
                                &qn,
                                &sn,
                                &mut acc.edges,
                            ) {
                                acc.ids[acc.len] = nb;
                                acc.len += 1;
                                joined[*nj] = root;
                                *nj += 1;
                            }
                        };
                        for &(_, nb) in cands.as_slice() {
                            consider(nb, &mut joined, acc);
                        }
                        if prefix < k && cands.len == prefix {
                            match outside {
                                Some(outside) if joined.0[..joined.1].contains(&start_root) => {
                                    // The rest of the k nearest that lie outside the start
                                    // component, in order: those of the outsiders past the
                                    // prefix that fewer than k candidates beat.
                                    let t = Instant::now();
                                    let last = cands.items[prefix - 1];
                                    let room = k - prefix;
                                    let ms = batch_out
                                        .partition_point(|&m| (m as usize) < earlier.len());
                                    let keys = outside
                                        .iter()
                                        .map(|(id, e)| (sq_dist(e, me), *id))
                                        .chain(batch_out[..ms].iter().map(|&m| {
                                            (sq_dist(&free_emb[m as usize], me), BATCH | m)
                                        }))
                                        .filter(|&key| Neighbours::better(last, key));
                                    let mut rest = LazyAscending::new(keys, room);
                                    nb_ns += t.elapsed().as_nanos() as u64;
                                    loop {
                                        // (The selection is neighbour-search time too.)
                                        let t = Instant::now();
                                        let Some(key) = rest.next() else {
                                            break;
                                        };
                                        let mut better = config_index.count_better(me, key, k);
                                        for (m, e) in earlier.iter().enumerate() {
                                            if better >= k {
                                                break;
                                            }
                                            let c = (sq_dist(e, me), BATCH | m as u32);
                                            better += usize::from(Neighbours::better(c, key));
                                        }
                                        nb_ns += t.elapsed().as_nanos() as u64;
                                        if better >= k {
                                            break;
                                        }
                                        consider(key.1, &mut joined, acc);
                                    }
                                }
                                _ => {
                                    let t = Instant::now();
                                    config_index.nearest_n(me, k, &mut cands);
                                    offer_earlier(&mut cands, k);
                                    nb_ns += t.elapsed().as_nanos() as u64;
                                    for &(_, nb) in &cands.as_slice()[prefix..] {
                                        consider(nb, &mut joined, acc);
                                    }
                                }
                            }
                        }
                        acc.neighbour_ns = nb_ns;
                        acc.total_ns = t.elapsed().as_nanos() as u64;
                        if measure_span {
                            longest_node.fetch_max(acc.total_ns, Ordering::Relaxed);
                        }
                    })
            };
            meter.region(|tasks| {
                // The goal table's subtrees are tasks of this region too.
                let goal_update = || {
                    let t = Instant::now();
                    goal_items.clear();
                    goal_items.extend(free_index.iter().enumerate().map(|(n, &(si, j))| {
                        let tip = slots[si as usize].steps[j as usize].shape.tip;
                        (base_id + n as u32, tip.into())
                    }));
                    nearest.insert_all(goal_items, tasks);
                    t.elapsed().as_nanos() as u64
                };
                // Only the next batch's walks read the table: the last batch leaves it as it
                // is (a 1e3-node run is two batches, and this was half the table's work).
                let goals_ns = if last_batch {
                    edges();
                    0
                } else {
                    rayon::join(goal_update, edges).0
                };
                tasks.report(longest_node.load(Ordering::Relaxed));
                goals_ns
            })
        };
        let (mut nb_ns, mut all_ns) = (0u64, 0u64);
        for acc in &accepted[..free_index.len()] {
            edge_stats.edges += acc.edges.edges;
            edge_stats.configurations += acc.edges.configurations;
            nb_ns += acc.neighbour_ns;
            all_ns += acc.total_ns;
        }
        let phase3 = t3.elapsed().as_secs_f64();
        let busy = (all_ns + goals_ns).max(1) as f64;
        times.neighbours_s += phase3 * nb_ns as f64 / busy;
        times.edges_s += phase3 * (all_ns - nb_ns) as f64 / busy;
        times.bookkeeping_s += phase3 * goals_ns as f64 / busy;

        // Phase 3b: the deferred edges to earlier batch nodes that may still matter.
        let t3b = Instant::now();
        let deferred = DeferredInputs {
            roadmap: &roadmap,
            slots,
            slot_base: &slot_base,
            free_index: &free_index,
            start_root,
            remaining: opts.budget - evaluated,
        };
        let pre = precheck_deferred(&cx, &deferred, &mut accepted, &mut precheck, &mut meter);
        edge_stats.edges += pre.edges;
        edge_stats.configurations += pre.configurations;
        times.edges_s += t3b.elapsed().as_secs_f64();

        // Phase 4: apply in sample order, stopping at exactly the budget.
        let t4 = Instant::now();
        new8.clear();
        let base_id = roadmap.len();
        let mut n = 0usize;
        for slot in slots.iter_mut() {
            slot.ids.clear();
        }
        'apply: for si in 0..slots.len() {
            let (before, rest) = slots.split_at_mut(si);
            let slot = &mut rest[0];
            let mut prev = match slot.origin {
                Origin::None => NONE,
                Origin::Frozen(id) => id,
                Origin::Batch { slot, step } => before[slot as usize].ids[step as usize],
            };
            // The sequential planner skips the neighbour queries of a walk's linked steps when
            // its origin is in the start component *at this sample*; the batch decided on the
            // frozen roadmap, so an origin that joined the start earlier in the batch had its
            // steps queried. Their neighbour edges are dropped here, as the sequential planner
            // never made them (an origin in the start when frozen stays in it).
            let drop_linked = !settings.connect_linked_walks
                && !slot.origin_in_start
                && prev != NONE
                && roadmap.in_start(prev);
            let mut chain = true;
            for st in &slot.steps {
                if evaluated == opts.budget {
                    break 'apply;
                }
                evaluated += 1;
                slot.ids.push(NONE);
                chain &= st.linked;
                if st.free {
                    let id = roadmap.add(st.q, st.shape.tip.into(), st.cell);
                    // The id the goal table was given for this node in phase 3.
                    debug_assert_eq!(id as usize, base_id + n);
                    *slot.ids.last_mut().unwrap() = id;
                    if st.linked && prev != NONE {
                        roadmap.union(id, prev);
                    }
                    let acc = &accepted[n];
                    let nbs = if drop_linked && chain {
                        &[][..]
                    } else {
                        &acc.ids[..acc.len]
                    };
                    for (i, &nb) in nbs.iter().enumerate() {
                        let other = if nb & BATCH == 0 {
                            nb
                        } else {
                            let (sm, km) = free_index[(nb & !BATCH) as usize];
                            before[sm as usize].ids[km as usize]
                        };
                        if acc.deferred >> i & 1 == 1 {
                            // Already connected, the edge would change nothing (`union` of one
                            // component is a no-op); otherwise its verdict decides as it would
                            // have. Phase 3b checked every edge that can reach this line.
                            if roadmap.connected(id, other) {
                                continue;
                            }
                            let pass = if acc.checked >> i & 1 == 1 {
                                acc.passed >> i & 1 == 1
                            } else {
                                debug_assert!(false, "a deferred edge was not prechecked");
                                let (sm, km) = free_index[(nb & !BATCH) as usize];
                                let o = &before[sm as usize].steps[km as usize];
                                edge.check(
                                    kin,
                                    grid,
                                    &rule,
                                    &st.q,
                                    &st.shape,
                                    &o.q,
                                    &o.shape,
                                    &mut edge_stats,
                                )
                            };
                            if !pass {
                                continue;
                            }
                        }
                        roadmap.union(id, other);
                    }
                    new8.push((id, free_emb[n]));
                    n += 1;
                    prev = id;
                }
                while next_cp < checkpoints.len() && evaluated >= checkpoints[next_cp] {
                    convergence.push(ConvergencePoint {
                        budget: checkpoints[next_cp],
                        rvdsa_sr: roadmap.coverage.rvdsa(),
                        voxel_coverage: roadmap.coverage.voxel_fraction(),
                        roadmap_nodes: roadmap.len() as u64,
                    });
                    next_cp += 1;
                }
            }
        }
        times.bookkeeping_s += t4.elapsed().as_secs_f64();
        meter.batch();
        samples_before += active as u64;
        if let Some(p) = opts.progress {
            p(evaluated, opts.budget);
        }
    }
    times.total_s = t_start.elapsed().as_secs_f64();
    times.span = meter.finish(times.total_s);

    let witnesses = roadmap
        .witnesses()
        .map(|w| {
            w.into_iter()
                .map(|(c, node)| {
                    let g = c as usize / dexopt_common::icosphere::TRIANGLES;
                    let q = roadmap.q[node as usize];
                    let sh = kin.shape(&q);
                    Witness {
                        arm,
                        voxel: env.goal_voxels[g],
                        triangle: c % dexopt_common::icosphere::TRIANGLES as u32,
                        q,
                        direction: sh.tangent.into(),
                    }
                })
                .collect()
        })
        .unwrap_or_default();
    let memory = roadmap.heap_bytes() + config_index.heap_bytes() + nearest.heap_bytes();
    // Upper bound: the cells of every collision-free node, connected or not.
    let mut sampled = dexopt_common::coverage::Coverage::new(goals);
    for &c in &roadmap.cell {
        if c != NO_CELL {
            sampled.mark(c);
        }
    }
    ArmResult::from_roadmap(
        arm,
        &roadmap,
        evaluated,
        neighbour_queries,
        sampled.reached_cells(),
        edge_stats,
        times,
        convergence,
        witnesses,
        memory,
    )
}

/// The `room` smallest of a set of keys, in ascending order, selected as they are consumed.
///
/// The outsiders past a node's nearest neighbour are tested in ascending order only until the
/// first whose rank reaches `k`, usually after one or two, so sorting all of them (up to
/// `k - 1` kept of a few hundred offered) is wasted: the keys are buffered unsorted and each
/// step takes the smallest left. The order and the cut at `room` are those of a sorted list of
/// the `room` smallest ([`Neighbours::offer`]), keys being distinct (their ids are). More keys
/// than the buffer holds are cut to that list first.
struct LazyAscending {
    keys: [(f64, u32); LAZY_KEYS],
    len: usize,
    /// Keys still to yield (at most `room`).
    left: usize,
}

/// Keys [`LazyAscending`] selects from without sorting.
const LAZY_KEYS: usize = 256;
const _: () = assert!(MAX_K <= LAZY_KEYS);

impl LazyAscending {
    fn new(keys: impl Iterator<Item = (f64, u32)> + Clone, room: usize) -> Self {
        let mut lazy = Self {
            keys: [(0.0, 0u32); LAZY_KEYS],
            len: 0,
            left: room,
        };
        for key in keys.clone() {
            if lazy.len == LAZY_KEYS {
                let mut list = Neighbours::default();
                for key in keys {
                    list.offer(room, key);
                }
                // The `room` smallest, which the selection below yields in order.
                let kept = list.as_slice();
                lazy.keys[..kept.len()].copy_from_slice(kept);
                lazy.len = kept.len();
                return lazy;
            }
            lazy.keys[lazy.len] = key;
            lazy.len += 1;
        }
        lazy
    }

    fn next(&mut self) -> Option<(f64, u32)> {
        if self.len == 0 || self.left == 0 {
            return None;
        }
        let keys = &mut self.keys[..self.len];
        let mut best = 0;
        for i in 1..keys.len() {
            if Neighbours::better(keys[i], keys[best]) {
                best = i;
            }
        }
        let key = keys[best];
        self.len -= 1;
        self.keys[best] = self.keys[self.len];
        self.left -= 1;
        Some(key)
    }
}

/// What [`precheck_deferred`] reads of the batch.
struct DeferredInputs<'a> {
    roadmap: &'a Roadmap,
    slots: &'a [Slot],
    slot_base: &'a [u32],
    free_index: &'a [(u32, u32)],
    start_root: u32,
    /// Samples the apply takes before the budget is spent.
    remaining: u64,
}

/// Phase 3b: checks, in parallel, the deferred edges to earlier nodes of the batch that the
/// apply may need, and records their verdicts in `accepted`.
///
/// The apply unions a deferred edge only if its two nodes are not connected when it gets
/// there. A pass in sample order replays the apply on a union-find of the batch's nodes and
/// the frozen roadmap's components with only the unions it knows to happen (links, edges
/// checked in phase 3, deferred edges found free), unknown edges counted as failing: its
/// partition is at every point a refinement of the apply's, so a deferred edge whose two ends
/// it has connected is certainly redundant and is never checked. Each node's first open
/// (unknown, not provably redundant) edge is checked, in parallel over nodes, and the pass
/// runs again with the new verdicts, which can only prove more edges redundant; the last of
/// [`PRECHECK_ROUNDS`] rounds checks every edge still open. So every edge the apply can need
/// has a verdict, and the union-find evolves exactly as if every edge had been checked in
/// phase 3.
///
/// A walk's steps linked to an origin that is in the start component when the apply reaches
/// the walk have their neighbour edges dropped there: where the pass cannot tell whether that
/// happens, it takes none of their edges' unions (so its partition stays a refinement either
/// way) but has their open edges checked; where it knows, it skips them.
fn precheck_deferred(
    cx: &WalkContext<'_>,
    input: &DeferredInputs<'_>,
    accepted: &mut [Accepted],
    scratch: &mut PrecheckScratch,
    meter: &mut SpanMeter,
) -> EdgeStats {
    let DeferredInputs {
        roadmap,
        slots,
        slot_base,
        free_index,
        start_root,
        remaining,
    } = *input;
    let (kin, grid, rule, edge) = (cx.kin, &cx.env.clearance, cx.rule, cx.edge);
    let connect_linked = cx.settings.connect_linked_walks;
    let mut stats = EdgeStats::default();
    if accepted[..free_index.len()].iter().all(|a| a.deferred == 0) {
        return stats;
    }
    let PrecheckScratch {
        sets,
        todo,
        verdicts,
    } = scratch;
    // Element `free_index.len()` stands for the start component.
    let start = free_index.len() as u32;
    for round in 0..PRECHECK_ROUNDS {
        let last = round + 1 == PRECHECK_ROUNDS;
        sets.reset(free_index.len() + 1);
        sets.frozen.insert(start_root, start);
        todo.clear();
        let mut left = remaining;
        'pass: for (si, slot) in slots.iter().enumerate() {
            let origin = match slot.origin {
                Origin::None => None,
                Origin::Frozen(id) => Some(sets.frozen_element(roadmap.find_frozen(id))),
                Origin::Batch { slot: so, step } => Some(slot_base[so as usize] + step),
            };
            // As the apply decides `drop_linked`, when it reaches this walk.
            let may_drop = !connect_linked && !slot.origin_in_start && origin.is_some();
            let drops = may_drop && origin.is_some_and(|o| sets.same(o, start));
            let mut prev = origin;
            let mut chain = true;
            for (j, st) in slot.steps.iter().enumerate() {
                if left == 0 {
                    break 'pass;
                }
                left -= 1;
                chain &= st.linked;
                if !st.free {
                    continue;
                }
                // A walk's steps before its last are free, so step `j` has this flat index.
                let n = slot_base[si] + j as u32;
                debug_assert_eq!(free_index[n as usize], (si as u32, j as u32));
                if st.linked
                    && let Some(p) = prev
                {
                    sets.union(n, p);
                }
                prev = Some(n);
                let dropped = may_drop && chain;
                if dropped && drops {
                    continue;
                }
                let acc = &accepted[n as usize];
                let mut open = 0u64;
                for (i, &nb) in acc.ids[..acc.len].iter().enumerate() {
                    let other = if nb & BATCH != 0 {
                        nb & !BATCH
                    } else {
                        sets.frozen_element(roadmap.find_frozen(nb))
                    };
                    if acc.deferred >> i & 1 == 0 {
                        if !dropped {
                            sets.union(n, other);
                        }
                    } else if sets.same(n, other) {
                        // Certainly redundant.
                    } else if acc.checked >> i & 1 == 1 {
                        if acc.passed >> i & 1 == 1 && !dropped {
                            sets.union(n, other);
                        }
                    } else if last || open == 0 {
                        // Unknown: counted as failing, which keeps the partition a refinement.
                        // One new verdict per node and round but in the last: the next pass
                        // may prove this node's other edges redundant. (Its later known
                        // edges still take their unions here.)
                        open |= 1 << i;
                    }
                }
                if open != 0 {
                    todo.push((n, open));
                }
            }
        }
        if todo.is_empty() {
            break;
        }
        let acc_ro = &*accepted;
        let check_node = |&(n, open): &(u32, u64)| {
            let acc = &acc_ro[n as usize];
            let (sx, jx) = free_index[n as usize];
            let x = &slots[sx as usize].steps[jx as usize];
            let mut passed = 0u64;
            let mut es = EdgeStats::default();
            for (i, &nb) in acc.ids[..acc.len].iter().enumerate() {
                if open >> i & 1 == 0 {
                    continue;
                }
                let (sy, jy) = free_index[(nb & !BATCH) as usize];
                let y = &slots[sy as usize].steps[jy as usize];
                if edge.check(kin, grid, rule, &x.q, &x.shape, &y.q, &y.shape, &mut es) {
                    passed |= 1 << i;
                }
            }
            (open, passed, es)
        };
        // A parallel region costs more than it saves on a few edges (their verdicts do not
        // depend on where they are checked).
        if todo.len() < PRECHECK_PARALLEL_MIN {
            verdicts.clear();
            verdicts.extend(todo.iter().map(check_node));
        } else {
            meter.region(|tasks| {
                todo.par_iter()
                    .with_max_len(1)
                    .map(|x| tasks.time(|| check_node(x)))
                    .collect_into_vec(verdicts);
            });
        }
        for (&(n, _), &(checked, passed, es)) in todo.iter().zip(verdicts.iter()) {
            let acc = &mut accepted[n as usize];
            acc.checked |= checked;
            acc.passed |= passed;
            stats.edges += es.edges;
            stats.configurations += es.configurations;
        }
    }
    stats
}

/// Passes of [`precheck_deferred`]; the last checks every edge still open.
const PRECHECK_ROUNDS: usize = 8;

/// Fewer nodes to check than this are checked on the calling thread.
const PRECHECK_PARALLEL_MIN: usize = 4;

/// Buffers of [`precheck_deferred`], kept across batches.
#[derive(Default)]
struct PrecheckScratch {
    sets: PrecheckSets,
    /// Nodes with deferred edges to check, and which (bits of their `ids`).
    todo: Vec<(u32, u64)>,
    /// Each such node's masks of the edges checked in the round and of those found free,
    /// and its edge counters.
    verdicts: Vec<(u64, u64, EdgeStats)>,
}

/// The union-find of [`precheck_deferred`]'s pass: the batch's free nodes (by flat index),
/// the start component, then the other frozen components as they are met.
#[derive(Default)]
struct PrecheckSets {
    parent: Vec<u32>,
    /// The element of each frozen component's root.
    frozen: std::collections::HashMap<u32, u32>,
}

impl PrecheckSets {
    fn reset(&mut self, n: usize) {
        self.parent.clear();
        self.parent.extend(0..n as u32);
        self.frozen.clear();
    }

    fn frozen_element(&mut self, root: u32) -> u32 {
        let next = self.parent.len() as u32;
        let e = *self.frozen.entry(root).or_insert(next);
        if e == next {
            self.parent.push(next);
        }
        e
    }

    /// The root, splitting the path on the way.
    fn find(&mut self, mut x: u32) -> u32 {
        while self.parent[x as usize] != x {
            let p = self.parent[x as usize];
            self.parent[x as usize] = self.parent[p as usize];
            x = p;
        }
        x
    }

    fn same(&mut self, a: u32, b: u32) -> bool {
        self.find(a) == self.find(b)
    }

    fn union(&mut self, a: u32, b: u32) {
        let (ra, rb) = (self.find(a), self.find(b));
        if ra != rb {
            // The smaller root wins: any rule does, this one is deterministic.
            let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
            self.parent[hi as usize] = lo;
        }
    }
}

/// What every sample and walk of one arm's run reads.
#[derive(Clone, Copy)]
struct WalkContext<'a> {
    env: &'a Environment,
    kin: &'a ArmKinematics,
    settings: &'a PlannerSettings,
    rule: &'a CollisionRule,
    edge: &'a EdgeChecker,
}

/// Phase 1 for one sample: a random configuration, or a walk from the frozen roadmap's node
/// nearest a random goal voxel.
fn sample(
    cx: &WalkContext<'_>,
    roadmap: &Roadmap,
    nearest: &NearestToGoals,
    mut rng: Stream,
    slot: &mut Slot,
    walk_now: bool,
) {
    let WalkContext {
        env,
        kin,
        settings,
        rule,
        ..
    } = *cx;
    let t0 = Instant::now();
    slot.steps.clear();
    slot.origin = Origin::None;
    slot.restart = None;
    slot.version = 0;
    slot.origin_version = 0;
    slot.collide_ns = 0;
    slot.edge_ns = 0;
    slot.total_ns = 0;
    slot.edges = EdgeStats::default();
    let random = match settings.strategy {
        Strategy::RandomOnly => true,
        Strategy::JacobianOnly => false,
        Strategy::Combined => rng.uniform() < settings.random_fraction,
    };
    if random {
        let q = kin.limits.sample(&mut rng);
        let shape = kin.shape(&q);
        let t = Instant::now();
        let free = !env.clearance.collides(&shape, rule);
        slot.collide_ns += t.elapsed().as_nanos() as u64;
        let cell = if free { env.cell_of(&shape) } else { NO_CELL };
        slot.steps.push(Step {
            q,
            shape,
            free,
            cell,
            linked: false,
        });
        slot.total_ns += t0.elapsed().as_nanos() as u64;
        return;
    }
    slot.goal = rng.below(env.goal_count() as u64) as u32;
    slot.frozen = nearest
        .nearest(slot.goal as usize)
        .expect("the roadmap holds the start node");
    slot.origin = Origin::Frozen(slot.frozen.1);
    slot.rng = rng;
    if walk_now {
        let q = roadmap.q[slot.frozen.1 as usize];
        let shape = kin.shape(&q);
        walk(cx, q, shape, slot);
    }
    slot.total_ns += t0.elapsed().as_nanos() as u64;
}

/// The origin refresh: every walk should start where the sequential planner would start it,
/// from the node nearest its goal among the frozen roadmap *and the nodes of the earlier
/// samples of the batch*. The first walks ran from frozen nodes; each pass (in parallel)
/// re-decides every walk's origin against the current steps of the earlier walks and re-runs
/// the walks whose origin changed or whose origin walk was itself re-run. Walks before the
/// first change are final, and each pass makes at least the first non-final walk final (its
/// inputs, the earlier walks, no longer change), so at most one pass per walk reaches the
/// fixed point: the sequential planner's choice of origins. The passes are run to that point
/// (in practice a handful: they stop at the first pass that changes nothing). Until session 7
/// they stopped after 8, which cut short a few early batches of every run (the roadmap is then
/// small and walks chain through each other) and a third of the batches of 2048 samples, at
/// a cost of up to 5% of the score (docs/MODEL.md, "Batches"). The fallback after the loop (a
/// walk whose origin walk changed under it restarts from its frozen origin, in sample order)
/// is kept as a guard that every reference is valid.
///
/// The walks are refreshed window by window ([`window_end`]): the walks of the first window
/// ran in phase 1; those of each later window first run from their origin against the
/// earlier, final windows, and the window is then refreshed to its fixed point. On a small
/// roadmap most walks start from an earlier walk of the batch, and refreshing the first batch
/// of a run as one window ran every walk 3.6 times (synthetic-0, 1e3 nodes; docs/MODEL.md,
/// "Session 36"). `first_end` is where the first window ends (its walks ran in phase 1).
/// Once the final windows' steps reach `remaining`, the budget left, the later windows are
/// not run: the apply stops before them, and no earlier sample reads them. Returns how many
/// slots are final: the walks after them have no steps.
fn refresh_origins(
    cx: &WalkContext<'_>,
    roadmap: &Roadmap,
    slots: &mut [Slot],
    first_end: usize,
    remaining: u64,
    scratch: &mut RefreshScratch,
    meter: &mut SpanMeter,
) -> usize {
    let (mut done, mut end) = (0, first_end);
    loop {
        refresh_window(cx, roadmap, &mut slots[..end], done, scratch, meter);
        let steps: u64 = slots[..end].iter().map(|s| s.steps.len() as u64).sum();
        if end == slots.len() || steps >= remaining {
            return end;
        }
        let free: usize = slots[..end]
            .iter()
            .map(|s| s.steps.iter().filter(|st| st.free).count())
            .sum();
        (done, end) = (end, window_end(end, roadmap.len(), free, slots.len()));
    }
}

/// Where the window that starts at sample `start` of a batch of `len` ends. Its walks are
/// run together (their origins refreshed to the fixed point) before the next window's first
/// run, whose origins then already see them. A window holds as many samples as there are
/// roadmap nodes before it (`frozen` plus the batch's `batch_free` earlier free steps), at
/// least [`WINDOW_MIN`] and at least as many as the windows before it (so a batch has
/// `log2(len / WINDOW_MIN) + 1` windows at most, even where nearly every sample collides): a
/// walk's origin lies in its own window (and the walk is run again) about as often as the
/// window's nodes are a large share of all nodes, which in a batch on a small roadmap (the
/// first one has one node) is almost always, and the re-runs chain. Once the frozen roadmap
/// holds as many nodes as the batch has samples, a batch is one window. The windows change no
/// result (the fixed point does not depend on the order it is reached in) and do not depend
/// on the thread count, only on the roadmap, the batch's walks and its length.
fn window_end(start: usize, frozen: usize, batch_free: usize, len: usize) -> usize {
    let size = (frozen + batch_free).max(start).max(WINDOW_MIN);
    (start + size).min(len)
}

const WINDOW_MIN: usize = 8;

/// The origin refresh of `slots`, whose first `done` walks are final: those of the window
/// not yet run are run from their origin against the earlier windows, then every walk of the
/// window is refreshed to the fixed point.
fn refresh_window(
    cx: &WalkContext<'_>,
    roadmap: &Roadmap,
    slots: &mut [Slot],
    done: usize,
    scratch: &mut RefreshScratch,
    meter: &mut SpanMeter,
) {
    let WalkContext { env, kin, .. } = *cx;
    let stale = |slots: &[Slot], i: usize| match slots[i].origin {
        Origin::Batch { slot: j, .. } => slots[j as usize].version != slots[i].origin_version,
        _ => false,
    };
    let RefreshScratch {
        tips,
        changed_tips,
        best,
        rerun,
        decision,
    } = scratch;
    best.clear();
    best.resize(slots.len(), (f64::INFINITY, FROZEN_POSITION));
    rerun.clear();
    rerun.resize(slots.len(), false);
    decision.clear();
    decision.resize(slots.len(), None);
    for pass in 0..=slots.len() {
        collect_batch_tips(slots, tips, |_| true);
        let first = pass == 0;
        // By x, for the range scan below (ties in any order: the scan takes a minimum).
        tips.sort_unstable_by(|a, b| a.2[0].total_cmp(&b.2[0]));
        if !first {
            collect_batch_tips(slots, changed_tips, |j| rerun[j]);
            changed_tips.sort_unstable_by(|a, b| a.2[0].total_cmp(&b.2[0]));
        }
        {
            let slots = &*slots;
            let (tips, changed_tips, rerun) = (&*tips, &*changed_tips, &*rerun);
            // A walk's origin is the lexicographic minimum of `(squared distance, position)`
            // over its frozen node (position 0) and the earlier walks' free steps (positions
            // in sample order): exactly the first nearest in a scan in that order. After the
            // first pass only the walks re-run since the last one have new steps, so a walk
            // whose last best is not among them compares that best with their steps alone;
            // the others scan everything again.
            meter.region(|tasks| {
                decision
                    .par_iter_mut()
                    .zip(best.par_iter_mut())
                    .enumerate()
                    .for_each(|(i, (r, best))| {
                        tasks.time(|| {
                            *r = None;
                            let slot = &slots[i];
                            if i < done || matches!(slot.origin, Origin::None) {
                                return;
                            }
                            let g = env.goals[slot.goal as usize];
                            let from_rerun =
                                best.1 != FROZEN_POSITION && rerun[(best.1 >> 32) as usize - 1];
                            let (mut bd, mut bp, scan) = if first || from_rerun {
                                (slot.frozen.0, FROZEN_POSITION, tips)
                            } else {
                                (best.0, best.1, changed_tips)
                            };
                            // The tips are sorted by x, and a tip whose x offset alone
                            // squares to more than `bd` is farther (its distance is that
                            // square plus non-negative terms, and rounded addition is
                            // monotone): only the x range around the goal can win. The
                            // minimum does not depend on the scan order.
                            let dx2 = |t: &[f64; 3]| (t[0] - g.x) * (t[0] - g.x);
                            let lo = scan.partition_point(|(_, _, t)| t[0] < g.x && dx2(t) > bd);
                            let hi = scan.partition_point(|(_, _, t)| t[0] <= g.x || dx2(t) <= bd);
                            for &(sj, k, t) in &scan[lo..hi] {
                                if sj as usize >= i {
                                    continue;
                                }
                                let d = (t[0] - g.x) * (t[0] - g.x)
                                    + (t[1] - g.y) * (t[1] - g.y)
                                    + (t[2] - g.z) * (t[2] - g.z);
                                let pos = position(sj, k);
                                if d < bd || (d == bd && pos < bp) {
                                    bd = d;
                                    bp = pos;
                                }
                            }
                            *best = (bd, bp);
                            let choice = if bp == FROZEN_POSITION {
                                Origin::Frozen(slot.frozen.1)
                            } else {
                                Origin::Batch {
                                    slot: (bp >> 32) as u32 - 1,
                                    step: bp as u32,
                                }
                            };
                            // A walk of the window not run yet has no steps (every run has one).
                            if choice != slot.origin || stale(slots, i) || slot.steps.is_empty() {
                                *r = Some(choice);
                            }
                        })
                    });
            });
        }
        rerun.fill(false);
        let mut changed = 0usize;
        for i in 0..slots.len() {
            if let Some(o) = decision[i] {
                changed += 1;
                // An origin in a walk that is re-run in this pass is decided again next pass.
                if let Origin::Batch { slot: j, .. } = o
                    && decision[j as usize].is_some()
                {
                    decision[i] = None;
                    continue;
                }
                restart_from(roadmap, kin, slots, i, o);
                rerun[i] = true;
            }
        }
        if changed == 0 {
            return;
        }
        rerun_walks(cx, slots, meter);
    }
    // Out of passes: walks whose origin walk changed since restart from their frozen origin
    // (in sample order, so a reset propagates to the walks that started from it).
    let mut reset = false;
    for i in 0..slots.len() {
        if stale(slots, i) {
            let o = Origin::Frozen(slots[i].frozen.1);
            restart_from(roadmap, kin, slots, i, o);
            reset = true;
        }
    }
    if reset {
        rerun_walks(cx, slots, meter);
    }
}

/// The frozen node's place in the refresh's scan order (before every step of the batch).
const FROZEN_POSITION: u64 = 0;

/// Step `k` of walk `sj` in the refresh's scan order.
#[inline]
fn position(sj: u32, k: u32) -> u64 {
    ((u64::from(sj) + 1) << 32) | u64::from(k)
}

/// Scratch of the origin refresh, kept across batches (no allocation per batch).
#[derive(Default)]
struct RefreshScratch {
    /// The free steps of every walk, in sample order.
    tips: Vec<(u32, u32, [f64; 3])>,
    /// Those of the walks re-run in the last pass.
    changed_tips: Vec<(u32, u32, [f64; 3])>,
    /// Each walk's best origin of the last pass: `(squared distance, position)`.
    best: Vec<(f64, u64)>,
    /// Whether each walk was re-run in the last pass.
    rerun: Vec<bool>,
    /// Each walk's new origin, if it changes.
    decision: Vec<Option<Origin>>,
}

/// Points walk `i` at a new origin, to be re-run.
fn restart_from(roadmap: &Roadmap, kin: &ArmKinematics, slots: &mut [Slot], i: usize, o: Origin) {
    let (q, shape, version) = match o {
        Origin::Batch { slot: j, step: k } => {
            let st = &slots[j as usize].steps[k as usize];
            (st.q, st.shape, slots[j as usize].version)
        }
        Origin::Frozen(id) => {
            let q = roadmap.q[id as usize];
            (q, kin.shape(&q), 0)
        }
        Origin::None => unreachable!("random samples have no origin"),
    };
    let slot = &mut slots[i];
    slot.origin = o;
    slot.origin_version = version;
    slot.version += 1;
    slot.restart = Some((q, shape));
}

/// Re-runs, in parallel, the walks given a new origin.
fn rerun_walks(cx: &WalkContext<'_>, slots: &mut [Slot], meter: &mut SpanMeter) {
    meter.region(|tasks| {
        slots.par_iter_mut().with_max_len(1).for_each(|slot| {
            if let Some((q, shape)) = slot.restart.take() {
                let t0 = Instant::now();
                slot.steps.clear();
                walk(cx, q, shape, slot);
                let ns = t0.elapsed().as_nanos() as u64;
                slot.total_ns += ns;
                tasks.report(ns);
            }
        });
    });
}

/// The free steps of the batch, the candidate walk origins of the refresh.
fn collect_batch_tips(
    slots: &[Slot],
    out: &mut Vec<(u32, u32, [f64; 3])>,
    take: impl Fn(usize) -> bool,
) {
    out.clear();
    for (si, slot) in slots.iter().enumerate().filter(|(si, _)| take(*si)) {
        for (k, st) in slot.steps.iter().enumerate() {
            if st.free {
                out.push((si as u32, k as u32, st.shape.tip.into()));
            }
        }
    }
}

/// A goal-directed walk from `(q, shape)` towards the slot's goal, drawing from a copy of the
/// slot's stream.
fn walk(cx: &WalkContext<'_>, mut q: Config, mut shape: ArmShape, slot: &mut Slot) {
    let WalkContext {
        env,
        kin,
        settings,
        rule,
        edge,
    } = *cx;
    let grid = &env.clearance;
    let g = slot.goal;
    let goal = env.goals[g as usize];
    let mut rng = slot.rng.clone();
    let mut coeffs = [0.0f64; 6];
    for _ in 0..settings.walk_length {
        let jac = ArmKinematics::jacobian_at(&shape);
        let dq = if env.goal_at(&shape.tip) == Some(g) {
            let ns = null_space(&jac);
            if ns.dim == 0 {
                [0.0; 6]
            } else {
                rng.unit_vector(&mut coeffs[..ns.dim]);
                let v = ns.combine(&coeffs[..ns.dim]);
                v.map(|x| x * settings.alpha_null)
            }
        } else {
            dls_step(&jac, &(goal - shape.tip), settings.damping).map(|x| x * settings.alpha_ik)
        };
        let mut qn = q;
        for i in 0..6 {
            qn[i] += dq[i];
        }
        kin.limits.clamp(&mut qn);
        let sn = kin.shape(&qn);
        let t = Instant::now();
        let collides = grid.collides(&sn, rule);
        slot.collide_ns += t.elapsed().as_nanos() as u64;
        if collides {
            slot.steps.push(Step {
                q: qn,
                shape: sn,
                free: false,
                cell: NO_CELL,
                linked: false,
            });
            break;
        }
        let te = Instant::now();
        let linked = edge.check(kin, grid, rule, &q, &shape, &qn, &sn, &mut slot.edges);
        slot.edge_ns += te.elapsed().as_nanos() as u64;
        slot.steps.push(Step {
            q: qn,
            shape: sn,
            free: true,
            cell: env.cell_of(&sn),
            linked,
        });
        if !linked {
            break;
        }
        q = qn;
        shape = sn;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The oracle: a sorted list of the `room` smallest keys, as the edges phase kept it.
    fn sorted(keys: &[(f64, u32)], room: usize) -> Vec<(f64, u32)> {
        let mut list = Neighbours::default();
        for &key in keys {
            list.offer(room, key);
        }
        list.as_slice().to_vec()
    }

    #[test]
    fn lazy_selection_yields_the_sorted_list() {
        let seed = 91u64;
        let mut rng = Stream::new(&[seed]);
        for trial in 0..400 {
            // Buffered and (past LAZY_KEYS) fallback sizes, coarse distances for ties.
            let n = match trial % 4 {
                0 => rng.below(8) as usize,
                1 => rng.below(LAZY_KEYS as u64 + 1) as usize,
                2 => LAZY_KEYS + 1 + rng.below(300) as usize,
                _ => LAZY_KEYS,
            };
            let keys: Vec<(f64, u32)> = (0..n as u32)
                .map(|id| (rng.below(50) as f64 * 0.25, 3 * id + 7))
                .collect();
            let room = 1 + rng.below(MAX_K as u64) as usize;
            let mut lazy = LazyAscending::new(keys.iter().copied(), room);
            let mut got = Vec::new();
            while let Some(key) = lazy.next() {
                got.push(key);
            }
            assert_eq!(
                got,
                sorted(&keys, room),
                "seed {seed} trial {trial}: n {n} room {room}"
            );
        }
    }

    #[test]
    fn embedding_from_the_shape_has_the_bits_of_embed() {
        use dexopt_common::robot::{Arm, Design, RobotModel};
        let seed = 92u64;
        let mut rng = Stream::new(&[seed]);
        let model = RobotModel::default();
        let design = Design::new([20.0, 30.0, 40.0]).unwrap();
        for arm in [Arm::Left, Arm::Right] {
            let kin = ArmKinematics::new(&model, arm, design);
            for _ in 0..2000 {
                let q = kin.limits.sample(&mut rng);
                let s = kin.shape(&q);
                assert_eq!(
                    embed_shape(&q, &s, 3.0, 5.0).map(f64::to_bits),
                    embed(&q, 3.0, 5.0).map(f64::to_bits),
                    "seed {seed}: q {q:?}"
                );
            }
        }
    }
}
