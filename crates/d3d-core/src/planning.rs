//! D3D's evaluation, Algorithm 1 of the paper (section III-C), over any [`Planner`] (the
//! diffusion model in d3d-nn, or a fake one in tests), batched over envs:
//!
//! - keep a queue h of the last C states (real or estimated); plan x₀ = PREDICT(s, h), a plan of
//!   H states whose first |h| are h (inpainting), and act a_t = f(s_t, s_{t+1}) with s_t, s_{t+1}
//!   the plan's entries at the current position |h| − 1 and the next (lines 3–6, 12);
//! - when the next observation is dropped, put an estimate in its place (line 9):
//!   - `iterative`: s_{t+1} of the plan made at the previous step, real or estimated;
//!   - `direct`: s_{τ+d} of the plan made at the last real state s_τ; past that plan's end
//!     (d > H − 1 − position), a new plan is generated from the old plan's last state (with the
//!     old plan's last C states as its history) and the estimate read from it, as often as needed;
//!   - `hold`: the last received observation (the naive reference of every baseline);
//! - insert the (real or estimated) state into h and plan again (lines 11–12); the previous
//!   plan, shifted to the new positions, goes along as a warm-start hint (Decision Diffuser
//!   App. E), which a planner may use or ignore.

use std::collections::VecDeque;

use crate::env::EnvError;
use crate::eval::Agent;
pub use crate::eval::Estimation;

/// What Algorithm 1 needs from the model, batched.
pub trait Planner {
    /// Plan length H.
    fn horizon(&self) -> usize;
    /// History length C (≥ 1; C < H).
    fn history(&self) -> usize;
    /// PREDICT for each entry: `hist[i]` holds 1..=C states ending with the current one; the
    /// returned plan has H states whose first `hist[i].len()` are `hist[i]`.
    fn plan(&mut self, hist: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, EnvError>;
    /// PREDICT with a hint per entry: the env's previous plan (H states) shifted to this call's
    /// positions, or None where there is none (the first plan of an episode). A planner that
    /// warm-starts (DD App. E) starts from it; the default ignores it.
    fn plan_warm(
        &mut self,
        hist: &[Vec<Vec<f64>>],
        warm: &[Option<Vec<Vec<f64>>>],
    ) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
        let _ = warm;
        self.plan(hist)
    }
    /// a_t = f(s_t, s_{t+1}) for each pair.
    fn inverse(&mut self, pairs: &[(Vec<f64>, Vec<f64>)]) -> Result<Vec<Vec<f32>>, EnvError>;
    /// For a planner that plans actions beside the states (Diffuser's [s, a] rows): the
    /// actions of the plans of its last `plan`/`plan_warm` call (H per plan, in the order of
    /// the plans), taken once. The agent then acts with the plan's action at the current
    /// position instead of `inverse`, and passes each hint's rows as the state followed by
    /// its planned action. The default plans states only: None.
    fn take_actions(&mut self) -> Option<Vec<Vec<Vec<f32>>>> {
        None
    }
}

/// The direct mode's chain of plans anchored at the last real state.
#[derive(Debug, Clone)]
struct Anchor {
    /// The plan in use for estimates and the position in it of the step it covers next - 1.
    plan: Vec<Vec<f64>>,
    /// Position in `plan` of the most recent estimated (or the real anchor) state.
    pos: usize,
}

/// Per-env state of the D3D agent.
#[derive(Debug, Clone, Default)]
struct EnvMemory {
    hist: VecDeque<Vec<f64>>,
    /// The plan made at the last step, from its current state.
    plan: Vec<Vec<f64>>,
    /// How many history states `plan` was conditioned on (its current position + 1).
    plan_hist: usize,
    /// The actions of `plan`, one per state, from a planner that plans them (else empty).
    actions: Vec<Vec<f32>>,
    anchor: Option<Anchor>,
    last_real: Vec<f64>,
    /// Just reset: the first `act` sees the reset observation, already planned from.
    fresh: bool,
}

impl EnvMemory {
    fn hist_vec(&self) -> Vec<Vec<f64>> {
        self.hist.iter().cloned().collect()
    }
    fn push(&mut self, s: Vec<f64>, c: usize) {
        self.hist.push_back(s);
        while self.hist.len() > c {
            self.hist.pop_front();
        }
    }
}

/// `plan` (made from `old_hist` history states) moved to the positions of a plan made from
/// `new_hist` states, one step later: entry k of the result is the old plan's entry for the same
/// time step, the old last state repeated past its end.
fn shifted(plan: &[Vec<f64>], old_hist: usize, new_hist: usize) -> Vec<Vec<f64>> {
    let off = (old_hist + 1).saturating_sub(new_hist);
    let last = plan.len() - 1;
    (0..plan.len())
        .map(|k| plan[(k + off).min(last)].clone())
        .collect()
}

/// Algorithm 1 as a batched [`Agent`].
pub struct D3dAgent<P: Planner> {
    pub planner: P,
    pub estimation: Estimation,
    mem: Vec<EnvMemory>,
    subs: Vec<Option<Vec<f64>>>,
}

impl<P: Planner> D3dAgent<P> {
    pub fn new(planner: P, estimation: Estimation) -> Result<Self, EnvError> {
        let (h, c) = (planner.horizon(), planner.history());
        if c == 0 || c >= h {
            return Err(EnvError::Invalid(format!(
                "the history C = {c} must be at least 1 and shorter than the horizon H = {h}"
            )));
        }
        Ok(Self {
            planner,
            estimation,
            mem: Vec::new(),
            subs: Vec::new(),
        })
    }

    /// Plans for the envs in `idx` from their histories and stores the plans; with `warm`, each
    /// env's previous plan goes along as the hint.
    fn replan(&mut self, idx: &[usize], warm: bool) -> Result<(), EnvError> {
        if idx.is_empty() {
            return Ok(());
        }
        let hists: Vec<Vec<Vec<f64>>> = idx.iter().map(|i| self.mem[*i].hist_vec()).collect();
        let hints: Vec<Option<Vec<Vec<f64>>>> = idx
            .iter()
            .map(|i| {
                let m = &self.mem[*i];
                (warm && !m.plan.is_empty()).then(|| {
                    // a planner that plans actions gets them back after each state
                    let rows: Vec<Vec<f64>> = if !m.actions.is_empty() {
                        m.plan
                            .iter()
                            .zip(&m.actions)
                            .map(|(s, a)| {
                                s.iter()
                                    .copied()
                                    .chain(a.iter().map(|x| f64::from(*x)))
                                    .collect()
                            })
                            .collect()
                    } else {
                        m.plan.clone()
                    };
                    shifted(&rows, m.plan_hist, m.hist.len())
                })
            })
            .collect();
        let plans = self.checked_plan(&hists, &hints)?;
        let mut actions = self.checked_actions(plans.len())?.map(Vec::into_iter);
        for (i, p) in idx.iter().zip(plans) {
            let m = &mut self.mem[*i];
            m.plan = p;
            m.plan_hist = m.hist.len();
            m.actions = actions
                .as_mut()
                .and_then(Iterator::next)
                .unwrap_or_default();
        }
        Ok(())
    }

    /// The planner's actions for its last `n` plans, if it plans them, checked for shape (H
    /// per plan, as many as the plan's states).
    fn checked_actions(&mut self, n: usize) -> Result<Option<Vec<Vec<Vec<f32>>>>, EnvError> {
        let actions = self.planner.take_actions();
        let h = self.planner.horizon();
        if let Some(a) = &actions {
            if a.len() != n || a.iter().any(|p| p.len() != h) {
                return Err(EnvError::Invalid(
                    "the planner returned actions of the wrong shape".into(),
                ));
            }
        }
        Ok(actions)
    }

    fn checked_plan(
        &mut self,
        hists: &[Vec<Vec<f64>>],
        hints: &[Option<Vec<Vec<f64>>>],
    ) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
        let plans = self.planner.plan_warm(hists, hints)?;
        let h = self.planner.horizon();
        if plans.len() != hists.len() || plans.iter().any(|p| p.len() != h) {
            return Err(EnvError::Invalid(
                "the planner returned plans of the wrong shape".into(),
            ));
        }
        Ok(plans)
    }

    /// Direct estimation of the next state for env `i`, regenerating past the plan's end.
    fn direct_estimate(&mut self, i: usize) -> Result<Vec<f64>, EnvError> {
        let (h, c) = (self.planner.horizon(), self.planner.history());
        let Some(mut a) = self.mem[i].anchor.take() else {
            return Err(EnvError::Invalid(
                "direct estimation without a real state".into(),
            ));
        };
        if a.pos + 1 > h - 1 {
            // past the end: a new plan from the old plan's last state, with its last C states
            let start = h.saturating_sub(c);
            let hist: Vec<Vec<f64>> = a.plan[start..].to_vec();
            let len = hist.len();
            let mut plans = self.checked_plan(&[hist], &[None])?;
            // an estimate's plan acts for no env: its actions are dropped
            self.checked_actions(1)?;
            a = Anchor {
                plan: plans.remove(0),
                pos: len - 1,
            };
        }
        a.pos += 1;
        let s = a.plan[a.pos].clone();
        self.mem[i].anchor = Some(a);
        Ok(s)
    }
}

impl<P: Planner> Agent for D3dAgent<P> {
    fn reset(&mut self, _seeds: &[u64], first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        let c = self.planner.history();
        self.mem = first_obs
            .iter()
            .map(|o| {
                let mut m = EnvMemory {
                    last_real: o.clone(),
                    fresh: true,
                    ..Default::default()
                };
                m.push(o.clone(), c);
                m
            })
            .collect();
        self.subs = vec![None; first_obs.len()];
        let all: Vec<usize> = (0..first_obs.len()).collect();
        self.replan(&all, false)?;
        for m in &mut self.mem {
            let pos = m.hist.len() - 1;
            m.anchor = Some(Anchor {
                plan: m.plan.clone(),
                pos,
            });
        }
        Ok(())
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _reward: &[f64],
        active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let n = self.mem.len();
        if obs.len() != n {
            return Err(EnvError::Dimension {
                what: "D3D observations".into(),
                expected: n,
                got: obs.len(),
            });
        }
        let c = self.planner.history();
        self.subs = vec![None; n];
        let mut to_plan = Vec::new();
        let mut real = Vec::new();
        for (i, o) in obs.iter().enumerate() {
            if !active.get(i).copied().unwrap_or(false) {
                continue;
            }
            if std::mem::take(&mut self.mem[i].fresh) {
                continue;
            }
            let s = match o {
                Some(o) => {
                    self.mem[i].last_real = o.clone();
                    real.push(i);
                    o.clone()
                }
                None => {
                    let est = match self.estimation {
                        Estimation::Iterative => {
                            let m = &self.mem[i];
                            let pos = m.hist.len() - 1;
                            m.plan[pos + 1].clone()
                        }
                        Estimation::Direct => self.direct_estimate(i)?,
                        Estimation::Hold => self.mem[i].last_real.clone(),
                    };
                    self.subs[i] = Some(est.clone());
                    est
                }
            };
            self.mem[i].push(s, c);
            to_plan.push(i);
        }
        self.replan(&to_plan, true)?;
        for i in real {
            let m = &mut self.mem[i];
            m.anchor = Some(Anchor {
                plan: m.plan.clone(),
                pos: m.hist.len() - 1,
            });
        }
        // a planner that plans actions: each env's plan has a_t at its current position
        if self.mem.iter().all(|m| !m.actions.is_empty()) {
            return Ok(self
                .mem
                .iter()
                .map(|m| m.actions[m.hist.len().saturating_sub(1)].clone())
                .collect());
        }
        let pairs: Vec<(Vec<f64>, Vec<f64>)> = self
            .mem
            .iter()
            .map(|m| {
                let pos = m.hist.len().saturating_sub(1);
                let cur = m.plan.get(pos).cloned().unwrap_or_default();
                let next = m.plan.get(pos + 1).cloned().unwrap_or_else(|| cur.clone());
                (cur, next)
            })
            .collect();
        self.planner.inverse(&pairs)
    }

    fn substitutes(&self) -> Option<&[Option<Vec<f64>>]> {
        Some(&self.subs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Plan k returns hist followed by states [k, position]: every estimate names the plan and
    /// the position it was read from.
    struct Tagged {
        h: usize,
        c: usize,
        calls: usize,
        hists: Vec<Vec<Vec<f64>>>,
        hints: Vec<Option<Vec<Vec<f64>>>>,
    }

    impl Planner for Tagged {
        fn horizon(&self) -> usize {
            self.h
        }
        fn history(&self) -> usize {
            self.c
        }
        fn plan(&mut self, hist: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
            Ok(hist
                .iter()
                .map(|hs| {
                    let k = self.calls as f64;
                    self.calls += 1;
                    self.hists.push(hs.clone());
                    (0..self.h)
                        .map(|j| hs.get(j).cloned().unwrap_or_else(|| vec![k, j as f64]))
                        .collect()
                })
                .collect())
        }
        fn plan_warm(
            &mut self,
            hist: &[Vec<Vec<f64>>],
            warm: &[Option<Vec<Vec<f64>>>],
        ) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
            assert_eq!(hist.len(), warm.len());
            self.hints.extend(warm.iter().cloned());
            self.plan(hist)
        }
        fn inverse(&mut self, pairs: &[(Vec<f64>, Vec<f64>)]) -> Result<Vec<Vec<f32>>, EnvError> {
            Ok(pairs
                .iter()
                .map(|(a, b)| vec![(b[1] - a[1]) as f32])
                .collect())
        }
    }

    fn real(t: usize) -> Vec<f64> {
        vec![-1.0, t as f64]
    }

    /// Runs one env through `dropped` (step t + 1 dropped where dropped[t]); returns the
    /// substitute of each step (None where observed).
    fn drive(est: Estimation, dropped: &[bool]) -> (Vec<Option<Vec<f64>>>, Tagged) {
        let p = Tagged {
            h: 5,
            c: 2,
            calls: 0,
            hists: vec![],
            hints: vec![],
        };
        let mut agent = D3dAgent::new(p, est).expect("agent");
        agent.reset(&[0], &[real(0)]).expect("reset");
        agent.act(&[Some(real(0))], &[0.0], &[true]).expect("act");
        let mut subs = Vec::new();
        for (t, d) in dropped.iter().enumerate() {
            let o = (!d).then(|| real(t + 1));
            agent.act(&[o], &[0.0], &[true]).expect("act");
            subs.push(agent.substitutes().and_then(|s| s[0].clone()));
        }
        (subs, agent.planner)
    }

    #[test]
    fn iterative_takes_the_next_state_of_the_previous_plan() {
        let (subs, p) = drive(Estimation::Iterative, &[true, true, true, false, true]);
        // plan 0 at reset; plans 1, 2, 3 after each dropped step; plan 4 after the real s4
        assert_eq!(subs[0], Some(vec![0.0, 1.0]));
        assert_eq!(subs[1], Some(vec![1.0, 2.0]));
        assert_eq!(subs[2], Some(vec![2.0, 2.0]));
        assert_eq!(subs[3], None);
        assert_eq!(subs[4], Some(vec![4.0, 2.0]));
        // the plans are conditioned on the last C states, estimated ones included
        assert_eq!(p.hists[2], vec![vec![0.0, 1.0], vec![1.0, 2.0]]);
        assert_eq!(p.hists[4], vec![vec![2.0, 2.0], real(4)]);
    }

    #[test]
    fn direct_reads_the_plan_of_the_last_real_state_and_regenerates_past_its_end() {
        let drops = [true, true, true, true, true, true, false, true];
        let (subs, p) = drive(Estimation::Direct, &drops);
        // H = 5, C = 2: plan 0 (from the real s0, position 0) covers s1..s4
        assert_eq!(subs[0], Some(vec![0.0, 1.0]));
        assert_eq!(subs[1], Some(vec![0.0, 2.0]));
        assert_eq!(subs[2], Some(vec![0.0, 3.0]));
        assert_eq!(subs[3], Some(vec![0.0, 4.0]));
        // s5 is past plan 0: plan 5 is generated from plan 0's last C states, s5 is its [2]
        assert_eq!(p.hists[5], vec![vec![0.0, 3.0], vec![0.0, 4.0]]);
        assert_eq!(subs[4], Some(vec![5.0, 2.0]));
        assert_eq!(subs[5], Some(vec![5.0, 3.0]));
        assert_eq!(subs[6], None);
        // the real s7 gives plan 8 (plans 6, 7 were the per-step replans), position 1
        assert_eq!(p.hists[8], vec![vec![5.0, 3.0], real(7)]);
        assert_eq!(subs[7], Some(vec![8.0, 2.0]));
    }

    #[test]
    fn each_replan_is_hinted_with_the_previous_plan_moved_to_its_positions() {
        let (_, p) = drive(Estimation::Iterative, &[false, false, true]);
        // the first plan (reset) and direct regenerations have no hint
        assert_eq!(p.hints[0], None);
        // plan 0 from [s0] at position 0; plan 1 from [s0, s1] at position 1: same alignment
        let plan0: Vec<Vec<f64>> = (0..5)
            .map(|j| if j == 0 { real(0) } else { vec![0.0, j as f64] })
            .collect();
        assert_eq!(p.hints[1], Some(plan0));
        // plan 1 from [s0, s1]; plan 2 from [s1, s2] (C = 2 full): one step along, last repeated
        let h2 = vec![
            real(1),
            vec![1.0, 2.0],
            vec![1.0, 3.0],
            vec![1.0, 4.0],
            vec![1.0, 4.0],
        ];
        assert_eq!(p.hints[2], Some(h2));
        // a dropped step is planned from the estimate, hinted the same way
        let h3 = vec![
            real(2),
            vec![2.0, 2.0],
            vec![2.0, 3.0],
            vec![2.0, 4.0],
            vec![2.0, 4.0],
        ];
        assert_eq!(p.hints[3], Some(h3));
        assert_eq!(p.hints.len(), 4);
    }

    #[test]
    fn hold_repeats_the_last_real_state() {
        let (subs, _) = drive(Estimation::Hold, &[false, true, true]);
        assert_eq!(subs, vec![None, Some(real(1)), Some(real(1))]);
    }

    /// [`Tagged`] that also plans actions: plan k's action at position j is [100 k + j].
    struct WithActions {
        inner: Tagged,
        actions: Option<Vec<Vec<Vec<f32>>>>,
    }

    impl Planner for WithActions {
        fn horizon(&self) -> usize {
            self.inner.h
        }
        fn history(&self) -> usize {
            self.inner.c
        }
        fn plan(&mut self, hist: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
            let first = self.inner.calls;
            let plans = self.inner.plan(hist)?;
            self.actions = Some(
                (first..self.inner.calls)
                    .map(|k| {
                        (0..self.inner.h)
                            .map(|j| vec![(100 * k + j) as f32])
                            .collect()
                    })
                    .collect(),
            );
            Ok(plans)
        }
        fn plan_warm(
            &mut self,
            hist: &[Vec<Vec<f64>>],
            warm: &[Option<Vec<Vec<f64>>>],
        ) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
            self.inner.hints.extend(warm.iter().cloned());
            self.plan(hist)
        }
        fn inverse(&mut self, _: &[(Vec<f64>, Vec<f64>)]) -> Result<Vec<Vec<f32>>, EnvError> {
            panic!("a planner that plans actions is not asked for f(s, s')")
        }
        fn take_actions(&mut self) -> Option<Vec<Vec<Vec<f32>>>> {
            self.actions.take()
        }
    }

    #[test]
    fn a_planner_that_plans_actions_acts_with_the_action_at_the_current_position() {
        let p = WithActions {
            inner: Tagged {
                h: 5,
                c: 2,
                calls: 0,
                hists: vec![],
                hints: vec![],
            },
            actions: None,
        };
        let mut agent = D3dAgent::new(p, Estimation::Direct).expect("agent");
        agent.reset(&[0], &[real(0)]).expect("reset");
        // plan 0 at reset, position 0
        let a = agent.act(&[Some(real(0))], &[0.0], &[true]).expect("act");
        assert_eq!(a, vec![vec![0.0]]);
        // plan 1 from [s0, s1], position 1
        let a = agent.act(&[Some(real(1))], &[0.0], &[true]).expect("act");
        assert_eq!(a, vec![vec![101.0]]);
        // the hint of plan 1 is plan 0 with its actions after each state
        let hint = agent.planner.inner.hints[1].clone().expect("hint");
        assert_eq!(hint[0], vec![-1.0, 0.0, 0.0]);
        assert_eq!(hint[2], vec![0.0, 2.0, 2.0]);
        // five drops: the fourth estimate is past plan 1's end (H = 5, anchored at position
        // 1), so direct regenerates (plan 5, made before that step's replan); the env still
        // acts on its own replans
        for t in 2..7 {
            let a = agent.act(&[None], &[0.0], &[true]).expect("act");
            let k = if t >= 5 { t + 1 } else { t };
            assert_eq!(a, vec![vec![(100 * k + 1) as f32]], "step {t}");
        }
    }

    #[test]
    fn history_must_be_shorter_than_the_horizon() {
        let p = Tagged {
            h: 4,
            c: 4,
            calls: 0,
            hists: vec![],
            hints: vec![],
        };
        assert!(D3dAgent::new(p, Estimation::Direct).is_err());
    }
}
