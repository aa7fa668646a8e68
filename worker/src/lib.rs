//! The dexopt evaluator: the deterministic parallel PRM that scores one design on one anatomy
//! (SPEC sections 4-5), and the benchmark tables behind `dexopt bench`.

pub mod bench;
