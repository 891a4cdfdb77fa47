//! The seam every algorithm implements: [`Algorithm`] (configs and presets, training into a
//! run folder, an agent from a run folder), the requests it is given, and [`Algo`], the names
//! of the algorithms d3d has. Which implementation an `Algo` is lives in [`crate::registry`].

use std::ops::ControlFlow;
use std::path::Path;

use d3d_core::{Dataset, EnvSpec};
use d3d_nn::Preset;

use crate::evaluate::{LoadOptions, LoadedAgent};
use crate::Result;

/// Every algorithm of the registry.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "lowercase")]
pub enum Algo {
    /// D3D: diffusion planner over states + inverse dynamics (the paper's method).
    D3d,
    /// Decision Transformer (Chen et al. 2021; CORL's defaults): sees the last received
    /// observation when a frame is dropped.
    Dt,
    /// DeFog (Hu et al. 2023): DT with a drop-span embedding, trained on randomly dropped
    /// frames, then fine-tuned with all but the span embedding and the head frozen.
    Defog,
    /// Behaviour cloning (CORL's BC): an MLP actor fitted to the dataset's actions; its
    /// `policy.safetensors` is a policy file for `d3d eval --policy` / `d3d collect --policy`.
    Bc,
    /// CQL (Kumar et al. 2020; CORL's defaults): conservative Q-learning on a SAC actor-critic;
    /// its `policy.safetensors` is a policy file like BC's, seeing the last received
    /// observation when a frame is dropped.
    Cql,
    /// TD3 (Fujimoto et al. 2018), trained online (`d3d train-online td3`); its policy files
    /// are the frozen baseline and the data collector.
    Td3,
    /// RLRD (Bouteiller et al. 2021): DC/AC trained online on the delay-augmented state
    /// (`d3d train-online rlrd`), under the drop rate it is evaluated at (the paper's
    /// protocol).
    Rlrd,
}

impl Algo {
    /// Every algorithm, in the order tables list them.
    pub const ALL: [Algo; 7] = [
        Algo::D3d,
        Algo::Dt,
        Algo::Defog,
        Algo::Cql,
        Algo::Bc,
        Algo::Td3,
        Algo::Rlrd,
    ];
}

/// How a new run's config is chosen: a config file, else a preset (`cpu` by default); `steps`
/// and `seed` override either. On resume the run's own config is kept (`preset` and `seed`
/// must then agree with it; `steps` may raise its length).
#[derive(Debug, Clone, Copy, Default)]
pub struct ConfigChoice<'a> {
    pub preset: Option<Preset>,
    pub file: Option<&'a Path>,
    pub steps: Option<usize>,
    pub seed: Option<u64>,
}

/// One offline training run.
#[derive(Clone)]
pub struct TrainRequest<'a> {
    /// The task (its dims are the dataset's).
    pub spec: &'a EnvSpec,
    /// Ant: the observation layout of the dataset.
    pub use_contact_forces: Option<bool>,
    pub dataset: &'a Dataset,
    /// Where the dataset came from (for messages).
    pub dataset_path: &'a Path,
    /// The run folder.
    pub out: &'a Path,
    /// Continue the run in `out` from its last checkpoint.
    pub resume: bool,
    pub config: ConfigChoice<'a>,
    pub device: tch::Device,
    /// The command line that started the run (recorded in policy files).
    pub command: String,
    /// Train on the dataset as an agent under these drops would have recorded it (the
    /// paper's protocol for offline baselines, [`d3d_core::mask_dataset`]); DT, CQL and BC.
    pub train_drop: Option<TrainDrop>,
}

/// Drops applied to an offline dataset before training: i.i.d. at `rate`, the pattern of
/// episode k drawn from (`seed`, k).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainDrop {
    pub rate: f64,
    pub seed: u64,
}

impl TrainDrop {
    /// The algorithms that take it: D3D trains on complete data by design (it fills dropped
    /// frames itself at test time), DeFog masks its own batches, TD3 trains online.
    pub fn takes(algo: Algo) -> bool {
        matches!(algo, Algo::Dt | Algo::Cql | Algo::Bc)
    }
}

/// What a progress display sees after every training step.
#[derive(Debug, Clone, Default)]
pub struct TrainProgress {
    pub step: usize,
    pub total: usize,
    /// A status line (losses), at the algorithm's interval.
    pub message: Option<String>,
}

/// The end of a training run.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps the model has now.
    pub steps: usize,
    /// One line for the user (algorithm, preset, seed, steps, where).
    pub line: String,
}

/// One algorithm: its configs and presets, its training, its agent.
pub trait Algorithm: Sync {
    fn algo(&self) -> Algo;
    /// The name as papers write it.
    fn name(&self) -> &'static str;
    /// The `algo` tag of its run folders (d3d-nn's `ALGO` constant of the algorithm).
    fn tag(&self) -> &'static str;
    /// Trained offline on a dataset by [`Algorithm::train`] (TD3: online, by `train-online`).
    fn offline(&self) -> bool {
        true
    }
    /// Checks a config file as `train` would take it for `env`, before anything runs.
    fn check_config_file(&self, env: &str, path: &Path) -> Result<()>;
    /// Whether the run in `dir` has the config a new run would get from `choice` on `env`
    /// (compared after parsing, so keys left to their defaults match).
    fn run_has_config(&self, env: &str, dir: &Path, choice: &ConfigChoice) -> Result<bool>;
    /// The steps a training into `dir` runs to, resumed where `dir` holds a run, as `train`
    /// (or `train-online`) would take `choice` on `env`: what the sweep's estimates count.
    fn train_steps(&self, env: &str, dir: &Path, choice: &ConfigChoice) -> Result<usize>;
    /// Trains into `req.out` (resuming its last checkpoint when asked), reporting progress
    /// and warnings (e.g. about the dataset) as it goes.
    fn train(
        &self,
        req: &TrainRequest,
        progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
        warn: &mut dyn FnMut(&str),
    ) -> Result<TrainSummary>;
    /// The agent of the run in `dir`, ready for [`crate::evaluate()`].
    fn load_agent(&self, dir: &Path, opts: &LoadOptions) -> Result<LoadedAgent>;
}
