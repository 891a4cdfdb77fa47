//! Diagnostic: a trained D3D run in closed loop (μ = 0), measured against the env's frozen
//! expert (the shipped TD3 expert; on the Adroit tasks the DAPG policy's mean action) at the
//! states the run itself visits, where `plan_check` only sees dataset windows.
//! At each step a twin env is set to the current state and stepped with the expert's action,
//! giving the expert's next state s'_e; then, in the model's normalized space:
//!   plan→actual  the planned s_{t+1} against the state the run's action reached (does f_φ's
//!                action do what the plan asks),
//!   plan→expert  the planned s_{t+1} against s'_e (is the plan where the expert would go),
//!   a→expert     the run's action against the expert's (raw, MSE over the action dims),
//!   f(s'_e)      f_φ(s_t, s'_e) against the expert's action (f_φ on the expert's transition).
//! Printed per block of steps and for the last 30 steps before a fall.
//!
//!   cargo run --release -p d3d-cli --example closed_loop_check -- RUN_DIR [EPISODES [MODE]]
//!
//! MODE `d3d` (default) acts as `d3d eval` does; `inverse-expert` acts with f_φ(s_t, s'_e),
//! the planner's s_{t+1} replaced by the expert's (does f_φ alone walk); `expert` acts with the
//! expert (the reference). Episode seeds are 0, 1, ...; the sampler is seeded with 0.
//! `CLOSED_LOOP_SAMPLES=n` acts on the mean of n plans per decision (is the plan's error its
//! sampling noise or its bias).
//! `CLOSED_LOOP_EXPERT_DIMS=8-29` (ranges and single dims, comma-separated) takes those action
//! dimensions from the expert and the rest from the run (which dimensions' errors cost the
//! task; e.g. a hand's fingers against its arm).
use d3d_core::planning::{D3dAgent, Planner};
use d3d_core::{Agent, EnvError, Estimation};
use d3d_mujoco::EnvOptions;
use d3d_nn::d3d::{D3dModel, DiffusionPlanner};
#[path = "common/expert.rs"]
mod expert;
use expert::ExpertTwin;

/// The run's planner, recording the pair its last `inverse` call acted on, and acting on an
/// injected s_{t+1} when one is set.
struct Recorder {
    inner: DiffusionPlanner,
    inject: Option<Vec<f64>>,
    last_next: Option<Vec<f64>>,
    /// Plans averaged per decision (`CLOSED_LOOP_SAMPLES`, default 1).
    samples: usize,
}

impl Planner for Recorder {
    fn horizon(&self) -> usize {
        self.inner.horizon()
    }
    fn history(&self) -> usize {
        self.inner.history()
    }
    fn plan(&mut self, hist: &[Vec<Vec<f64>>]) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
        self.inner.plan(hist)
    }
    fn plan_warm(
        &mut self,
        hist: &[Vec<Vec<f64>>],
        warm: &[Option<Vec<Vec<f64>>>],
    ) -> Result<Vec<Vec<Vec<f64>>>, EnvError> {
        // the mean of `samples` plans, state by state
        let mut mean = self.inner.plan_warm(hist, warm)?;
        for _ in 1..self.samples {
            let more = self.inner.plan_warm(hist, warm)?;
            for (m, p) in mean.iter_mut().flatten().zip(more.iter().flatten()) {
                for (x, y) in m.iter_mut().zip(p) {
                    *x += y;
                }
            }
        }
        let k = self.samples as f64;
        for x in mean.iter_mut().flatten().flatten() {
            *x /= k;
        }
        Ok(mean)
    }
    fn inverse(&mut self, pairs: &[(Vec<f64>, Vec<f64>)]) -> Result<Vec<Vec<f32>>, EnvError> {
        self.last_next = pairs.first().map(|p| p.1.clone());
        match &self.inject {
            Some(s) => {
                let pairs: Vec<_> = pairs.iter().map(|p| (p.0.clone(), s.clone())).collect();
                self.inner.inverse(&pairs)
            }
            None => self.inner.inverse(pairs),
        }
    }
}

/// Sums of a block's rows: plan→actual, plan→expert, a→expert, f(s'_e).
#[derive(Default, Clone, Copy)]
struct Acc {
    n: f64,
    sums: [f64; 4],
}

impl Acc {
    fn add(&mut self, r: &[f64; 4]) {
        self.n += 1.0;
        for (s, x) in self.sums.iter_mut().zip(r) {
            *s += x;
        }
    }
    fn line(&self, what: &str) -> String {
        let m = self.sums.map(|x| x / self.n.max(1.0));
        format!(
            "{what:>12} {:>5}  {:>11.4}  {:>11.4}  {:>9.4}  {:>8.4}",
            self.n, m[0], m[1], m[2], m[3]
        )
    }
}

/// `a-b,c,...` (inclusive ranges and single dims), each below `n`.
fn dim_list(v: &str, n: usize) -> anyhow::Result<Vec<usize>> {
    let mut dims = Vec::new();
    for part in v.split(',').filter(|p| !p.is_empty()) {
        let (a, b) = part.split_once('-').unwrap_or((part, part));
        let (a, b): (usize, usize) = (a.trim().parse()?, b.trim().parse()?);
        anyhow::ensure!(
            a <= b && b < n,
            "CLOSED_LOOP_EXPERT_DIMS: `{part}` is not a range inside 0..{n}"
        );
        dims.extend(a..=b);
    }
    Ok(dims)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let run = std::path::Path::new(args.get(1).ok_or_else(|| anyhow::anyhow!("RUN_DIR"))?);
    let episodes: u64 = args.get(2).map_or(Ok(4), |s| s.parse())?;
    let mode = args.get(3).map_or("d3d", String::as_str);
    anyhow::ensure!(
        ["d3d", "inverse-expert", "expert"].contains(&mode),
        "MODE: d3d, inverse-expert or expert, not {mode}"
    );
    let model = D3dModel::load(run, tch::Device::Cpu, false)?;
    let env_id = model.cfg.env.clone();
    let norm = model.meta.normalizer.clone();
    let mut env = d3d_mujoco::make(&env_id, &EnvOptions::default())?;
    let spec = env.spec().clone();
    let mut twin = ExpertTwin::new(&env_id)?;
    let mut planner = DiffusionPlanner::new(model);
    planner.action_bounds = Some((spec.action_low.clone(), spec.action_high.clone()));
    let expert_dims = match std::env::var("CLOSED_LOOP_EXPERT_DIMS") {
        Ok(v) => dim_list(&v, spec.act_dim)?,
        Err(_) => Vec::new(),
    };
    let samples: usize = std::env::var("CLOSED_LOOP_SAMPLES").map_or(Ok(1), |v| v.parse())?;
    anyhow::ensure!(
        samples >= 1,
        "CLOSED_LOOP_SAMPLES: at least 1, got {samples}"
    );
    let recorder = Recorder {
        inner: planner,
        inject: None,
        last_next: None,
        samples,
    };
    let mut agent = D3dAgent::new(recorder, Estimation::Iterative)?;
    tch::manual_seed(0);
    let nmse = |a: &[f64], b: &[f64]| {
        a.iter()
            .zip(b)
            .enumerate()
            .map(|(j, (x, y))| (norm.normalize_one(j, *x) - norm.normalize_one(j, *y)).powi(2))
            .sum::<f64>()
            / a.len() as f64
    };
    let amse = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| f64::from(x - y).powi(2))
            .sum::<f64>()
            / a.len() as f64
    };
    // per dimension, over every step: normalized squared error and raw absolute error of the
    // planned s_{t+1} against the expert's, and the raw error of holding s_t
    let d = spec.obs_dim;
    let (mut dim_norm, mut dim_raw, mut dim_hold) = (vec![0.0; d], vec![0.0; d], vec![0.0; d]);
    let block = 100;
    let mut blocks: Vec<Acc> = Vec::new();
    let (mut before_fall, mut rest) = (Acc::default(), Acc::default());
    println!("{env_id}, run {}, mode {mode}", run.display());
    for ep in 0..episodes {
        let mut obs = env.reset(Some(ep))?;
        twin.reset(ep)?;
        agent.reset(&[ep], std::slice::from_ref(&obs))?;
        let (mut ret, mut rows, mut fell) = (0.0, Vec::new(), false);
        // Adroit: the steps whose info["success"] is set
        let mut success_steps = None;
        for _ in 0..spec.max_episode_steps {
            let (a_e, s_e) = twin.next(env.as_ref(), &obs)?;
            agent.planner.inject = (mode == "inverse-expert").then(|| s_e.clone());
            let mut a = match mode {
                "expert" => a_e.clone(),
                _ => agent.act(&[Some(obs.clone())], &[0.0], &[true])?.remove(0),
            };
            for &j in &expert_dims {
                a[j] = a_e[j];
            }
            let step = env.step(&a)?;
            ret += step.reward;
            if let Some(s) = step.success {
                *success_steps.get_or_insert(0) += usize::from(s);
            }
            let planned = agent
                .planner
                .last_next
                .take()
                .unwrap_or_else(|| obs.clone());
            let f_e = agent
                .planner
                .inner
                .inverse(&[(obs.clone(), s_e.clone())])?
                .remove(0);
            let mut plan_expert = 0.0;
            for j in 0..d {
                let (p, e) = (planned[j], s_e[j]);
                let sq = (norm.normalize_one(j, p) - norm.normalize_one(j, e)).powi(2);
                plan_expert += sq;
                dim_norm[j] += sq;
                dim_raw[j] += (p - e).abs();
                dim_hold[j] += (obs[j] - e).abs();
            }
            rows.push([
                nmse(&planned, &step.obs),
                plan_expert / d as f64,
                amse(&a, &a_e),
                amse(&f_e, &a_e),
            ]);
            obs = step.obs;
            if step.terminated || step.truncated {
                fell = step.terminated;
                break;
            }
        }
        let len = rows.len();
        println!(
            "episode {ep}: {len} steps, return {ret:.1}{}{}",
            if fell { ", fell" } else { "" },
            success_steps.map_or(String::new(), |n| format!(", {n} success steps"))
        );
        for (t, r) in rows.iter().enumerate() {
            if blocks.len() <= t / block {
                blocks.push(Acc::default());
            }
            blocks[t / block].add(r);
            if fell && t + 30 >= len {
                before_fall.add(r);
            } else {
                rest.add(r);
            }
        }
    }
    println!(
        "{:>12} {:>5}  {:>11}  {:>11}  {:>9}  {:>8}",
        "steps", "n", "plan→actual", "plan→expert", "a→expert", "f(s'_e)"
    );
    for (i, b) in blocks.iter().enumerate() {
        println!(
            "{}",
            b.line(&format!("{}-{}", i * block, (i + 1) * block - 1))
        );
    }
    println!("{}", before_fall.line("last 30"));
    println!("{}", rest.line("other"));
    let mut worst: Vec<usize> = (0..d).collect();
    worst.sort_by(|i, j| dim_norm[*j].total_cmp(&dim_norm[*i]));
    // every step is in exactly one of the two
    let z = (before_fall.n + rest.n).max(1.0);
    let worst: Vec<String> = worst[..5.min(d)]
        .iter()
        .map(|&j| {
            format!(
                "{j}: {:.3} (raw {:.3}, hold {:.3})",
                dim_norm[j] / z,
                dim_raw[j] / z,
                dim_hold[j] / z
            )
        })
        .collect();
    println!(
        "plan→expert, worst dims (normalized MSE): {}",
        worst.join(", ")
    );
    println!(
        "plan→expert raw MAE {:.4}, holding s_t {:.4}",
        dim_raw.iter().sum::<f64>() / (z * d as f64),
        dim_hold.iter().sum::<f64>() / (z * d as f64)
    );
    Ok(())
}
