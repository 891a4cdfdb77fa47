//! Online TD3 training (sfujim/TD3 `main.py` protocol): uniform random actions for the first
//! `start_steps`, then π(s) + N(0, σ·half-range) clipped to the bounds; one update per env step
//! after `start_steps`; `not_done` is 0 only on `terminated` (a time limit bootstraps).
//!
//! A run folder holds `config.toml`, `metrics.jsonl` (namespaced keys: `eval/return_mean`,
//! `eval/success_rate` on Adroit, `train/critic_loss`, ...), `checkpoints.jsonl` (one line per
//! saved policy with its evaluated return and, on Adroit, success rate),
//! `policy_<step>.safetensors` + `.json` at fixed intervals, and `state/` (all four
//! networks, both optimizers' Adam moments, the replay buffer and the RNG) so a killed run
//! resumes from its last checkpoint. What does not carry over on resume: the episode in
//! progress (the env restarts with a fresh reset), libtorch's generator behind the
//! target-smoothing noise (reseeded with the run's seed), and Adam's moments of runs saved before
//! `state/optim.safetensors` existed (they restart from zero). A run whose
//! `state/replay.safetensors` is missing (the buffer is large; nets and state are small enough to
//! keep) resumes with an empty buffer, refilled by the current policy for 10k steps first.
//!
//! [`export_replay`] reads a run folder's buffer back as a D4RL dataset, every transition the
//! run collected in order (D4RL's "replay" datasets); it refuses a run whose buffer lost some
//! (a resume that refilled it, or more steps than the buffer holds).

use std::path::{Path, PathBuf};
use std::time::Instant;

use d3d_core::{
    run_episodes, scores, Agent, Dataset, DropConfig, DropModel, Env, EnvError, FrameDrop, MeanCi,
    SettingResult,
};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use tch::Device;

use crate::policy::{write_meta, PolicyMeta};
use crate::replay::ReplayBuffer;
use crate::td3::{rng, Td3, Td3Config, Td3Losses};
use crate::training::ControlFlow;
pub use crate::training::TrainError;
pub(crate) use crate::training::{append_jsonl, run_err, truncate_jsonl, write_atomic};
use crate::NnError;

/// The `algo` tag of a TD3 run folder's `config.toml`.
pub const ALGO: &str = "td3";

/// `d3d train-online td3`'s steps when none are given (sfujim/TD3's 1M).
pub const DEFAULT_STEPS: usize = 1_000_000;

/// Everything that defines an online run (saved as `config.toml`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OnlineConfig {
    /// Gymnasium ID.
    pub env: String,
    /// Ant: the contact-force observation (Ant-v4: 111 dims, as D4RL's ant).
    pub use_contact_forces: Option<bool>,
    /// Total environment steps.
    pub steps: usize,
    pub seed: u64,
    /// Evaluate (deterministic policy, no drops) every this many steps.
    pub eval_interval: usize,
    pub eval_episodes: usize,
    /// Save a policy (and the resume state) every this many steps.
    pub checkpoint_interval: usize,
    pub td3: Td3Config,
}

/// What a progress callback sees.
#[derive(Debug, Clone, Default)]
pub struct Progress {
    pub step: usize,
    pub total: usize,
    pub last_eval: Option<f64>,
    pub episode_return: Option<f64>,
    pub critic_loss: Option<f64>,
}

/// One line of `checkpoints.jsonl`.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CheckpointRecord {
    pub step: usize,
    pub file: String,
    pub eval_return_mean: f64,
    pub eval_return_ci95: f64,
    pub eval_normalized: Option<f64>,
    /// Adroit: the fraction of evaluation episodes that ended in success (`None` where the
    /// task defines no success).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_success_rate: Option<f64>,
}

/// Both optimizers' Adam moments in `state/`.
const OPTIM_FILE: &str = "optim.safetensors";

/// Transitions collected with the current policy before updates resume, when a run resumes
/// without its replay buffer.
const REFILL_STEPS: usize = 10_000;

/// Resume state (`state/state.json`).
#[derive(serde::Serialize, serde::Deserialize)]
struct ResumeState {
    step: usize,
    updates: usize,
    episodes: usize,
    rng: ChaCha8Rng,
    /// The step from which the replay buffer holds every transition: 0, or the step of a resume
    /// that found no `replay.safetensors` and refilled the buffer.
    #[serde(default)]
    replay_since: usize,
}

/// The TD3 actor as a batched evaluation agent.
struct Greedy<'a>(&'a Td3);

impl Agent for Greedy<'_> {
    fn reset(&mut self, _: &[u64], _: &[Vec<f64>]) -> Result<(), EnvError> {
        Ok(())
    }
    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _: &[f64],
        _: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let batch = crate::policy::zero_filled(obs, self.0.obs_dim);
        self.0
            .act(&batch)
            .map_err(|e| EnvError::Invalid(format!("policy: {e}")))
    }
}

/// Evaluation seeds, apart from the training episodes'.
pub(crate) fn eval_seeds(n: usize) -> Vec<u64> {
    (0..n as u64).map(|i| 1_000_000 + i).collect()
}

/// Deterministic evaluation without drops, one episode per env: returns, and the success rate
/// where the task defines success (Adroit).
pub fn evaluate<E: Env>(td3: &Td3, envs: Vec<E>) -> Result<SettingResult, TrainError> {
    let id = envs
        .first()
        .map(|e| e.spec().id.clone())
        .unwrap_or_default();
    let cfg = DropConfig {
        model: DropModel::bernoulli(0.0),
        seed: 0,
    };
    let mut wrapped = envs
        .into_iter()
        .map(|e| FrameDrop::new(e, cfg.clone()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| TrainError::Env(EnvError::Invalid(e.to_string())))?;
    let seeds = eval_seeds(wrapped.len());
    let res = run_episodes(&mut wrapped, &mut Greedy(td3), &seeds, |_| Ok(()))?;
    Ok(SettingResult::new(
        &id,
        0.0,
        d3d_core::planning::Estimation::Hold,
        res,
    ))
}

/// Trains TD3 online into `dir` (resuming from `dir/state` when `resume`). `make_env` builds
/// one env of the task (called for the training env and the evaluation envs).
pub fn train_td3<E: Env>(
    cfg: &OnlineConfig,
    dir: &Path,
    resume: bool,
    device: Device,
    command: &str,
    make_env: &dyn Fn() -> Result<E, EnvError>,
    on_progress: &mut dyn FnMut(&Progress) -> ControlFlow<()>,
) -> Result<Vec<CheckpointRecord>, TrainError> {
    let state_dir = dir.join("state");
    std::fs::create_dir_all(&state_dir).map_err(|e| run_err(&state_dir, e))?;
    // one writer per run folder, for the whole run
    let _lock = crate::run::lock_run(dir)?;
    // a resume state a kill cut short is finished (or dropped) before it is read, and the
    // temp files of a killed policy save are removed
    crate::checkpoint::recover(&state_dir)?;
    d3d_core::fsx::remove_stale_temps(dir).map_err(|e| run_err(dir, e))?;
    let config_path = dir.join("config.toml");
    let metrics = dir.join("metrics.jsonl");
    let ckpts = dir.join("checkpoints.jsonl");
    let mut env = make_env()?;
    let spec = env.spec().clone();
    let mut td3 = Td3::new(
        cfg.td3.clone(),
        spec.obs_dim,
        &spec.action_low,
        &spec.action_high,
        cfg.seed,
        device,
    )?;
    let mut buffer = ReplayBuffer::new(spec.obs_dim, spec.act_dim, cfg.td3.buffer_size);
    let mut rng = rng(cfg.seed);
    let mut step = 0usize;
    let mut episodes = 0usize;
    // updates wait until the buffer holds this many transitions (after a resume without it)
    let mut refill = 0usize;
    let mut replay_since = 0usize;
    let state_json = state_dir.join("state.json");
    if resume && state_json.is_file() {
        let saved: OnlineConfig = crate::run::parse_config(
            &std::fs::read_to_string(&config_path).map_err(|e| run_err(&config_path, e))?,
        )
        .map_err(|e| run_err(&config_path, format!("bad config ({e})")))?;
        if saved.env != cfg.env || saved.seed != cfg.seed || saved.td3 != cfg.td3 {
            return Err(run_err(
                &config_path,
                "the run folder holds a different run (env, seed or TD3 settings differ); use another --out",
            ));
        }
        let st: ResumeState = serde_json::from_str(
            &std::fs::read_to_string(&state_json).map_err(|e| run_err(&state_json, e))?,
        )
        .map_err(|e| run_err(&state_json, format!("bad resume state ({e})")))?;
        td3.load(&state_dir.join("nets.safetensors"))?;
        let replay = state_dir.join("replay.safetensors");
        if replay.is_file() {
            buffer = ReplayBuffer::load(&replay, spec.obs_dim, spec.act_dim)?;
            replay_since = st.replay_since;
        } else {
            // The buffer is too large to travel (e.g. only nets + state were kept): refill it
            // with the current policy before updating again.
            refill = REFILL_STEPS;
            replay_since = st.step;
        }
        td3.updates = st.updates;
        let optim = state_dir.join(OPTIM_FILE);
        if optim.is_file() {
            td3.load_optim(&optim)?;
        }
        rng = st.rng;
        step = st.step;
        episodes = st.episodes;
        truncate_jsonl(&metrics, step)?;
        truncate_jsonl(&ckpts, step)?;
    } else if config_path.exists() && !resume {
        return Err(run_err(
            dir,
            "already holds a run; pass --resume to continue it, or use another --out",
        ));
    }
    write_atomic(
        &config_path,
        &crate::run::tagged_toml(ALGO, cfg).map_err(|e| run_err(&config_path, e))?,
    )?;
    let mut records: Vec<CheckpointRecord> = std::fs::read_to_string(&ckpts)
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();

    let half: Vec<f64> = spec
        .action_low
        .iter()
        .zip(&spec.action_high)
        .map(|(l, h)| 0.5 * f64::from(h - l))
        .collect();
    let std_normal = Normal::new(0.0, 1.0).map_err(|e| NnError::Invalid(e.to_string()))?;
    let mut obs = env.reset(Some(cfg.seed.wrapping_add(episodes as u64)))?;
    let mut ep_return = 0.0;
    let mut last_eval = records.last().map(|r| r.eval_return_mean);
    let mut losses = Td3Losses::default();
    let mut recent_returns: Vec<f64> = Vec::new();
    let t0 = Instant::now();
    let start_step = step;
    // the step of the resume state on disk
    let mut saved_at = step;
    let mut progress = Progress {
        step,
        total: cfg.steps,
        last_eval,
        ..Default::default()
    };
    while step < cfg.steps {
        let action: Vec<f32> = if step < cfg.td3.start_steps {
            spec.action_low
                .iter()
                .zip(&spec.action_high)
                .map(|(l, h)| if l < h { rng.random_range(*l..*h) } else { *l })
                .collect()
        } else {
            let a = td3
                .act(std::slice::from_ref(&obs))?
                .pop()
                .unwrap_or_default();
            a.iter()
                .enumerate()
                .map(|(i, x)| {
                    let noisy =
                        f64::from(*x) + cfg.td3.expl_noise * half[i] * std_normal.sample(&mut rng);
                    (noisy as f32).clamp(spec.action_low[i], spec.action_high[i])
                })
                .collect()
        };
        let st = env.step(&action)?;
        buffer.push(
            &obs,
            &action,
            st.reward,
            &st.obs,
            st.terminated,
            st.truncated,
        );
        ep_return += st.reward;
        step += 1;
        if st.terminated || st.truncated {
            episodes += 1;
            recent_returns.push(ep_return);
            progress.episode_return = Some(ep_return);
            ep_return = 0.0;
            obs = env.reset(None)?;
        } else {
            obs = st.obs;
        }
        if step >= cfg.td3.start_steps && buffer.len() >= refill {
            if let Some(batch) = buffer.sample(cfg.td3.batch_size, &mut rng) {
                let l = td3.update(&batch)?;
                losses = Td3Losses {
                    critic: l.critic,
                    actor: l.actor.or(losses.actor),
                };
            }
        }
        // the resume state of this step, for a checkpoint or a stop
        let resume_state = || ResumeState {
            step,
            updates: td3.updates,
            episodes,
            rng: rng.clone(),
            replay_since,
        };
        if step.is_multiple_of(cfg.eval_interval.max(1)) || step == cfg.steps {
            let envs = (0..cfg.eval_episodes.max(1))
                .map(|_| make_env())
                .collect::<Result<Vec<_>, _>>()?;
            let ev = evaluate(&td3, envs)?;
            let r = MeanCi {
                mean: ev.return_mean,
                ci95: ev.return_ci95,
            };
            let norm = scores::normalized_score(&spec.id, r.mean);
            last_eval = Some(r.mean);
            let train_mean = if recent_returns.is_empty() {
                None
            } else {
                Some(recent_returns.iter().sum::<f64>() / recent_returns.len() as f64)
            };
            recent_returns.clear();
            let elapsed = t0.elapsed().as_secs_f64();
            let mut line = serde_json::json!({
                    "step": step,
                    "episodes": episodes,
                    "eval/return_mean": r.mean,
                    "eval/return_ci95": r.ci95,
                    "eval/normalized": norm,
                    "train/episode_return": train_mean,
                    "train/critic_loss": losses.critic,
                    "train/actor_loss": losses.actor,
                    "time/elapsed_s": elapsed,
                    "time/steps_per_sec": (step - start_step) as f64 / elapsed.max(1e-9),
            });
            if let (Some(rate), Some(m)) = (ev.success_rate, line.as_object_mut()) {
                m.insert("eval/success_rate".into(), rate.into());
            }
            append_jsonl(&metrics, &line)?;
            if step.is_multiple_of(cfg.checkpoint_interval.max(1)) || step == cfg.steps {
                let file = format!("policy_{step:07}.safetensors");
                let weights = dir.join(&file);
                td3.save_actor(&weights)?;
                let meta = PolicyMeta {
                    env: spec.id.clone(),
                    use_contact_forces: cfg.use_contact_forces,
                    obs_dim: spec.obs_dim,
                    act_dim: spec.act_dim,
                    hidden: cfg.td3.hidden.clone(),
                    action_low: spec.action_low.clone(),
                    action_high: spec.action_high.clone(),
                    step,
                    seed: cfg.seed,
                    eval_return: Some(r.mean),
                    command: command.to_string(),
                };
                write_meta(&weights, &meta)?;
                let rec = CheckpointRecord {
                    step,
                    file,
                    eval_return_mean: r.mean,
                    eval_return_ci95: r.ci95,
                    eval_normalized: norm,
                    eval_success_rate: ev.success_rate,
                };
                append_jsonl(
                    &ckpts,
                    &serde_json::to_value(&rec).map_err(|e| run_err(&ckpts, e))?,
                )?;
                records.push(rec);
                // resume state last, committed as one step: a kill before the commit resumes
                // from the previous one
                save_resume(&state_dir, &resume_state(), &td3, &buffer)?;
                saved_at = step;
            }
        }
        progress.step = step;
        progress.last_eval = last_eval;
        progress.critic_loss = Some(losses.critic);
        // stopped: the resume state of this step (no policy file: those come with
        // evaluations); a resume starts the episode in progress afresh, as after any
        // checkpoint
        if on_progress(&progress).is_break() && step < cfg.steps {
            if saved_at != step {
                save_resume(&state_dir, &resume_state(), &td3, &buffer)?;
            }
            return Err(TrainError::Interrupted {
                step,
                checkpoint: Some(step),
            });
        }
    }
    Ok(records)
}

/// Commits TD3's resume state (networks, optimizer moments, replay buffer, counters) as one
/// step: a kill before the commit leaves the previous one.
fn save_resume(
    state_dir: &Path,
    st: &ResumeState,
    td3: &Td3,
    buffer: &ReplayBuffer,
) -> Result<(), TrainError> {
    let state_json = state_dir.join("state.json");
    let text = serde_json::to_string(st).map_err(|e| run_err(&state_json, e))?;
    crate::checkpoint::commit(state_dir, |stage: &Path| -> Result<(), TrainError> {
        td3.save(&stage.join("nets.safetensors"))?;
        td3.save_optim(&stage.join(OPTIM_FILE))?;
        buffer.save(&stage.join("replay.safetensors"))?;
        write_atomic(&stage.join("state.json"), &text)
    })
}

/// The checkpoint records of a finished or running run folder.
pub fn read_checkpoints(dir: &Path) -> Result<Vec<CheckpointRecord>, TrainError> {
    let p: PathBuf = dir.join("checkpoints.jsonl");
    let text = std::fs::read_to_string(&p).map_err(|e| run_err(&p, e))?;
    text.lines()
        .map(|l| serde_json::from_str(l).map_err(|e| run_err(&p, e)))
        .collect()
}

/// What [`export_replay`] read besides the transitions.
#[derive(Debug, Clone)]
pub struct ReplayExport {
    /// The run's `config.toml`.
    pub config: OnlineConfig,
    /// Environment steps of the run's last saved state (= transitions exported).
    pub step: usize,
    /// Episodes the run finished by then.
    pub episodes: usize,
}

fn read_resume_state(dir: &Path) -> Result<ResumeState, TrainError> {
    let p = crate::checkpoint::file(&dir.join("state"), "state.json");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        run_err(
            dir,
            format!(
                "no saved run state (state/state.json: {e}); the run has not reached a checkpoint"
            ),
        )
    })?;
    serde_json::from_str(&text).map_err(|e| run_err(&p, format!("bad resume state ({e})")))
}

/// Why the buffer of a run at state `st` lacks transitions, if it does (before reading it).
fn replay_gap(dir: &Path, st: &ResumeState) -> Option<String> {
    if st.replay_since > 0 {
        Some(format!(
            "the replay buffer does not hold the whole run: the run was resumed at step {} \
             without state/replay.safetensors, so the transitions before it are gone",
            st.replay_since
        ))
    } else if !crate::checkpoint::file(&dir.join("state"), "replay.safetensors").is_file() {
        Some(format!(
            "the replay buffer is missing (state/replay.safetensors), so the transitions of \
             steps 0..{} are gone",
            st.step
        ))
    } else {
        None
    }
}

/// Checks, before a run is continued, that its saved state still has every transition it
/// collected (see [`export_replay`]); a folder without saved state passes.
pub fn check_replay_complete(dir: &Path) -> Result<(), TrainError> {
    if !crate::checkpoint::file(&dir.join("state"), "state.json").is_file() {
        return Ok(());
    }
    let st = read_resume_state(dir)?;
    match replay_gap(dir, &st) {
        Some(why) => Err(run_err(dir, why)),
        None => Ok(()),
    }
}

/// The transitions a run folder's TD3 run collected, oldest first, as a D4RL dataset (no
/// metadata; see [`ReplayBuffer::to_dataset`]), read from `config.toml`, `state/state.json` and
/// `state/replay.safetensors` (the state of its last checkpoint; the final step of a run is
/// always one). Errors, naming the folder, when the buffer does not hold the whole run: a resume
/// refilled it, the run has more steps than the buffer holds, or the buffer is missing.
pub fn export_replay(dir: &Path) -> Result<(Dataset, ReplayExport), TrainError> {
    let config_path = dir.join("config.toml");
    let config: OnlineConfig = crate::run::parse_config(
        &std::fs::read_to_string(&config_path)
            .map_err(|e| run_err(dir, format!("not a TD3 run folder (config.toml: {e})")))?,
    )
    .map_err(|e| run_err(&config_path, format!("bad config ({e})")))?;
    let st = read_resume_state(dir)?;
    if let Some(why) = replay_gap(dir, &st) {
        return Err(run_err(dir, why));
    }
    let buffer = ReplayBuffer::read(&crate::checkpoint::file(
        &dir.join("state"),
        "replay.safetensors",
    ))?;
    if st.step > buffer.capacity() {
        return Err(run_err(
            dir,
            format!(
                "the run has {} steps, more than its replay buffer holds ({}): the oldest \
                 transitions were overwritten",
                st.step,
                buffer.capacity()
            ),
        ));
    }
    if buffer.len() != st.step {
        return Err(run_err(
            dir,
            format!(
                "the replay buffer holds {} transitions but the saved state is at step {} \
                 (a run stopped between the two saves; resume it to its --steps first)",
                buffer.len(),
                st.step
            ),
        ));
    }
    let ds = buffer.to_dataset()?;
    Ok((
        ds,
        ReplayExport {
            config,
            step: st.step,
            episodes: st.episodes,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run folder at `step` whose buffer (capacity `capacity`) holds `len` transitions.
    fn run_folder(dir: &Path, step: usize, len: usize, capacity: usize, replay_since: usize) {
        let cfg = OnlineConfig {
            env: "Hopper-v4".into(),
            use_contact_forces: None,
            steps: step,
            seed: 0,
            eval_interval: 10,
            eval_episodes: 1,
            checkpoint_interval: 10,
            td3: Td3Config::default(),
        };
        std::fs::create_dir_all(dir.join("state")).expect("mkdir");
        write_atomic(
            &dir.join("config.toml"),
            &toml::to_string(&cfg).expect("toml"),
        )
        .expect("config");
        let st = ResumeState {
            step,
            updates: 0,
            episodes: 0,
            rng: rng(0),
            replay_since,
        };
        let json = serde_json::to_string(&st).expect("json");
        write_atomic(&dir.join("state/state.json"), &json).expect("state");
        let mut buf = ReplayBuffer::new(2, 1, capacity);
        for t in 0..len {
            let o = [t as f64, 0.0];
            buf.push(&o, &[0.0], 1.0, &[t as f64 + 1.0, 0.0], false, false);
        }
        buf.save(&dir.join("state/replay.safetensors"))
            .expect("replay");
    }

    #[test]
    fn old_resume_state_reads_with_replay_since_zero() {
        let st = ResumeState {
            step: 5,
            updates: 1,
            episodes: 2,
            rng: rng(0),
            replay_since: 3,
        };
        let mut v = serde_json::to_value(&st).expect("json");
        v.as_object_mut().expect("object").remove("replay_since");
        let back: ResumeState = serde_json::from_value(v).expect("parse");
        assert_eq!((back.step, back.replay_since), (5, 0));
    }

    #[test]
    fn export_replay_refuses_incomplete_buffers() {
        let tmp = tempfile::tempdir().expect("tmp");
        let dir = tmp.path();
        run_folder(dir, 12, 12, 100, 0);
        let (ds, info) = export_replay(dir).expect("export");
        assert_eq!((ds.len(), info.step, ds.obs_dim), (12, 12, 2));
        assert!(check_replay_complete(dir).is_ok());

        let err = |dir: &Path| export_replay(dir).expect_err("refused").to_string();
        run_folder(dir, 12, 12, 100, 4);
        assert!(err(dir).contains("resumed at step 4"), "{}", err(dir));
        assert!(check_replay_complete(dir).is_err());
        run_folder(dir, 12, 12, 8, 0);
        assert!(err(dir).contains("overwritten"), "{}", err(dir));
        run_folder(dir, 12, 10, 100, 0);
        assert!(err(dir).contains("holds 10 transitions"), "{}", err(dir));
        std::fs::remove_file(dir.join("state/replay.safetensors")).expect("rm");
        assert!(err(dir).contains("missing"), "{}", err(dir));
        assert!(err(dir).contains(&dir.display().to_string()));
        assert!(check_replay_complete(dir).is_err());
    }
}
