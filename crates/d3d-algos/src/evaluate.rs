//! Evaluation under the RDMDP frame-drop protocol (paper eq. 1-2) as one library call: a
//! [`LoadedAgent`] (from a run folder through the registry, a policy file, or any
//! [`EvalAgent`]) and an [`EvalSpec`] (task, drop models, estimation modes, episodes, seed) in,
//! an [`EvalReport`] out. The episodes of a setting run batched (one network batch per step,
//! the simulators stepped across threads); every setting starts from its own seed, so its
//! result does not depend on which settings ran before it.

use std::collections::BTreeMap;
use std::path::Path;

use d3d_core::{
    run_episodes, Agent, DropConfig, DropModel, EnvError, EnvSpec, Estimation, FrameDrop, HoldLast,
    RandomAgent, SettingResult,
};
use d3d_mujoco::{EnvOptions, MujocoTask};
use d3d_nn::dapg::{DapgAction, DapgAgent, DapgPolicy};
use d3d_nn::diffusion::{Sampler, WarmStartConfig};
use d3d_nn::policy::ActorPolicy;

use crate::report::EvalReport;
use crate::{AlgoError, Context, Result};

/// How `load_agent` builds the agent: the device, and D3D's sampling overrides (refused by
/// the other algorithms).
#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub device: tch::Device,
    /// D3D: the normalized return R(τ) to condition on, in [0, 1.5] (None: the run's).
    pub target_return: Option<f64>,
    /// D3D: the sampler (None: the run's).
    pub sampler: Option<Sampler>,
    /// D3D: the warm start, `Some(None)` for off (None: the run's).
    pub warm_start: Option<Option<WarmStartConfig>>,
    /// D3D: inpaint at most this many states, in 1..=C (None: the run's C).
    pub history: Option<usize>,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            device: tch::Device::Cpu,
            target_return: None,
            sampler: None,
            warm_start: None,
            history: None,
        }
    }
}

impl LoadOptions {
    /// Refuses D3D's sampling options for an algorithm that has none (`why` says which).
    pub fn no_planner_options(&self, why: impl std::fmt::Display) -> Result<()> {
        crate::ensure!(
            self.target_return.is_none()
                && self.sampler.is_none()
                && self.warm_start.is_none()
                && self.history.is_none(),
            "--target-return/--sampler/--warm-start/--history: D3D's; {why}"
        );
        Ok(())
    }
}

/// An agent the evaluator can run one setting at a time.
pub trait EvalAgent {
    /// The estimation modes it can run (every baseline: `hold` only).
    fn estimations(&self) -> &[Estimation] {
        &[Estimation::Hold]
    }
    /// Whether its actions depend on the delivered rewards (DT and DeFog: the return to go), so
    /// a caller stepping it by hand must pass them.
    fn reads_rewards(&self) -> bool {
        false
    }
    /// The env's action bounds, for an agent that clamps its actions to them.
    fn set_action_bounds(&mut self, _low: &[f32], _high: &[f32]) {}
    /// Starts one setting: `estimation` (one of [`Self::estimations`]), its randomness drawn
    /// from `seed`, the setting's own. Deterministic agents need nothing.
    fn setting(&mut self, _estimation: Estimation, _seed: u64) -> Result<()> {
        Ok(())
    }
    /// The batched agent of the current setting (its state carries over between calls).
    fn agent(&mut self) -> &mut dyn Agent;
}

/// A deterministic agent that sees the last received observation at a dropped frame.
pub struct Hold<A: Agent>(pub HoldLast<A>);

impl<A: Agent> Hold<A> {
    pub fn new(agent: A) -> Self {
        Self(HoldLast::new(agent))
    }
}

impl<A: Agent> EvalAgent for Hold<A> {
    fn agent(&mut self) -> &mut dyn Agent {
        &mut self.0
    }
}

/// Which task an agent runs on, and how a requested task is checked against it.
#[derive(Debug, Clone, PartialEq)]
pub enum EnvRule {
    /// A run's model: only its own env, in the observation layout of its dims.
    Run { env: String },
    /// A policy file (TD3, BC): its env unless another is asked for; dims must fit.
    Policy { env: String },
    /// Any env (the random agent); Hopper-v4 unless another is asked for.
    Any,
}

/// An agent ready for evaluation, with what the report says of it.
pub struct LoadedAgent {
    /// The report's `algo` (the registry tag, or `random`).
    pub algo: String,
    /// The method's name as papers write it (D3D, DT, TD3, ...).
    pub name: String,
    /// How it names itself in messages (`--run DIR`, `--policy`).
    pub origin: String,
    pub env_rule: EnvRule,
    /// Observation / action dims (None: any, the random agent).
    pub dims: Option<(usize, usize)>,
    /// Ant: the observation layout the policy was trained in.
    pub use_contact_forces: Option<bool>,
    /// One line saying what runs (e.g. `D3D run DIR, target return 0.9, sampler ddim:5`).
    pub summary: String,
    /// The algorithm's own report keys.
    pub extra: BTreeMap<String, serde_json::Value>,
    pub agent: Box<dyn EvalAgent>,
}

impl LoadedAgent {
    /// A frozen policy file (`NAME.safetensors` + `NAME.json`: TD3's, or a BC run's) that holds
    /// the last received observation; `algo` / `name` say whose it is.
    pub fn policy_file(
        path: &Path,
        algo: &str,
        name: &str,
        origin: &str,
        device: tch::Device,
    ) -> Result<Self> {
        let policy = ActorPolicy::load(path, device)
            .context_with(|| format!("{origin} {}", path.display()))?;
        let meta = policy.meta.clone();
        let mut extra = BTreeMap::new();
        extra.insert("policy".into(), path.display().to_string().into());
        Ok(Self {
            algo: algo.into(),
            name: name.into(),
            origin: origin.into(),
            env_rule: EnvRule::Policy {
                env: meta.env.clone(),
            },
            dims: Some((meta.obs_dim, meta.act_dim)),
            use_contact_forces: meta.use_contact_forces,
            summary: format!("{name} policy {}", path.display()),
            extra,
            agent: Box::new(Hold::new(policy)),
        })
    }

    /// A DAPG expert of an Adroit task (a JSON export, `policies/adroit-dapg/`) for `env`,
    /// acting with its mean or sampled action clipped to the env's bounds; it holds the last
    /// received observation at a dropped frame. [`EnvBinding::new`] checks its dims.
    pub fn dapg(path: &Path, action: DapgAction, env: &str) -> Result<Self> {
        let policy =
            DapgPolicy::load(path).context_with(|| format!("--policy {}", path.display()))?;
        let mut extra = BTreeMap::new();
        extra.insert("policy".into(), path.display().to_string().into());
        let how = match action {
            DapgAction::Mean => "mean",
            DapgAction::Sample => "sampled",
        };
        extra.insert("dapg_action".into(), how.into());
        Ok(Self {
            algo: "dapg".into(),
            name: "DAPG".into(),
            origin: "--policy".into(),
            env_rule: EnvRule::Policy { env: env.into() },
            dims: Some((policy.obs_dim, policy.act_dim)),
            use_contact_forces: None,
            summary: format!("DAPG policy {} ({how} action)", path.display()),
            extra,
            agent: Box::new(Dapg(HoldLast::new(DapgAgent::new(policy, action)))),
        })
    }

    /// Uniform random actions on whatever env it is bound to ([`EnvBinding::new`]).
    pub fn random() -> Self {
        let mut extra = BTreeMap::new();
        extra.insert("policy".into(), "random".into());
        Self {
            algo: "random".into(),
            name: "random".into(),
            origin: "--policy".into(),
            env_rule: EnvRule::Any,
            dims: None,
            use_contact_forces: None,
            summary: "random policy random".into(),
            extra,
            agent: Box::new(RandomPlaceholder),
        }
    }
}

/// A DAPG agent that holds the last received observation and clips to the env's bounds.
struct Dapg(HoldLast<DapgAgent>);

impl EvalAgent for Dapg {
    fn set_action_bounds(&mut self, low: &[f32], high: &[f32]) {
        self.0.inner.action_bounds = Some((low.to_vec(), high.to_vec()));
    }

    fn agent(&mut self) -> &mut dyn Agent {
        &mut self.0
    }
}

/// The random agent before it knows its env (replaced by [`EnvBinding::new`]).
struct RandomPlaceholder;

impl EvalAgent for RandomPlaceholder {
    fn setting(&mut self, _: Estimation, _: u64) -> Result<()> {
        Err(AlgoError::input("the random agent was not bound to an env"))
    }
    fn agent(&mut self) -> &mut dyn Agent {
        self
    }
}

impl Agent for RandomPlaceholder {
    fn reset(&mut self, _: &[u64], _: &[Vec<f64>]) -> std::result::Result<(), EnvError> {
        Err(EnvError::Invalid(
            "the random agent was not bound to an env".into(),
        ))
    }
    fn act(
        &mut self,
        _: &[Option<Vec<f64>>],
        _: &[f64],
        _: &[bool],
    ) -> std::result::Result<Vec<Vec<f32>>, EnvError> {
        Err(EnvError::Invalid(
            "the random agent was not bound to an env".into(),
        ))
    }
}

/// The task an evaluation runs on: its ID, options and spec.
#[derive(Debug, Clone)]
pub struct EnvBinding {
    pub id: String,
    pub opts: EnvOptions,
    pub spec: EnvSpec,
}

impl EnvBinding {
    /// The env for `agent`: `env` (None: the agent's own) with `use_contact_forces` (None: the
    /// agent's layout), checked against the agent's dims; the random agent gets its action
    /// space here.
    pub fn new(
        agent: &mut LoadedAgent,
        env: Option<&str>,
        use_contact_forces: Option<bool>,
    ) -> Result<Self> {
        let flag = EnvOptions { use_contact_forces };
        let binding = match &agent.env_rule {
            EnvRule::Run { env: run_env } => {
                let (obs_dim, act_dim) = agent.dims.unwrap_or_default();
                let id = env.unwrap_or(run_env).to_string();
                crate::ensure!(
                    &id == run_env,
                    "{}: the run is for {run_env}, not --env {id}",
                    agent.origin
                );
                // a model of an Ant trained on contact-force observations runs in that layout
                let opts = d3d_mujoco::options_for_dims(&id, &flag, obs_dim, act_dim)
                    .context_with(|| "--env")?
                    .unwrap_or(flag);
                let spec = Self::spec(&id, &opts)?;
                crate::ensure!(
                    obs_dim == spec.obs_dim && act_dim == spec.act_dim,
                    "{}: the model has {obs_dim}/{act_dim} obs/act dims, {} has {}/{}",
                    agent.origin,
                    spec.id,
                    spec.obs_dim,
                    spec.act_dim
                );
                Self { id, opts, spec }
            }
            EnvRule::Policy { env: own } => {
                let id = env.unwrap_or(own).to_string();
                let opts = EnvOptions {
                    use_contact_forces: use_contact_forces.or(agent.use_contact_forces),
                };
                let spec = Self::spec(&id, &opts)?;
                let (obs_dim, act_dim) = agent.dims.unwrap_or_default();
                crate::ensure!(
                    obs_dim == spec.obs_dim && act_dim == spec.act_dim,
                    "{}: made for {own} ({obs_dim}/{act_dim} dims), not {} ({}/{})",
                    agent.origin,
                    spec.id,
                    spec.obs_dim,
                    spec.act_dim
                );
                Self { id, opts, spec }
            }
            EnvRule::Any => {
                let id = env.unwrap_or("Hopper-v4").to_string();
                let spec = Self::spec(&id, &flag)?;
                agent.agent = Box::new(Hold::new(RandomAgent::new(&spec)));
                Self {
                    id,
                    opts: flag,
                    spec,
                }
            }
        };
        agent
            .agent
            .set_action_bounds(&binding.spec.action_low, &binding.spec.action_high);
        Ok(binding)
    }

    fn spec(id: &str, opts: &EnvOptions) -> Result<EnvSpec> {
        Ok(d3d_mujoco::make(id, opts)
            .context_with(|| "--env")?
            .spec()
            .clone())
    }

    /// `n` fresh envs behind the drop wrapper with `model`, drop seed `seed`.
    pub fn make(
        &self,
        model: &DropModel,
        seed: u64,
        n: usize,
    ) -> Result<Vec<FrameDrop<Box<dyn MujocoTask>>>> {
        (0..n)
            .map(|_| {
                let env = d3d_mujoco::make(&self.id, &self.opts)?;
                let cfg = DropConfig {
                    model: model.clone(),
                    seed,
                };
                FrameDrop::new(env, cfg).map_err(|e| AlgoError::input(e.to_string()))
            })
            .collect()
    }
}

/// What to evaluate: the settings are every drop model × every estimation mode the agent has
/// of `estimations` (`hold` for agents with no other).
#[derive(Debug, Clone)]
pub struct EvalSpec {
    pub env: EnvBinding,
    /// One drop model per drop rate, validated.
    pub drops: Vec<DropModel>,
    /// The drop model's name in the report (`bernoulli`, `gilbertelliott`).
    pub drop_model: String,
    pub estimations: Vec<Estimation>,
    /// Episodes per setting (episode i has seed `seed + i`).
    pub episodes: usize,
    pub seed: u64,
    /// The report's `label` and `dataset`.
    pub label: Option<String>,
    pub dataset: Option<String>,
}

impl EvalSpec {
    /// The estimation modes `agent` runs under this spec.
    pub fn modes(&self, agent: &LoadedAgent) -> Vec<Estimation> {
        let has = agent.agent.estimations();
        if has == [Estimation::Hold] {
            return vec![Estimation::Hold];
        }
        self.estimations
            .iter()
            .copied()
            .filter(|e| has.contains(e))
            .collect()
    }

    /// Env steps of the whole evaluation at most (for progress bars).
    pub fn max_steps(&self, agent: &LoadedAgent) -> usize {
        self.drops.len() * self.modes(agent).len() * self.episodes * self.env.spec.max_episode_steps
    }
}

/// What a progress display sees.
pub trait EvalProgress {
    /// A setting starts (`what`: e.g. `Hopper-v4 D3D iterative μ=0.4`).
    fn setting(&mut self, _what: &str) {}
    /// `n` more env steps ran.
    fn steps(&mut self, _n: usize) {}
    /// Checked after every batched step: `Some(why)` stops the evaluation with an error (an
    /// interrupt the front end saw, e.g. Ctrl-C in Python).
    fn stop(&mut self) -> Option<String> {
        None
    }
}

/// No progress display.
impl EvalProgress for () {}

/// The seed of one setting: a hash of (eval seed, drop rate, estimation), so every setting is
/// reproducible on its own.
pub fn setting_seed(seed: u64, rate: f64, estimation: Estimation) -> u64 {
    let h = crate::FNV_OFFSET ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let h = crate::fnv1a(h, &rate.to_bits().to_le_bytes());
    crate::fnv1a(h, estimation.name().as_bytes()) & (i64::MAX as u64)
}

/// Episodes of a setting that run batched at once (one env each); more run in turn, so memory
/// does not grow with `--episodes` beyond the report's per-episode lines.
pub const MAX_BATCH: usize = 256;

/// The most episodes per setting (the report keeps a line per episode).
pub const MAX_EPISODES: usize = 1_000_000;

/// Runs every setting of `spec` with `agent` and returns the report.
pub fn evaluate(
    agent: &mut LoadedAgent,
    spec: &EvalSpec,
    progress: &mut dyn EvalProgress,
) -> Result<EvalReport> {
    crate::ensure!(
        (1..=MAX_EPISODES).contains(&spec.episodes),
        "--episodes: must be 1 to {MAX_EPISODES}"
    );
    let modes = spec.modes(agent);
    crate::ensure!(
        !modes.is_empty(),
        "--estimation: {} runs only {}",
        agent.name,
        agent
            .agent
            .estimations()
            .iter()
            .map(|e| e.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let seeds: Vec<u64> = (0..spec.episodes as u64).map(|i| spec.seed + i).collect();
    let several = agent.agent.estimations().len() > 1;
    let env = &spec.env;
    let mut results = Vec::new();
    for model in &spec.drops {
        let rate = model.rate();
        for &est in &modes {
            let what = if several {
                format!("{} {} {} μ={rate}", env.spec.id, agent.name, est.name())
            } else {
                format!("{} {} μ={rate}", env.spec.id, agent.name)
            };
            progress.setting(&what);
            agent
                .agent
                .setting(est, setting_seed(spec.seed, rate, est))?;
            let a = agent.agent.agent();
            // at most MAX_BATCH envs exist at once, however many episodes are asked for
            let mut episodes = Vec::with_capacity(spec.episodes.min(MAX_BATCH));
            for chunk in seeds.chunks(MAX_BATCH) {
                let mut envs = env.make(model, spec.seed, chunk.len())?;
                episodes.extend(run_episodes(&mut envs, &mut *a, chunk, |running| {
                    progress.steps(running);
                    match progress.stop() {
                        Some(why) => Err(EnvError::Invalid(why)),
                        None => Ok(()),
                    }
                })?);
            }
            results.push(SettingResult::new(&env.spec.id, rate, est, episodes));
        }
    }
    Ok(EvalReport {
        env: env.spec.id.clone(),
        algo: agent.algo.clone(),
        label: spec.label.clone(),
        dataset: spec.dataset.clone(),
        drop_model: Some(spec.drop_model.clone()),
        seed: Some(spec.seed),
        episodes: Some(spec.episodes),
        mkl_cbwr: crate::runtime::mkl_cbwr(),
        results,
        extra: agent.extra.clone(),
    })
}
