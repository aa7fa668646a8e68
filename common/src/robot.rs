//! The bimanual dexterous-sheaths robot (SPEC section 1): designs, arms, joint limits.

use std::f64::consts::{PI, TAU};
use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result};

/// Lower bound of every design parameter, mm.
pub const DESIGN_MIN: f64 = 0.0;
/// Upper bound of every design parameter, mm.
pub const DESIGN_MAX: f64 = 50.0;

/// A geometric design `d = (d1, d2, d3)`, shared by both arms, validated to `[0, 50]^3`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Design {
    /// Outer-pair bending section length, mm.
    pub d1: f64,
    /// Outer-pair straight section length, mm.
    pub d2: f64,
    /// Inner-pair length, mm.
    pub d3: f64,
}

impl Design {
    /// A validated design: every value finite and within `[0, 50]`.
    pub fn new(d: [f64; 3]) -> Result<Self> {
        for (i, &v) in d.iter().enumerate() {
            if !v.is_finite() {
                return Err(ModelError::NotFinite {
                    what: "design",
                    index: i + 1,
                    value: v,
                });
            }
            if !(DESIGN_MIN..=DESIGN_MAX).contains(&v) {
                return Err(ModelError::DesignOutOfRange {
                    index: i + 1,
                    value: v,
                    min: DESIGN_MIN,
                    max: DESIGN_MAX,
                });
            }
        }
        // `+ 0.0` turns -0 into 0: the same design must have one identity (its bits are
        // hashed into evaluation keys and stored).
        Ok(Self {
            d1: d[0] + 0.0,
            d2: d[1] + 0.0,
            d3: d[2] + 0.0,
        })
    }

    /// Parses `D1,D2,D3`.
    pub fn parse(text: &str) -> Result<Self> {
        Self::new(crate::error::parse_list::<3>("design", text)?)
    }

    pub fn to_array(self) -> [f64; 3] {
        [self.d1, self.d2, self.d3]
    }
}

impl fmt::Display for Design {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({:.3}, {:.3}, {:.3})", self.d1, self.d2, self.d3)
    }
}

/// Which arm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arm {
    Left,
    Right,
}

impl Arm {
    pub const BOTH: [Arm; 2] = [Arm::Left, Arm::Right];

    pub fn as_str(self) -> &'static str {
        match self {
            Arm::Left => "left",
            Arm::Right => "right",
        }
    }

    /// A stable small integer (used to key random streams).
    pub fn index(self) -> u64 {
        match self {
            Arm::Left => 0,
            Arm::Right => 1,
        }
    }
}

impl fmt::Display for Arm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for Arm {
    type Err = ModelError;
    fn from_str(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "left" | "l" => Ok(Arm::Left),
            "right" | "r" => Ok(Arm::Right),
            _ => Err(ModelError::UnknownArm(s.to_string())),
        }
    }
}

/// The physical parameters of one arm. Defaults are SPEC section 1; all are settings.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArmParams {
    /// Outer-pair curvature limit `k1`, 1/mm.
    pub outer_curvature_max: f64,
    /// Inner-pair curvature limit `k2`, 1/mm.
    pub inner_curvature_max: f64,
    /// Outer tube radius, mm (segments A and B).
    pub outer_radius: f64,
    /// Inner tube radius, mm (segment C).
    pub inner_radius: f64,
    /// Working-channel centre on the scope face, scope frame (x, y), mm.
    pub channel: [f64; 2],
}

impl ArmParams {
    /// The SPEC defaults for an arm.
    pub fn default_for(arm: Arm) -> Self {
        match arm {
            Arm::Left => Self {
                outer_curvature_max: 0.0758,
                inner_curvature_max: 0.1033,
                outer_radius: 3.298 / 2.0,
                inner_radius: 2.420 / 2.0,
                channel: [-3.5, 0.0],
            },
            Arm::Right => Self {
                outer_curvature_max: 0.0880,
                inner_curvature_max: 0.1225,
                outer_radius: 2.841 / 2.0,
                inner_radius: 2.041 / 2.0,
                channel: [3.5, 0.0],
            },
        }
    }
}

/// The whole robot model: both arms plus the shared insertion range.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotModel {
    pub left: ArmParams,
    pub right: ArmParams,
    /// Outer-pair insertion range `[0, insertion_max]`; `r1 = insertion_max - q1`. SPEC: 28 mm.
    pub insertion_max: f64,
}

impl Default for RobotModel {
    fn default() -> Self {
        Self {
            left: ArmParams::default_for(Arm::Left),
            right: ArmParams::default_for(Arm::Right),
            insertion_max: 28.0,
        }
    }
}

/// The most curvature accepted, 1/mm (a bending radius below 1 mm is no tube).
pub const MAX_CURVATURE: f64 = 1.0;
/// The largest tube radius accepted, mm (a colonoscope's working channel is a few mm).
pub const MAX_TUBE_RADIUS: f64 = 10.0;
/// The farthest working-channel centre from the scope axis accepted, mm.
pub const MAX_CHANNEL_OFFSET: f64 = 50.0;
/// The longest insertion range accepted, mm.
pub const MAX_INSERTION: f64 = 500.0;

impl ArmParams {
    /// Checks one arm's parameters; the message names the field.
    pub fn validate(&self, arm: Arm) -> std::result::Result<(), String> {
        let within = |name: &str, v: f64, max: f64| {
            if v.is_finite() && v > 0.0 && v <= max {
                Ok(())
            } else {
                Err(format!("{arm}.{name} = {v} must be in (0, {max}]"))
            }
        };
        within(
            "outer_curvature_max",
            self.outer_curvature_max,
            MAX_CURVATURE,
        )?;
        within(
            "inner_curvature_max",
            self.inner_curvature_max,
            MAX_CURVATURE,
        )?;
        within("outer_radius", self.outer_radius, MAX_TUBE_RADIUS)?;
        within("inner_radius", self.inner_radius, MAX_TUBE_RADIUS)?;
        if self.inner_radius > self.outer_radius {
            return Err(format!(
                "{arm}.inner_radius = {} exceeds {arm}.outer_radius = {}: the inner tube runs \
                 inside the outer one",
                self.inner_radius, self.outer_radius
            ));
        }
        // A bending radius below the tube's own radius folds the tube into itself (the SPEC's
        // tubes have k r = 0.125).
        for (name, k, r) in [
            ("outer", self.outer_curvature_max, self.outer_radius),
            ("inner", self.inner_curvature_max, self.inner_radius),
        ] {
            if k * r >= 1.0 {
                return Err(format!(
                    "{arm}.{name}_curvature_max x {arm}.{name}_radius = {} must be below 1: \
                     the bending radius would be smaller than the tube's",
                    k * r
                ));
            }
        }
        let [x, y] = self.channel;
        if !(x.is_finite() && y.is_finite()) || x.hypot(y) > MAX_CHANNEL_OFFSET {
            return Err(format!(
                "{arm}.channel = [{x}, {y}] must lie within {MAX_CHANNEL_OFFSET} mm of the \
                 scope axis"
            ));
        }
        Ok(())
    }
}

/// A robot file (`--robot FILE.toml`): any of the model's values; the rest keep the SPEC
/// defaults, arm by arm.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RobotFile {
    insertion_max: Option<f64>,
    left: Option<ArmFile>,
    right: Option<ArmFile>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArmFile {
    outer_curvature_max: Option<f64>,
    inner_curvature_max: Option<f64>,
    outer_radius: Option<f64>,
    inner_radius: Option<f64>,
    channel: Option<[f64; 2]>,
}

impl ArmFile {
    fn apply(self, p: &mut ArmParams) {
        let set = |to: &mut f64, v: Option<f64>| {
            if let Some(v) = v {
                *to = v;
            }
        };
        set(&mut p.outer_curvature_max, self.outer_curvature_max);
        set(&mut p.inner_curvature_max, self.inner_curvature_max);
        set(&mut p.outer_radius, self.outer_radius);
        set(&mut p.inner_radius, self.inner_radius);
        if let Some(c) = self.channel {
            p.channel = c;
        }
    }
}

impl RobotModel {
    /// Whether this is the SPEC's robot (stored run settings leave that one out, so runs made
    /// before the robot was a setting keep their identity).
    pub fn is_default(&self) -> bool {
        *self == Self::default()
    }

    /// Checks every value; the message names the field.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.left.validate(Arm::Left)?;
        self.right.validate(Arm::Right)?;
        let (l, r) = (&self.left, &self.right);
        let apart = (l.channel[0] - r.channel[0]).hypot(l.channel[1] - r.channel[1]);
        if apart < l.outer_radius + r.outer_radius {
            return Err(format!(
                "the channels are {apart} mm apart, closer than the outer tubes' radii sum to \
                 ({} mm): the arms would overlap at the scope face",
                l.outer_radius + r.outer_radius
            ));
        }
        let m = self.insertion_max;
        if !(m.is_finite() && m > 0.0 && m <= MAX_INSERTION) {
            return Err(format!(
                "insertion_max = {m} must be in (0, {MAX_INSERTION}] mm"
            ));
        }
        Ok(())
    }

    /// Parses a robot file (TOML: `insertion_max`, and `[left]` / `[right]` tables with
    /// `outer_curvature_max`, `inner_curvature_max`, `outer_radius`, `inner_radius`,
    /// `channel = [x, y]`; lengths in mm, curvatures in 1/mm); what it leaves out keeps the
    /// SPEC default.
    pub fn from_toml(text: &str) -> std::result::Result<Self, String> {
        let f: RobotFile = toml::from_str(text).map_err(|e| {
            e.to_string()
                .split_whitespace()
                .collect::<Vec<_>>()
                .join(" ")
        })?;
        let mut m = Self::default();
        if let Some(v) = f.insertion_max {
            m.insertion_max = v;
        }
        if let Some(a) = f.left {
            a.apply(&mut m.left);
        }
        if let Some(a) = f.right {
            a.apply(&mut m.right);
        }
        m.validate()?;
        Ok(m)
    }

    /// The robot of an optional robot file (a CLI's `--robot`), else the SPEC's.
    pub fn load_or_spec(path: Option<&std::path::Path>) -> Result<Self> {
        path.map_or_else(|| Ok(Self::default()), Self::load)
    }

    /// Reads a robot file (see [`Self::from_toml`]).
    pub fn load(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::io(path, e))?;
        Self::from_toml(&text).map_err(|reason| ModelError::RobotFile {
            path: path.to_path_buf(),
            reason,
        })
    }

    /// The largest tube radius of either arm.
    pub fn max_tube_radius(&self) -> f64 {
        [self.left, self.right]
            .iter()
            .map(|a| a.outer_radius.max(a.inner_radius))
            .fold(0.0, f64::max)
    }

    pub fn arm(&self, arm: Arm) -> &ArmParams {
        match arm {
            Arm::Left => &self.left,
            Arm::Right => &self.right,
        }
    }

    /// An upper bound on the distance from the scope-frame origin of any point of either arm,
    /// for any design in `[0, 50]^3`: the exposed arc is at most `d1 + d2 + d3` long and a chord
    /// is never longer than its arc.
    pub fn max_reach(&self) -> f64 {
        let ch = |a: &ArmParams| (a.channel[0] * a.channel[0] + a.channel[1] * a.channel[1]).sqrt();
        3.0 * DESIGN_MAX + ch(&self.left).max(ch(&self.right))
    }
}

/// A configuration `q = (q1..q6)` of one arm.
pub type Config = [f64; 6];

/// Joint limits of one arm under one design.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct JointLimits {
    pub lo: [f64; 6],
    pub hi: [f64; 6],
}

impl JointLimits {
    pub fn new(params: &ArmParams, design: &Design, insertion_max: f64) -> Self {
        let k1 = params.outer_curvature_max;
        let k2 = params.inner_curvature_max;
        Self {
            lo: [0.0, -PI, -k1, 0.0, -PI, -k2],
            hi: [insertion_max, PI, k1, design.d2, PI, k2],
        }
    }

    /// Clamps insertions and curvatures to their limits and wraps rotations to `(-pi, pi]`.
    #[inline]
    pub fn clamp(&self, q: &mut Config) {
        for i in [0, 2, 3, 5] {
            q[i] = q[i].clamp(self.lo[i], self.hi[i]);
        }
        q[1] = wrap_angle(q[1]);
        q[4] = wrap_angle(q[4]);
    }

    /// Checks that a user-given configuration is finite and within limits (rotations may be
    /// any finite angle).
    pub fn validate(&self, q: &Config) -> Result<()> {
        for (i, &v) in q.iter().enumerate() {
            if !v.is_finite() {
                return Err(ModelError::NotFinite {
                    what: "configuration",
                    index: i + 1,
                    value: v,
                });
            }
            if (i == 1 || i == 4) || (self.lo[i]..=self.hi[i]).contains(&v) {
                continue;
            }
            return Err(ModelError::ConfigOutOfRange {
                index: i + 1,
                value: v,
                min: self.lo[i],
                max: self.hi[i],
            });
        }
        Ok(())
    }

    /// A uniformly random configuration within the limits.
    #[inline]
    pub fn sample(&self, rng: &mut crate::rng::Stream) -> Config {
        let mut q = [0.0; 6];
        for i in 0..6 {
            q[i] = rng.range(self.lo[i], self.hi[i]);
        }
        // `range` may round onto `hi`; wrapping keeps rotations in (-pi, pi].
        q[1] = wrap_angle(q[1]);
        q[4] = wrap_angle(q[4]);
        q
    }
}

/// Wraps an angle to `(-pi, pi]`. Exact `fmod`, then at most one correction, so the result is
/// bit-identical on every platform.
#[inline]
pub fn wrap_angle(a: f64) -> f64 {
    if a > -PI && a <= PI {
        return a;
    }
    let mut r = a % TAU; // exact, in (-2pi, 2pi)
    if r > PI {
        r -= TAU;
    } else if r <= -PI {
        r += TAU;
    }
    // Rounding of the correction can land exactly on -pi.
    if r <= -PI { PI } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// A robot file sets what it names and leaves the rest at the SPEC's values, arm by arm;
    /// every value is checked, and the message names the field.
    #[test]
    fn robot_files_override_the_spec_robot_field_by_field() {
        assert_eq!(RobotModel::from_toml("").unwrap(), RobotModel::default());
        assert!(RobotModel::default().is_default());
        assert!(RobotModel::default().validate().is_ok());
        let m = RobotModel::from_toml(
            "insertion_max = 30\n[right]\ninner_radius = 0.9\nchannel = [4.0, -1.0]\n",
        )
        .unwrap();
        assert_eq!(m.insertion_max, 30.0);
        assert_eq!(m.left, ArmParams::default_for(Arm::Left));
        let d = ArmParams::default_for(Arm::Right);
        assert_eq!(
            m.right,
            ArmParams {
                inner_radius: 0.9,
                channel: [4.0, -1.0],
                ..d
            }
        );
        assert!(!m.is_default());
        assert_eq!(m.max_tube_radius(), 3.298 / 2.0);
        for (text, want) in [
            ("insertion_max = 0", "insertion_max"),
            ("insertion_max = nan", "insertion_max"),
            ("[left]\nouter_radius = -1", "left.outer_radius"),
            ("[left]\nouter_radius = inf", "left.outer_radius"),
            (
                "[right]\nouter_curvature_max = 2",
                "right.outer_curvature_max",
            ),
            (
                "[right]\ninner_curvature_max = 0",
                "right.inner_curvature_max",
            ),
            ("[left]\ninner_radius = 2", "inner tube runs inside"),
            ("[left]\nchannel = [60, 0]", "left.channel"),
            ("[left]\nchannel = [40, 40]", "within 50 mm"),
            ("[left]\nchannel = [0, nan]", "left.channel"),
            ("[left]\nchannel = [2, 0]", "arms would overlap"),
            (
                "[right]\nouter_radius = 9\nouter_curvature_max = 0.2",
                "right.outer_curvature_max x right.outer_radius",
            ),
            (
                "[left]\ninner_curvature_max = 0.9",
                "left.inner_curvature_max x",
            ),
            ("[left]\nradius = 1", "unknown field"),
            ("curvature = 1", "unknown field"),
            ("[left]\nchannel = [1]", "channel"),
        ] {
            let e = RobotModel::from_toml(text).unwrap_err();
            assert!(e.contains(want), "{text:?}: {e}");
            assert!(!e.contains('\n'), "one line: {e:?}");
        }
    }

    #[test]
    fn design_validation() {
        assert!(Design::new([0.0, 50.0, 25.0]).is_ok());
        assert!(matches!(
            Design::new([0.0, 50.1, 25.0]),
            Err(ModelError::DesignOutOfRange { index: 2, .. })
        ));
        assert!(matches!(
            Design::new([f64::NAN, 1.0, 1.0]),
            Err(ModelError::NotFinite { index: 1, .. })
        ));
        // -0 is 0: one design, one identity.
        let z = Design::new([-0.0, 20.0, 30.0]).unwrap();
        assert_eq!(z.d1.to_bits(), 0.0f64.to_bits());
        assert!(matches!(
            Design::parse("1,2"),
            Err(ModelError::WrongCount { got: 2, .. })
        ));
        assert!(Design::parse("1, 2, x").is_err());
        assert!(Design::parse("1,2,inf").is_err());
    }

    proptest! {
        #[test]
        fn wrap_is_in_range_and_congruent(a in -1e4f64..1e4) {
            let w = wrap_angle(a);
            prop_assert!(w > -PI && w <= PI);
            let k = ((a - w) / TAU).round();
            prop_assert!((a - w - k * TAU).abs() < 1e-9);
        }

        #[test]
        fn clamp_is_idempotent_and_within_limits(q in proptest::array::uniform6(-100f64..100.0),
                                                 d2 in 0f64..50.0) {
            let design = Design::new([10.0, d2, 20.0]).unwrap();
            let lim = JointLimits::new(&ArmParams::default_for(Arm::Left), &design, 28.0);
            let mut c = q;
            lim.clamp(&mut c);
            prop_assert!(lim.validate(&c).is_ok());
            prop_assert!(c[3] <= d2);
            let mut c2 = c;
            lim.clamp(&mut c2);
            prop_assert_eq!(c, c2);
        }
    }
}
