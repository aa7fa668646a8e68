//! What an evaluation reports.

use dexopt_common::coverage::cone_angle_deg;
use dexopt_common::icosphere::TRIANGLES;
use dexopt_common::robot::{Arm, Config};
use serde::{Deserialize, Serialize};

use crate::edge::EdgeStats;
use crate::roadmap::Roadmap;
use crate::span::Span;

/// Wall-clock seconds per planner phase.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PhaseTimes {
    /// Sampling, forward kinematics, Jacobians and steps.
    pub sampling_s: f64,
    /// Collision checks of node candidates.
    pub collision_s: f64,
    /// Neighbour queries.
    pub neighbours_s: f64,
    /// Local-path (edge) checks.
    pub edges_s: f64,
    /// Applying the batch, union-find, coverage and index rebuilds.
    pub bookkeeping_s: f64,
    pub total_s: f64,
    /// Work and span, when the run measured them ([`crate::planner::RunOptions::measure_span`]).
    #[serde(default, skip_serializing_if = "Span::is_unmeasured")]
    pub span: Span,
}

/// The score after a number of evaluated nodes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ConvergencePoint {
    pub budget: u64,
    pub rvdsa_sr: f64,
    pub voxel_coverage: f64,
    pub roadmap_nodes: u64,
}

/// A configuration that reaches a `(goal voxel, triangle)` cell, for auditing.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Witness {
    pub arm: Arm,
    /// Index in the source label volume.
    pub voxel: [u32; 3],
    pub triangle: u32,
    pub q: Config,
    /// End-effector tangent, scope frame.
    pub direction: [f64; 3],
}

/// One arm's result.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmResult {
    pub arm: Arm,
    /// Count-based RVDSA, steradians.
    pub rvdsa_sr: f64,
    /// Area-weighted RVDSA (exact triangle areas), steradians.
    pub rvdsa_area_sr: f64,
    pub cone_angle_deg: f64,
    /// Fraction of goal voxels reached from any direction.
    pub voxel_coverage: f64,
    pub reached_cells: u64,
    pub reached_voxels: u64,
    pub goal_voxels: usize,
    pub nodes_evaluated: u64,
    /// Collision-free nodes (the start node included).
    pub roadmap_nodes: u64,
    pub start_component_nodes: u64,
    pub components: u64,
    pub edges_checked: u64,
    pub edge_configurations_checked: u64,
    /// Nearest-neighbour queries in configuration space.
    pub neighbour_queries: u64,
    /// Cells reached by any collision-free node, connected to the start or not (an upper
    /// bound on `reached_cells`).
    pub sampled_cells: u64,
    /// The start configuration collides: the arm scores 0.
    pub start_collides: bool,
    pub timings: PhaseTimes,
    pub convergence: Vec<ConvergencePoint>,
    /// Per triangle, the fraction of goal voxels reached from it.
    pub triangle_coverage: Vec<f64>,
    pub memory_bytes: usize,
    #[serde(skip)]
    pub witnesses: Vec<Witness>,
}

impl ArmResult {
    pub(crate) fn empty(arm: Arm, goals: usize, start_collides: bool) -> Self {
        Self {
            arm,
            rvdsa_sr: 0.0,
            rvdsa_area_sr: 0.0,
            cone_angle_deg: 0.0,
            voxel_coverage: 0.0,
            reached_cells: 0,
            reached_voxels: 0,
            goal_voxels: goals,
            nodes_evaluated: 0,
            roadmap_nodes: 0,
            start_component_nodes: 0,
            components: 0,
            edges_checked: 0,
            edge_configurations_checked: 0,
            neighbour_queries: 0,
            sampled_cells: 0,
            start_collides,
            timings: PhaseTimes::default(),
            convergence: Vec::new(),
            triangle_coverage: vec![0.0; TRIANGLES],
            memory_bytes: 0,
            witnesses: Vec::new(),
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_roadmap(
        arm: Arm,
        r: &Roadmap,
        evaluated: u64,
        neighbour_queries: u64,
        sampled_cells: u64,
        edges: EdgeStats,
        timings: PhaseTimes,
        convergence: Vec<ConvergencePoint>,
        witnesses: Vec<Witness>,
        memory_bytes: usize,
    ) -> Self {
        let c = &r.coverage;
        let g = c.goals().max(1) as f64;
        let rvdsa = c.rvdsa();
        Self {
            arm,
            rvdsa_sr: rvdsa,
            rvdsa_area_sr: c.rvdsa_area(),
            cone_angle_deg: cone_angle_deg(rvdsa),
            voxel_coverage: c.voxel_fraction(),
            reached_cells: c.reached_cells(),
            reached_voxels: c.reached_voxels(),
            goal_voxels: c.goals(),
            nodes_evaluated: evaluated,
            roadmap_nodes: r.len() as u64,
            start_component_nodes: r.start_component_size() as u64,
            components: r.components() as u64,
            edges_checked: edges.edges,
            edge_configurations_checked: edges.configurations,
            neighbour_queries,
            sampled_cells,
            start_collides: false,
            timings,
            convergence,
            triangle_coverage: c.per_triangle().iter().map(|&n| n as f64 / g).collect(),
            memory_bytes,
            witnesses,
        }
    }
}
