//! `dexopt fk`.

use anyhow::Result;
use clap::Args;
use dexopt_common::error::parse_list;
use dexopt_common::kinematics::ArmKinematics;
use dexopt_common::robot::{Arm, Design, RobotModel};

#[derive(Args)]
pub struct FkArgs {
    /// left or right.
    #[arg(long)]
    arm: Arm,
    /// Design D1,D2,D3 in mm, each in [0, 50].
    #[arg(long, allow_hyphen_values = true)]
    design: String,
    /// Configuration Q1..Q6 (mm, rad, 1/mm, mm, rad, 1/mm); insertions and curvatures must be
    /// within their joint limits, rotations may be any angle.
    #[arg(long, allow_hyphen_values = true)]
    q: String,
    /// Also print the exposed centerline sampled every STEP mm.
    #[arg(long)]
    centerline: Option<f64>,
    /// Also print the Jacobian dx/dq (3 rows of 6).
    #[arg(long)]
    jacobian: bool,
    /// Robot file (TOML, see `dexopt optimize --help`); default: the SPEC's robot.
    #[arg(long)]
    robot: Option<std::path::PathBuf>,
}

pub fn run(a: FkArgs) -> Result<()> {
    let design = Design::parse(&a.design)?;
    let q = parse_list::<6>("configuration", &a.q)?;
    let robot = RobotModel::load_or_spec(a.robot.as_deref())?;
    let kin = ArmKinematics::new(&robot, a.arm, design);
    kin.limits.validate(&q)?;
    let ray = kin.tip_ray(&q);
    let mut out = serde_json::json!({ "tip": ray.tip, "tangent": ray.tangent });
    if let Some(step) = a.centerline {
        // (At most ~154,000 points along the robot's 153.5 mm; finer would only exhaust memory.)
        anyhow::ensure!(
            step.is_finite() && step >= 1e-3,
            "--centerline step must be at least 0.001 mm, got {step}"
        );
        let mut pts = Vec::new();
        kin.shape(&q).centerline(step, &mut pts);
        out["centerline"] = serde_json::to_value(&pts)?;
    }
    if a.jacobian {
        let j = kin.jacobian(&q);
        let rows: Vec<Vec<f64>> = (0..3)
            .map(|r| (0..6).map(|c| j[(r, c)]).collect())
            .collect();
        out["jacobian"] = serde_json::to_value(rows)?;
    }
    println!("{out}");
    Ok(())
}
