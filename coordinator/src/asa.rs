//! Adaptive simulated annealing (Ingber) over the design box `[0, 50]^3`, with a node budget
//! that grows every iteration (Baykal & Alterovitz) and a small probability of a uniform
//! candidate (SPEC section 6). Pure and deterministic: candidates and decisions draw from
//! streams keyed by `(seed, iteration)`, so the trajectory is a function of the settings and
//! the objective values alone.
//!
//! Temperatures follow `T(k) = T0 exp(-c k^(1/D))`, `D = 3`, with `c` chosen so that
//! `T(anneal_iterations) = T0 * final_ratio`. The generating function is
//! `y = sgn(u - 1/2) T ((1 + 1/T)^|2u - 1| - 1)`, candidate `x + y (B - A)`, redrawn while
//! outside the box. A worse candidate is accepted with probability
//! `1 / (1 + exp((f_current - f_candidate) / T_accept))` (Ingber's form), a better one always.
//! Re-annealing (optional) rescales the annealing time of each dimension by the objective's
//! sensitivity estimated from the evaluations seen so far.

use dexopt_common::rng::Stream;
use dexopt_common::robot::{DESIGN_MAX, DESIGN_MIN, Design};
use serde::{Deserialize, Serialize};

use crate::settings::AsaSettings;

const DIMS: f64 = 3.0;

/// Stream tags.
const TAG_GENERATE: u64 = 0x0067_656e;
const TAG_ACCEPT: u64 = 0x0061_6363;
const TAG_INITIAL: u64 = 0x0069_6e69;

/// The optimiser's state after an iteration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AsaState {
    /// The last completed iteration (0: the initial design was evaluated).
    pub iteration: u64,
    pub current: [f64; 3],
    pub current_value: f64,
    pub best: [f64; 3],
    pub best_value: f64,
    pub accepted: u64,
    /// Annealing time offsets per dimension (re-annealing changes them).
    pub anneal_offset: [f64; 3],
    /// Evaluated `(design, value)` pairs since the last re-anneal, for sensitivities.
    #[serde(default)]
    pub history: Vec<([f64; 3], f64)>,
}

#[derive(Clone, Copy, Debug)]
pub struct Asa {
    pub settings: AsaSettings,
    pub seed: u64,
    c: f64,
    c_accept: f64,
}

/// `T0 exp(-c k^(1/D))`.
#[inline]
fn temperature(t0: f64, c: f64, k: f64) -> f64 {
    t0 * libm::exp(-c * libm::pow(k.max(0.0), 1.0 / DIMS))
}

impl Asa {
    pub fn new(settings: AsaSettings, seed: u64) -> Self {
        let kf = libm::pow(settings.anneal_iterations as f64, 1.0 / DIMS);
        Self {
            settings,
            seed,
            c: -libm::log(settings.final_ratio) / kf,
            c_accept: -libm::log(settings.acceptance_final_ratio) / kf,
        }
    }

    /// The initial design (uniform in the box).
    pub fn initial(&self) -> Design {
        let mut r = Stream::new(&[self.seed, TAG_INITIAL]);
        Design::new([0; 3].map(|_| r.range(DESIGN_MIN, DESIGN_MAX))).expect("inside the box")
    }

    pub fn initial_state(&self, design: Design, value: f64) -> AsaState {
        let d = design.to_array();
        AsaState {
            iteration: 0,
            current: d,
            current_value: value,
            best: d,
            best_value: value,
            accepted: 0,
            anneal_offset: [0.0; 3],
            history: vec![(d, value)],
        }
    }

    /// Generating temperature of dimension `i` at `iteration`.
    pub fn generating_temperature(&self, state: &AsaState, i: usize, iteration: u64) -> f64 {
        temperature(
            self.settings.t0,
            self.c,
            iteration as f64 + state.anneal_offset[i],
        )
    }

    pub fn acceptance_temperature(&self, iteration: u64) -> f64 {
        temperature(self.settings.acceptance_t0, self.c_accept, iteration as f64)
    }

    /// The candidate for `iteration` from `state` (which must be the state after
    /// `iteration - 1`, or an earlier one with the same current design and offsets).
    pub fn candidate(&self, state: &AsaState, iteration: u64) -> Design {
        let mut r = Stream::new(&[self.seed, TAG_GENERATE, iteration]);
        let span = DESIGN_MAX - DESIGN_MIN;
        let d = if r.uniform() < self.settings.uniform_probability {
            [0; 3].map(|_| r.range(DESIGN_MIN, DESIGN_MAX))
        } else {
            let mut d = [0.0; 3];
            for i in 0..3 {
                let t = self.generating_temperature(state, i, iteration);
                let mut tries = 0;
                d[i] = loop {
                    let u = r.uniform();
                    let s = if u < 0.5 { -1.0 } else { 1.0 };
                    let y = s * t * (libm::pow(1.0 + 1.0 / t, (2.0 * u - 1.0).abs()) - 1.0);
                    let x = state.current[i] + y * span;
                    if (DESIGN_MIN..=DESIGN_MAX).contains(&x) {
                        break x;
                    }
                    tries += 1;
                    if tries > 1000 {
                        break state.current[i];
                    }
                };
            }
            d
        };
        Design::new(d).expect("inside the box")
    }

    /// Accepts or rejects the candidate of `iteration`; returns the next state and whether it
    /// was accepted.
    pub fn decide(
        &self,
        state: &AsaState,
        iteration: u64,
        candidate: Design,
        value: f64,
    ) -> (AsaState, bool) {
        let mut r = Stream::new(&[self.seed, TAG_ACCEPT, iteration]);
        let u = r.uniform();
        let ta = self.acceptance_temperature(iteration);
        let accept = value >= state.current_value || {
            let p = 1.0 / (1.0 + libm::exp((state.current_value - value) / ta));
            u < p
        };
        let mut next = state.clone();
        next.iteration = iteration;
        let c = candidate.to_array();
        let ri = self.settings.reanneal_interval;
        // Only re-annealing reads the history, and the state is stored with every iteration:
        // without it the history would grow by one pair per iteration for the whole run.
        if ri > 0 {
            next.history.push((c, value));
        } else {
            next.history.clear();
        }
        if accept {
            next.current = c;
            next.current_value = value;
            next.accepted += 1;
        }
        if value > next.best_value {
            next.best = c;
            next.best_value = value;
        }
        if ri > 0 && iteration.is_multiple_of(ri) {
            self.reanneal(&mut next, iteration);
        }
        (next, accept)
    }

    /// Whether a decision (from state `before` to `after`) changes what later candidates are
    /// generated from: [`Self::candidate`] reads only the current design and the annealing
    /// offsets, so a decision that leaves their bits alone (a rejection, a re-anneal that had
    /// too little history or nothing to learn, an acceptance of the current design itself)
    /// leaves every speculative candidate as it was, and they need not be regenerated.
    pub fn changes_generation(before: &AsaState, after: &AsaState) -> bool {
        let bits =
            |a: &[f64; 3], b: &[f64; 3]| a.iter().zip(b).any(|(x, y)| x.to_bits() != y.to_bits());
        bits(&before.current, &after.current) || bits(&before.anneal_offset, &after.anneal_offset)
    }

    /// Ingber's re-annealing: sensitivities `s_i` from a least-squares linear fit of the
    /// recent evaluations; dimensions with smaller sensitivity get a higher temperature
    /// `T_i' = T_i * s_max / s_i`, i.e. an earlier annealing time.
    fn reanneal(&self, state: &mut AsaState, iteration: u64) {
        let h = &state.history;
        if h.len() < 8 {
            return;
        }
        let n = h.len() as f64;
        let mut mean = [0.0; 4];
        for (d, v) in h {
            for i in 0..3 {
                mean[i] += d[i] / n;
            }
            mean[3] += v / n;
        }
        let mut s = [0.0f64; 3];
        for i in 0..3 {
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for (d, v) in h {
                sxy += (d[i] - mean[i]) * (v - mean[3]);
                sxx += (d[i] - mean[i]) * (d[i] - mean[i]);
            }
            s[i] = if sxx > 0.0 { (sxy / sxx).abs() } else { 0.0 };
        }
        let smax = s.iter().cloned().fold(0.0, f64::max);
        if smax <= 0.0 {
            // No dimension matters (e.g. every value 0): nothing to learn, start afresh
            // rather than keep a history that would only grow.
            state.history.clear();
            return;
        }
        for i in 0..3 {
            let t = self.generating_temperature(state, i, iteration);
            let si = s[i].max(smax * 1e-3);
            let t_new = (t * smax / si).min(self.settings.t0);
            // Annealing time k' with T(k') = t_new.
            let k_new = libm::pow(libm::log(self.settings.t0 / t_new) / self.c, DIMS);
            // A temperature that underflowed to 0 (long after the schedule's end, or with an
            // extreme final ratio) has no finite annealing time: that dimension keeps its
            // offset. An infinite one would be stored as JSON `null`, and the run could not
            // be resumed while an uninterrupted one went on.
            if k_new.is_finite() {
                state.anneal_offset[i] = k_new - iteration as f64;
            }
        }
        state.history.clear();
    }
}

/// The evaluator seed of an iteration: every evaluation of one iteration (speculative ones
/// included) uses it.
pub fn evaluation_seed(run_seed: u64, iteration: u64) -> u64 {
    dexopt_common::rng::mix64(run_seed ^ dexopt_common::rng::mix64(iteration.wrapping_add(0x5eed)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_reaches_its_ratio_and_candidates_stay_in_the_box() {
        let s = AsaSettings::default();
        let asa = Asa::new(s, 7);
        let st = asa.initial_state(asa.initial(), 0.1);
        let t_end = asa.generating_temperature(&st, 0, s.anneal_iterations);
        assert!((t_end / s.t0 - s.final_ratio).abs() < 1e-12);
        assert!(
            asa.generating_temperature(&st, 0, 100) > 0.01,
            "must not quench by 100"
        );
        for i in 1..2000 {
            let c = asa.candidate(&st, i);
            for v in c.to_array() {
                assert!((0.0..=50.0).contains(&v));
            }
        }
    }

    #[test]
    fn candidates_and_decisions_are_pure_functions() {
        let asa = Asa::new(AsaSettings::default(), 11);
        let st = asa.initial_state(asa.initial(), 0.2);
        assert_eq!(asa.candidate(&st, 5), asa.candidate(&st, 5));
        assert_ne!(asa.candidate(&st, 5), asa.candidate(&st, 6));
        let c = asa.candidate(&st, 5);
        let (a, x) = asa.decide(&st, 5, c, 0.1);
        let (b, y) = asa.decide(&st, 5, c, 0.1);
        assert_eq!((a, x), (b, y));
        // Better is always accepted and becomes the best.
        let (n, acc) = asa.decide(&st, 5, c, 0.3);
        assert!(acc && n.best_value == 0.3 && n.current == c.to_array());
    }

    /// The state is stored with every iteration: it must not grow with the run.
    #[test]
    fn the_state_stays_small_over_a_long_run() {
        for (reanneal, bound) in [(0, 0), (10, 18)] {
            let settings = AsaSettings {
                reanneal_interval: reanneal,
                ..AsaSettings::default()
            };
            let asa = Asa::new(settings, 3);
            let mut st = asa.initial_state(asa.initial(), 0.0);
            for i in 1..=2_000 {
                let c = asa.candidate(&st, i);
                // Flat values (no sensitivity) half the time, the worst case for the history.
                let v = if i < 1_000 { 0.0 } else { c.d1 * 1e-3 };
                st = asa.decide(&st, i, c, v).0;
                assert!(
                    st.history.len() <= bound,
                    "reanneal {reanneal}, iteration {i}"
                );
            }
        }
    }

    #[test]
    fn acceptance_of_worse_candidates_cools_down() {
        let asa = Asa::new(AsaSettings::default(), 3);
        let st = asa.initial_state(asa.initial(), 1.0);
        let rate = |from: u64| {
            (from..from + 400)
                .filter(|&i| asa.decide(&st, i, asa.candidate(&st, i), 0.9).1)
                .count()
        };
        assert!(rate(1) > rate(3600), "{} vs {}", rate(1), rate(3600));
    }

    #[test]
    fn reannealing_raises_insensitive_dimensions() {
        let s = AsaSettings {
            reanneal_interval: 50,
            ..AsaSettings::default()
        };
        let asa = Asa::new(s, 5);
        let mut st = asa.initial_state(asa.initial(), 0.0);
        for i in 1..=50 {
            let c = asa.candidate(&st, i);
            // The objective depends on d1 only.
            let v = c.d1 / 50.0;
            st = asa.decide(&st, i, c, v).0;
        }
        let t: Vec<f64> = (0..3)
            .map(|i| asa.generating_temperature(&st, i, 51))
            .collect();
        assert!(t[1] > t[0] && t[2] > t[0], "{t:?}");
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
        /// A resume continues from the state stored after the last decision: a run whose
        /// state goes through its JSON round trip after every iteration (a kill and resume
        /// at each) makes the same decisions, bit for bit, as one that never stops, with and
        /// without re-annealing and on objectives with flat stretches and ties.
        #[test]
        fn a_resume_at_every_iteration_follows_the_same_trajectory(
            seed in 0u64..1_000_000,
            reanneal in proptest::sample::select(vec![0u64, 1, 3, 7]),
            shape in 0u32..3,
        ) {
            let asa = Asa::new(
                AsaSettings {
                    reanneal_interval: reanneal,
                    anneal_iterations: 60,
                    ..AsaSettings::default()
                },
                seed,
            );
            let f = |d: Design| match shape {
                0 => (d.d1 * 0.02 + d.d2 * 0.01).sin().abs(),
                1 => if d.d3 > 25.0 { 0.5 } else { 0.25 },
                _ => ((d.d1 - 20.0).powi(2) + (d.d2 - 30.0).powi(2)) * 1e-4,
            };
            let x0 = asa.initial();
            let mut plain = asa.initial_state(x0, f(x0));
            let mut resumed = plain.clone();
            for i in 1..=120 {
                let c = asa.candidate(&plain, i);
                let back: AsaState =
                    serde_json::from_str(&serde_json::to_string(&resumed).unwrap()).unwrap();
                let c_resumed = asa.candidate(&back, i);
                proptest::prop_assert_eq!(
                    c.to_array().map(f64::to_bits),
                    c_resumed.to_array().map(f64::to_bits),
                    "seed {} iteration {}", seed, i
                );
                plain = asa.decide(&plain, i, c, f(c)).0;
                resumed = asa.decide(&back, i, c_resumed, f(c_resumed)).0;
                proptest::prop_assert_eq!(&plain, &resumed, "seed {} iteration {}", seed, i);
            }
        }
    }

    /// A re-anneal whose temperature underflowed keeps a finite offset, so the state
    /// survives its JSON round trip (an infinite one was stored as `null`: no resume).
    #[test]
    fn an_underflowed_temperature_keeps_the_state_resumable() {
        let asa = Asa::new(AsaSettings::default(), 11);
        let mut st = asa.initial_state(asa.initial(), 0.0);
        // Far past the schedule's end every temperature is 0.
        let i = 1_000_000_000_000;
        assert_eq!(
            asa.generating_temperature(&st, 0, i),
            0.0,
            "the case in point"
        );
        st.history = (0..8)
            .map(|k| {
                let k = f64::from(k);
                ([k, 2.0 * k, 50.0 - k], k / 10.0 + (k * k) / 100.0)
            })
            .collect();
        asa.reanneal(&mut st, i);
        assert!(st.history.is_empty(), "the re-anneal ran");
        assert_eq!(st.anneal_offset, [0.0; 3]);
        let back: AsaState = serde_json::from_str(&serde_json::to_string(&st).unwrap()).unwrap();
        assert_eq!(back, st);
    }

    /// Candidates are regenerated exactly when a decision changes what they are drawn from.
    #[test]
    fn only_decisions_that_change_generation_regenerate() {
        let s = AsaSettings {
            reanneal_interval: 4,
            ..AsaSettings::default()
        };
        let asa = Asa::new(s, 2);
        let st = asa.initial_state(asa.initial(), 0.5);
        let c = asa.candidate(&st, 1);
        let (rejected, accepted) = asa.decide(&st, 1, c, -1e9);
        assert!(!accepted && !Asa::changes_generation(&st, &rejected));
        let (taken, accepted) = asa.decide(&st, 1, c, 1.0);
        assert!(accepted && Asa::changes_generation(&st, &taken));
        // A re-anneal with too little history (3 of the 8 it needs) changes nothing, and the
        // candidates drawn from either state are the same.
        let (noop, _) = asa.decide(&rejected, 4, asa.candidate(&rejected, 4), -1e9);
        assert_eq!(noop.anneal_offset, [0.0; 3]);
        assert!(!Asa::changes_generation(&rejected, &noop));
        assert_eq!(asa.candidate(&rejected, 5), asa.candidate(&noop, 5));
    }
}
