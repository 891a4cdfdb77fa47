//! The algorithm registry: [`Algo`] names every algorithm d3d trains or evaluates, and
//! [`Algo::get`] gives its [`Algorithm`], the one trait through which `train`, `eval`, the
//! sweep and Python reach it. Adding an algorithm is one file under `algos/` (its config,
//! presets, training and agent, on top of d3d-nn's building blocks) and one variant here.
//!
//! A run folder's `config.toml` names its algorithm in its `algo` key; [`algo_of`] reads it,
//! and recognises the folders written before the key existed from their other keys, here only.

use std::ops::ControlFlow;
use std::path::Path;

use d3d_core::Dataset;

pub use crate::algorithm::{
    Algo, Algorithm, ConfigChoice, TrainDrop, TrainProgress, TrainRequest, TrainSummary,
};
use crate::{algos, AlgoError, Context, Result};

impl Algo {
    /// The algorithm's implementation.
    pub fn get(self) -> &'static dyn Algorithm {
        match self {
            Algo::D3d => &algos::d3d::D3D,
            Algo::Dt => &algos::dt::DT,
            Algo::Defog => &algos::dt::DEFOG,
            Algo::Bc => &algos::bc::BC,
            Algo::Cql => &algos::cql::CQL,
            Algo::Td3 => &algos::td3::TD3,
            Algo::Rlrd => &algos::rlrd::RLRD,
        }
    }

    /// The name as the papers write it (D3D, DT, DeFog, CQL, BC, TD3).
    pub fn name(self) -> &'static str {
        self.get().name()
    }

    /// The `algo` tag of its run folders and reports (`d3d`, `dt`, ...).
    pub fn tag(self) -> &'static str {
        self.get().tag()
    }

    /// The algorithm of a tag.
    pub fn from_tag(tag: &str) -> Option<Algo> {
        Self::ALL.into_iter().find(|a| a.tag() == tag)
    }
}

impl std::fmt::Display for Algo {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Trains `algo` as `req` asks, after checking that `req.out` holds no other algorithm's run.
pub fn train(
    algo: Algo,
    req: &TrainRequest,
    progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
    warn: &mut dyn FnMut(&str),
) -> Result<TrainSummary> {
    check_folder_algo(req.out, algo, "--out", &format!("--algo {}", algo.name()))?;
    let a = algo.get();
    crate::ensure!(
        a.offline(),
        "--algo {}: {} trains online; use `d3d train-online {}`",
        a.tag(),
        a.name(),
        a.tag()
    );
    let Some(drop) = req.train_drop else {
        check_dataset(req)?;
        return a.train(req, progress, warn);
    };
    crate::ensure!(
        TrainDrop::takes(algo),
        "--train-drop-rate: {} does not train on a masked dataset ({}); it is for {}",
        a.name(),
        match algo {
            Algo::D3d => "D3D trains on complete data and fills dropped frames itself",
            Algo::Defog => "DeFog drops the frames of its own batches",
            _ => "it trains online",
        },
        Algo::ALL
            .into_iter()
            .filter(|x| TrainDrop::takes(*x))
            .map(|x| x.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let config = d3d_core::DropConfig {
        model: d3d_core::DropModel::bernoulli(drop.rate),
        seed: drop.seed,
    };
    let (masked, fraction) = d3d_core::mask_dataset(req.dataset, &config)
        .map_err(|e| AlgoError::input(format!("--train-drop-rate: {e}")))?;
    let masked_req = TrainRequest {
        dataset: &masked,
        ..req.clone()
    };
    check_dataset(&masked_req)?;
    warn(&format!(
        "training on {} with {:.1}% of its observations dropped (rate {}, seed {})",
        req.dataset_path.display(),
        100.0 * fraction,
        drop.rate,
        drop.seed
    ));
    a.train(&masked_req, progress, warn)
}

/// An offline training from files: what `d3d train` and Python's `d3d.train` ask for.
pub struct TrainJob<'a> {
    pub algo: Algo,
    /// Gymnasium ID (Ant-v4: its observation layout follows the dataset's dims).
    pub env: &'a str,
    /// A D4RL HDF5 file or a Minari dataset folder.
    pub dataset: &'a Path,
    pub out: &'a Path,
    pub resume: bool,
    pub config: ConfigChoice<'a>,
    pub device: tch::Device,
    /// How the run was started, for its files.
    pub command: String,
    pub train_drop: Option<TrainDrop>,
}

/// Reads `job`'s dataset, checks it against its task and [`train`]s.
pub fn train_job(
    job: &TrainJob,
    progress: &mut dyn FnMut(&TrainProgress) -> ControlFlow<()>,
    warn: &mut dyn FnMut(&str),
) -> Result<TrainSummary> {
    if let Some(s) = job.config.steps {
        crate::ensure!(s > 0, "--steps: must be at least 1");
    }
    let flag = || format!("--dataset {}", job.dataset.display());
    let (ds, _) = d3d_data::read_any(job.dataset)
        .map_err(|e| AlgoError::input(format!("{}: {e}", flag())))?;
    let defaults = d3d_mujoco::EnvOptions::default();
    let opts = d3d_mujoco::options_for_dims(job.env, &defaults, ds.obs_dim, ds.act_dim)
        .context_with(|| "--env")?
        .unwrap_or_default();
    let env = d3d_mujoco::make(job.env, &opts).context_with(|| "--env")?;
    let spec = env.spec().clone();
    crate::ensure!(
        ds.obs_dim == spec.obs_dim && ds.act_dim == spec.act_dim,
        "{}: {}/{} obs/act dims, but {} has {}/{}",
        flag(),
        ds.obs_dim,
        ds.act_dim,
        spec.id,
        spec.obs_dim,
        spec.act_dim
    );
    let req = TrainRequest {
        spec: &spec,
        use_contact_forces: opts.use_contact_forces,
        dataset: &ds,
        dataset_path: job.dataset,
        out: job.out,
        resume: job.resume,
        config: job.config,
        device: job.device,
        command: job.command.clone(),
        train_drop: job.train_drop,
    };
    train(job.algo, &req, progress, warn)
}

/// `dataset.json` of a run folder: the data it trains on, so a resume on other data is refused.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DatasetRecord {
    /// The path it was given as.
    pub path: String,
    pub transitions: usize,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// FNV-1a over the observations, actions, rewards and episode ends (after the masking).
    pub fingerprint: String,
    /// The drops the data were masked with before training (`--train-drop-rate`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_drop: Option<TrainDrop>,
}

/// The file of [`DatasetRecord`] in a run folder.
pub const DATASET_FILE: &str = "dataset.json";

impl DatasetRecord {
    pub fn of(path: &Path, ds: &Dataset, train_drop: Option<TrainDrop>) -> Self {
        let mut h = crate::FNV_OFFSET;
        for x in ds.observations.iter().chain(&ds.actions).chain(&ds.rewards) {
            h = crate::fnv1a(h, &x.to_bits().to_le_bytes());
        }
        for (t, o) in ds.terminals.iter().zip(&ds.timeouts) {
            h = crate::fnv1a(h, &[u8::from(*t) | (u8::from(*o) << 1)]);
        }
        Self {
            path: path.display().to_string(),
            transitions: ds.len(),
            obs_dim: ds.obs_dim,
            act_dim: ds.act_dim,
            fingerprint: format!("{h:016x}"),
            train_drop,
        }
    }
}

/// A resumed run must see the data it was trained on: `dataset.json` records it when a run
/// starts (or, for a run from before the file, when it is first resumed).
fn check_dataset(req: &TrainRequest) -> Result<()> {
    let file = req.out.join(DATASET_FILE);
    let existing_run = req.out.join(d3d_nn::d3d::CONFIG_FILE).is_file();
    if existing_run && !req.resume {
        // the training refuses it ("already holds a run"): leave the folder as it is
        return Ok(());
    }
    // one pass over the arrays, only where it is compared or recorded
    let now = DatasetRecord::of(req.dataset_path, req.dataset, req.train_drop);
    if req.resume && file.is_file() {
        let text = std::fs::read_to_string(&file)
            .map_err(|e| AlgoError::input(format!("{}: cannot read: {e}", file.display())))?;
        let saved: DatasetRecord = serde_json::from_str(&text).map_err(|e| {
            AlgoError::input(format!("{}: not a dataset record: {e}", file.display()))
        })?;
        let said = |d: Option<TrainDrop>| {
            d.map_or("without --train-drop-rate".to_string(), |d| {
                format!("with --train-drop-rate {} (seed {})", d.rate, d.seed)
            })
        };
        crate::ensure!(
            saved.train_drop == now.train_drop,
            "--train-drop-rate: the run in --out {} was trained {}; resume it the same way",
            req.out.display(),
            said(saved.train_drop)
        );
        crate::ensure!(
            saved.fingerprint == now.fingerprint,
            "--dataset {}: the run in --out {} was trained on {} ({} transitions), not on this \
             data ({} transitions); resume with the same dataset, or train into another --out",
            req.dataset_path.display(),
            req.out.display(),
            saved.path,
            saved.transitions,
            now.transitions
        );
        return Ok(());
    }
    let text = serde_json::to_string_pretty(&now).map_err(AlgoError::input)?;
    d3d_core::fsx::write_atomic(&file, text.as_bytes())
        .map_err(|e| AlgoError::input(format!("{}: {e}", file.display())))
}

/// The agent of the run folder `dir`, whatever algorithm made it ([`algo_of`]); a run trained
/// on masked data (`--train-drop-rate`) says so in its report's `train_drop` key.
pub fn load_run(dir: &Path, opts: &crate::evaluate::LoadOptions) -> Result<crate::LoadedAgent> {
    let algo = algo_of(dir).context_with(|| format!("--run {}", dir.display()))?;
    let mut agent = algo.get().load_agent(dir, opts)?;
    let record = std::fs::read_to_string(dir.join(DATASET_FILE))
        .ok()
        .and_then(|t| serde_json::from_str::<DatasetRecord>(&t).ok());
    if let Some(d) = record.and_then(|r| r.train_drop) {
        agent
            .extra
            .insert("train_drop".into(), serde_json::json!(d));
    }
    Ok(agent)
}

/// Refuses a folder that already holds a run of another algorithm than `algo` (`what` names
/// the folder's flag, `wanted` what was asked for); an empty or new folder passes.
pub fn check_folder_algo(dir: &Path, algo: Algo, what: &str, wanted: &str) -> Result<()> {
    if !dir.join(d3d_nn::d3d::CONFIG_FILE).is_file() {
        return Ok(());
    }
    let kind = algo_of(dir)?;
    crate::ensure!(
        kind == algo,
        "{what} {}: holds a {} run, not {wanted}",
        dir.display(),
        kind.name()
    );
    Ok(())
}

/// Which algorithm made the run folder `dir`: its `config.toml`'s `algo` key, or, in folders
/// written before that key, what the other keys show.
pub fn algo_of(dir: &Path) -> Result<Algo> {
    let path = dir.join(d3d_nn::d3d::CONFIG_FILE);
    let p = path.display();
    let text = std::fs::read_to_string(&path).map_err(|e| {
        AlgoError::input(format!(
            "{p}: cannot read (not a `d3d train` run folder): {e}"
        ))
    })?;
    let table: toml::Table = toml::from_str(&text)
        .map_err(|e| AlgoError::input(format!("{p}: not a run config: {e}")))?;
    match table.get(d3d_nn::run::ALGO_KEY) {
        Some(toml::Value::String(tag)) => Algo::from_tag(tag).ok_or_else(|| {
            AlgoError::input(format!(
                "{p}: algo = \"{tag}\" is none of {}",
                Algo::ALL.map(|a| a.tag()).join(", ")
            ))
        }),
        Some(other) => Err(AlgoError::input(format!(
            "{p}: algo must be a string, not {other}"
        ))),
        None => legacy_algo(&table).ok_or_else(|| {
            AlgoError::input(format!("{p}: not a D3D, DT/DeFog, BC or TD3 run config"))
        }),
    }
}

/// The algorithm of a config without an `algo` key, from the keys only it has.
fn legacy_algo(table: &toml::Table) -> Option<Algo> {
    if table.contains_key("horizon") && table.contains_key("diffusion_steps") {
        Some(Algo::D3d)
    } else if table.contains_key("context") {
        Some(match table.get("drop_span_embedding") {
            Some(toml::Value::Boolean(true)) => Algo::Defog,
            _ => Algo::Dt,
        })
    } else if table.contains_key("td3") && table.contains_key("eval_interval") {
        Some(Algo::Td3)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_are_the_serde_names_and_round_trip() {
        for a in Algo::ALL {
            let json = serde_json::to_string(&a).unwrap_or_default();
            assert_eq!(json, format!("\"{}\"", a.tag()), "{a:?}");
            assert_eq!(Algo::from_tag(a.tag()), Some(a));
            assert_eq!(a.get().algo(), a);
        }
        assert_eq!(Algo::from_tag("ppo"), None);
    }

    /// `train_steps` is the length training takes: the preset's (DT and DeFog with their
    /// fine-tuning), `steps` in place of the masked phase's, a resumed run's own config.
    #[test]
    fn train_steps_are_the_lengths_training_takes() {
        use d3d_nn::Preset;
        let env = "Hopper-v4";
        let dir = tempfile::tempdir().expect("tempdir");
        let fresh = dir.path().join("none");
        let choice = |steps| ConfigChoice {
            preset: Some(Preset::Tiny),
            file: None,
            steps,
            seed: Some(0),
        };
        let steps = |a: Algo, dir: &Path, n: Option<usize>| {
            a.get().train_steps(env, dir, &choice(n)).expect("steps")
        };
        let defog = d3d_nn::dt::DtConfig::preset(Preset::Tiny, env, true);
        assert!(defog.finetune_steps > 0);
        let expected = [
            (Algo::D3d, Preset::Tiny.config(env).train_steps, 0),
            (Algo::Defog, defog.train_steps, defog.finetune_steps),
            (
                Algo::Bc,
                d3d_nn::bc::BcConfig::preset(Preset::Tiny, env).train_steps,
                0,
            ),
            (
                Algo::Cql,
                d3d_nn::cql::CqlConfig::preset(Preset::Tiny, env).train_steps,
                0,
            ),
        ];
        for (a, train, finetune) in expected {
            assert_eq!(steps(a, &fresh, None), train + finetune, "{a:?}");
            assert_eq!(steps(a, &fresh, Some(7)), 7 + finetune, "{a:?}");
        }
        let rlrd = d3d_nn::rlrd::RlrdRunConfig::preset(Preset::Tiny, env, 0.0).steps;
        assert_eq!(steps(Algo::Rlrd, &fresh, None), rlrd);
        assert_eq!(steps(Algo::Rlrd, &fresh, Some(9)), 9);
        assert_eq!(
            steps(Algo::Td3, &fresh, None),
            d3d_nn::online::DEFAULT_STEPS
        );
        // a run's own config decides once there is one
        let mut own = Preset::Tiny.config(env);
        own.train_steps = 77;
        let run = folder(&d3d_nn::run::tagged_toml("d3d", &own).expect("toml"));
        assert_eq!(steps(Algo::D3d, run.path(), None), 77);
        assert_eq!(steps(Algo::D3d, run.path(), Some(99)), 99);
    }

    fn folder(config: &str) -> tempfile::TempDir {
        let dir = tempfile::tempdir().expect("tempdir");
        std::fs::write(dir.path().join("config.toml"), config).expect("write");
        dir
    }

    #[test]
    fn the_algo_key_decides_and_old_folders_are_recognised() {
        let cases = [
            ("algo = \"defog\"\ncontext = 20\n", Algo::Defog),
            ("algo = \"td3\"\n", Algo::Td3),
            ("algo = \"rlrd\"\n", Algo::Rlrd),
            (
                "env = \"Hopper-v4\"\nhorizon = 32\ndiffusion_steps = 100\n",
                Algo::D3d,
            ),
            ("context = 20\ndrop_span_embedding = false\n", Algo::Dt),
            ("context = 20\ndrop_span_embedding = true\n", Algo::Defog),
            ("algo = \"bc\"\nhidden = [256]\n", Algo::Bc),
            (
                "env = \"Hopper-v4\"\neval_interval = 5000\n[td3]\ntau = 0.005\n",
                Algo::Td3,
            ),
        ];
        for (text, want) in cases {
            let dir = folder(text);
            assert_eq!(algo_of(dir.path()).ok(), Some(want), "{text}");
        }
        for (text, says) in [
            (
                "algo = \"ppo\"\n",
                "algo = \"ppo\" is none of d3d, dt, defog, cql, bc, td3",
            ),
            ("algo = 3\n", "algo must be a string"),
            (
                "env = \"Hopper-v4\"\n",
                "not a D3D, DT/DeFog, BC or TD3 run config",
            ),
            ("[[[", "not a run config"),
        ] {
            let dir = folder(text);
            let e = algo_of(dir.path())
                .err()
                .map(|e| e.to_string())
                .unwrap_or_default();
            assert!(e.contains(says), "{text}: {e}");
        }
        let none = tempfile::tempdir().expect("tempdir");
        let e = algo_of(none.path())
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("not a `d3d train` run folder"), "{e}");
    }

    #[test]
    fn a_folder_of_another_algorithm_is_refused() {
        let dir = folder("algo = \"d3d\"\n");
        let e = check_folder_algo(dir.path(), Algo::Td3, "--out", "a TD3 run")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.contains("holds a D3D run, not a TD3 run"), "{e}");
        assert!(check_folder_algo(dir.path(), Algo::D3d, "--out", "-").is_ok());
        let empty = tempfile::tempdir().expect("tempdir");
        assert!(check_folder_algo(empty.path(), Algo::Td3, "--out", "-").is_ok());
    }
}
