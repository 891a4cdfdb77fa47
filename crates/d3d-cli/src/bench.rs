//! `d3d bench env`: environment steps per second on a rayon pool of each thread count, with
//! uniform random actions and a reset at every episode end, in two modes:
//! - `lockstep` (default): all envs advance one step together, then synchronise — what batched
//!   evaluation does, one agent decision per step for all envs;
//! - `free`: every env runs its steps without waiting for the others (data collection).
//!
//! `bench/gym_env_bench.py` measures Gymnasium the same way for the ratio in the notes.

use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use d3d_core::{Env, EnvError, EnvSpec};
use d3d_mujoco::EnvOptions;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// Env steps/s of a task on each thread count.
    Env(EnvBenchArgs),
    /// D3D: parameters, train step ms (batch 32) for the paper and cpu presets, one-decision
    /// latency per sampler (cpu preset, the CFG pair in one batch), 10 envs batched vs one after
    /// another. `--json` prints one object.
    D3d(D3dBenchArgs),
    /// Milliseconds per TD3 update (batch 256, 256-256 nets) on each libtorch thread count;
    /// `bench/torch_td3_step.py` times PyTorch on the same network.
    Td3(Td3BenchArgs),
    /// Milliseconds per CQL update (CORL's 3×256 nets, 10 sampled actions) at each batch size
    /// and libtorch thread count; `bench/torch_cql.py bench` times PyTorch on the same update.
    Cql(CqlBenchArgs),
    /// Milliseconds per RLRD (DC/AC) update (2×256 nets, batch 128) for each buffer length K
    /// and libtorch thread count; `bench/torch_dcac.py bench` times PyTorch on the same update.
    Rlrd(RlrdBenchArgs),
}

#[derive(Args)]
pub struct RlrdBenchArgs {
    /// Gymnasium ID whose dims the networks take.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// Comma-separated libtorch thread counts.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Comma-separated buffer lengths K (1: no delays; 8: drops with delays up to 7).
    #[arg(long, value_delimiter = ',', default_value = "1,8")]
    buffer: Vec<usize>,
    /// Sub-trajectories per update (the reference's 128).
    #[arg(long, default_value_t = 128)]
    batch: usize,
    /// Timed updates per row (after 5 warm-up updates).
    #[arg(long, default_value_t = 30)]
    iters: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

fn rlrd_bench(args: &RlrdBenchArgs) -> Result<()> {
    use d3d_nn::rlrd::{nstep_len, Dcac, Dims, RlrdConfig, TrajBatch};
    use tch::{Kind, Tensor};
    anyhow::ensure!(args.iters > 0, "--iters: must be at least 1");
    anyhow::ensure!(args.batch > 0, "--batch: must be at least 1");
    let spec = d3d_mujoco::make(&args.env, &EnvOptions::default())
        .context("--env")?
        .spec()
        .clone();
    let mut rows = Vec::new();
    for &threads in &args.threads {
        anyhow::ensure!(threads > 0, "--threads: must be at least 1");
        d3d_nn::set_threads(threads).context("--threads")?;
        for &k in &args.buffer {
            anyhow::ensure!(
                (1..=d3d_nn::rlrd::MAX_DELAY + 1).contains(&k),
                "--buffer {k}: must be in 1..={}",
                d3d_nn::rlrd::MAX_DELAY + 1
            );
            let dims = Dims {
                obs: spec.obs_dim,
                act: spec.act_dim,
                buffer: k,
            };
            let cfg = RlrdConfig {
                batch_size: args.batch,
                ..RlrdConfig::default()
            };
            let mut dcac = Dcac::new(cfg, dims, 0, tch::Device::Cpu)?;
            let opts = (Kind::Float, tch::Device::Cpu);
            let (k1, b, ki) = (k as i64 + 1, args.batch as i64, k as i64);
            // delays that grow by one a step from a random start: cuts of every length
            let alpha: Vec<i64> = (0..k1)
                .flat_map(|i| (0..b).map(move |j| (j + i) % ki))
                .collect();
            let nstep = (0..b)
                .map(|j| {
                    let total: Vec<usize> = (0..k1).map(|i| ((j + i) % ki + 1) as usize).collect();
                    nstep_len(&total)
                })
                .collect();
            let hot = |v: &[i64]| Tensor::from_slice(v).one_hot(ki).to_kind(Kind::Float);
            let batch = TrajBatch {
                obs: Tensor::randn([k1, b, dims.obs as i64], opts),
                actions: Tensor::rand([k1, b, ki, dims.act as i64], opts) * 2.0 - 1.0,
                alpha: hot(&alpha).view([k1, b, ki]),
                kappa: hot(&vec![0; (k1 * b) as usize]).view([k1, b, ki]),
                rewards: Tensor::randn([ki, b], opts),
                terminal: Tensor::zeros([b], opts),
                nstep,
            };
            for i in 0..5 {
                let eps = dcac.update_noise(args.batch, 0, i);
                dcac.update(&batch, &eps)?;
            }
            let mut i = 5;
            let ms = time_ms(args.iters, || {
                let eps = dcac.update_noise(args.batch, 0, i);
                i += 1;
                dcac.update(&batch, &eps)?;
                Ok(())
            })?;
            rows.push(serde_json::json!({
                "threads": threads, "buffer": k, "batch": args.batch, "update_ms": ms
            }));
        }
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({ "env": args.env, "results": rows })
        );
    } else {
        println!("RLRD (DC/AC) update, {} dims, 2×256 nets", args.env);
        for r in &rows {
            println!(
                "  threads {}  K {:>2}  batch {}  {:.1} ms/update",
                r["threads"],
                r["buffer"],
                r["batch"],
                r["update_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct CqlBenchArgs {
    /// Gymnasium ID whose dims the networks take.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// Comma-separated libtorch thread counts.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Comma-separated batch sizes (the paper preset's 256, the cpu preset's 64).
    #[arg(long, value_delimiter = ',', default_value = "256,64")]
    batch: Vec<usize>,
    /// Timed updates per row (after 5 warm-up updates).
    #[arg(long, default_value_t = 30)]
    iters: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

fn cql_bench(args: &CqlBenchArgs) -> Result<()> {
    use d3d_nn::cql::{CqlBatch, CqlConfig, CqlModel};
    anyhow::ensure!(args.iters > 0, "--iters: must be at least 1");
    let spec = d3d_mujoco::make(&args.env, &EnvOptions::default())
        .context("--env")?
        .spec()
        .clone();
    let (o, a) = (spec.obs_dim, spec.act_dim);
    let mut rows = Vec::new();
    for &threads in &args.threads {
        anyhow::ensure!(threads > 0, "--threads: must be at least 1");
        d3d_nn::set_threads(threads).context("--threads")?;
        for &batch in &args.batch {
            anyhow::ensure!(batch > 0, "--batch: must be at least 1");
            let cfg = CqlConfig {
                batch_size: batch,
                ..CqlConfig::preset(d3d_nn::Preset::Paper, &args.env)
            };
            let mut model = CqlModel::new(&cfg, o, a, &vec![0.0; o], &vec![1.0; o]);
            let opts = (tch::Kind::Float, tch::Device::Cpu);
            let (b, o, a) = (batch as i64, o as i64, a as i64);
            let data = CqlBatch {
                obs: tch::Tensor::randn([b, o], opts),
                actions: tch::Tensor::rand([b, a], opts) * 2.0 - 1.0,
                rewards: tch::Tensor::randn([b], opts),
                next_obs: tch::Tensor::randn([b, o], opts),
                dones: tch::Tensor::zeros([b], opts),
            };
            for _ in 0..5 {
                model.update(&data);
            }
            let ms = time_ms(args.iters, || {
                model.update(&data);
                Ok(())
            })?;
            rows.push(serde_json::json!({ "threads": threads, "batch": batch, "update_ms": ms }));
        }
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({ "env": args.env, "results": rows })
        );
    } else {
        println!(
            "CQL update, {} dims, 3×256 nets, 10 sampled actions",
            args.env
        );
        for r in &rows {
            println!(
                "  threads {}  batch {:>4}  {:.1} ms/update",
                r["threads"],
                r["batch"],
                r["update_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct Td3BenchArgs {
    /// Gymnasium ID whose dims the networks take.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// Comma-separated libtorch thread counts.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Timed updates per thread count (after 30 warm-up updates).
    #[arg(long, default_value_t = 300)]
    iters: usize,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

fn td3_bench(args: &Td3BenchArgs) -> Result<()> {
    use d3d_nn::replay::ReplayBuffer;
    use d3d_nn::td3::{Td3, Td3Config};
    anyhow::ensure!(args.iters > 0, "--iters: must be at least 1");
    let spec = d3d_mujoco::make(&args.env, &EnvOptions::default())
        .context("--env")?
        .spec()
        .clone();
    let cfg = Td3Config::default();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut buf = ReplayBuffer::new(spec.obs_dim, spec.act_dim, 10_000);
    for _ in 0..10_000 {
        let o: Vec<f64> = (0..spec.obs_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let a: Vec<f32> = (0..spec.act_dim)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        buf.push(&o, &a, rng.random_range(-1.0..1.0), &o, false, false);
    }
    let mut rows = Vec::new();
    for &threads in &args.threads {
        anyhow::ensure!(threads > 0, "--threads: must be at least 1");
        d3d_nn::set_threads(threads).context("--threads")?;
        let mut td3 = Td3::new(
            cfg.clone(),
            spec.obs_dim,
            &spec.action_low,
            &spec.action_high,
            0,
            tch::Device::Cpu,
        )?;
        let batch = buf
            .sample(cfg.batch_size, &mut rng)
            .context("empty buffer")?;
        for _ in 0..30 {
            td3.update(&batch)?;
        }
        let start = Instant::now();
        for _ in 0..args.iters {
            td3.update(&batch)?;
        }
        let ms = start.elapsed().as_secs_f64() * 1e3 / args.iters as f64;
        rows.push(serde_json::json!({ "threads": threads, "update_ms": ms }));
    }
    if args.json {
        println!(
            "{}",
            serde_json::json!({ "env": args.env, "batch": cfg.batch_size, "results": rows })
        );
    } else {
        println!(
            "TD3 update, {} dims, batch {}, hidden {:?}",
            args.env, cfg.batch_size, cfg.hidden
        );
        for r in &rows {
            println!(
                "  threads {}  {:.3} ms/update",
                r["threads"],
                r["update_ms"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

#[derive(Clone, Copy, Debug, ValueEnum, PartialEq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum BenchMode {
    /// All envs step together and synchronise after every step (batched evaluation).
    Lockstep,
    /// Each env runs its steps without waiting for the others (collection).
    Free,
}

#[derive(Args)]
pub struct EnvBenchArgs {
    /// Gymnasium ID of the task.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// Comma-separated thread counts.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    threads: Vec<usize>,
    /// Env steps per env.
    #[arg(long, default_value_t = 50_000)]
    steps: usize,
    /// Envs per thread.
    #[arg(long, default_value_t = 1)]
    envs_per_thread: usize,
    /// Comma-separated modes.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "lockstep,free"
    )]
    mode: Vec<BenchMode>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(cmd: &BenchCommand) -> Result<()> {
    match cmd {
        BenchCommand::Env(a) => env_bench(a),
        BenchCommand::Td3(a) => td3_bench(a),
        BenchCommand::Cql(a) => cql_bench(a),
        BenchCommand::Rlrd(a) => rlrd_bench(a),
        BenchCommand::D3d(a) => d3d_bench(a),
    }
}

#[derive(serde::Serialize)]
struct EnvBenchRow {
    mode: BenchMode,
    threads: usize,
    envs: usize,
    steps: usize,
    seconds: f64,
    steps_per_sec: f64,
}

/// One env with its own action RNG.
struct Worker {
    env: Box<dyn d3d_mujoco::MujocoTask>,
    rng: ChaCha8Rng,
    action: Vec<f32>,
}

impl Worker {
    /// One random step, resetting at episode end.
    fn step(&mut self, spec: &EnvSpec) -> Result<(), EnvError> {
        for (i, x) in self.action.iter_mut().enumerate() {
            *x = self
                .rng
                .random_range(spec.action_low[i]..spec.action_high[i]);
        }
        let st = self.env.step(&self.action)?;
        if st.terminated || st.truncated {
            self.env.reset(None)?;
        }
        Ok(())
    }
}

/// The most envs `bench env` makes at once (each holds a MuJoCo model and data).
const MAX_BENCH_ENVS: usize = 4096;

fn env_bench(args: &EnvBenchArgs) -> Result<()> {
    anyhow::ensure!(args.steps > 0, "--steps: must be at least 1");
    anyhow::ensure!(
        args.envs_per_thread > 0,
        "--envs-per-thread: must be at least 1"
    );
    let spec = d3d_mujoco::make(&args.env, &EnvOptions::default())
        .context("--env")?
        .spec()
        .clone();
    let mut rows = Vec::new();
    for &mode in &args.mode {
        for &threads in &args.threads {
            anyhow::ensure!(
                (1..=d3d_nn::MAX_THREADS).contains(&threads),
                "--threads: each must be 1 to {}",
                d3d_nn::MAX_THREADS
            );
            let n = threads.saturating_mul(args.envs_per_thread);
            anyhow::ensure!(
                n <= MAX_BENCH_ENVS,
                "--threads × --envs-per-thread = {n}: at most {MAX_BENCH_ENVS} envs at once"
            );
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .context("--threads")?;
            let mut workers = (0..n as u64)
                .map(|i| {
                    let mut env = d3d_mujoco::make(&args.env, &EnvOptions::default())?;
                    env.reset(Some(i))?;
                    let rng = ChaCha8Rng::seed_from_u64(i);
                    Ok(Worker {
                        env,
                        rng,
                        action: vec![0.0; spec.act_dim],
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            let start = Instant::now();
            pool.install(|| -> Result<(), EnvError> {
                match mode {
                    BenchMode::Lockstep => (0..args.steps)
                        .try_for_each(|_| workers.par_iter_mut().try_for_each(|w| w.step(&spec))),
                    BenchMode::Free => workers
                        .par_iter_mut()
                        .try_for_each(|w| (0..args.steps).try_for_each(|_| w.step(&spec))),
                }
            })?;
            let seconds = start.elapsed().as_secs_f64();
            let total = args.steps * n;
            rows.push(EnvBenchRow {
                mode,
                threads,
                envs: n,
                steps: total,
                seconds,
                steps_per_sec: total as f64 / seconds,
            });
        }
    }
    if args.json {
        let body = serde_json::json!({ "env": args.env, "mujoco": "3.17.0", "results": rows });
        println!("{body}");
        return Ok(());
    }
    println!(
        "{} (MuJoCo 3.17.0, uniform random actions, reset at episode end)",
        args.env
    );
    println!(
        "{:>9} {:>8} {:>6} {:>12} {:>9} {:>10}",
        "mode", "threads", "envs", "env steps", "seconds", "steps/s"
    );
    for r in &rows {
        println!(
            "{:>9} {:>8} {:>6} {:>12} {:>9.2} {:>10.0}",
            format!("{:?}", r.mode).to_lowercase(),
            r.threads,
            r.envs,
            r.steps,
            r.seconds,
            r.steps_per_sec
        );
    }
    Ok(())
}

#[derive(Args)]
pub struct D3dBenchArgs {
    /// Gymnasium ID whose dims the networks take.
    #[arg(long, default_value = "Hopper-v4")]
    env: String,
    /// libtorch intra-op threads.
    #[arg(long, default_value_t = 2)]
    threads: usize,
    /// Timed repetitions of each measurement (after warm-up).
    #[arg(long, default_value_t = 10)]
    iters: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    /// cpu, cuda, cuda:N or auto (cuda when available).
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Also time this D3D config (a `--config` file of `d3d train`, for --env): its train step
    /// and a decision with its own sampler, under `configs.<file name>`. Repeatable.
    #[arg(long = "config", value_name = "FILE")]
    configs: Vec<std::path::PathBuf>,
}

/// A model of `preset` at the env's dims, with an identity normalizer (timing only).
fn bench_model(
    preset: d3d_nn::d3d::Preset,
    env: &str,
    obs: usize,
    act: usize,
    device: tch::Device,
) -> Result<d3d_nn::d3d::D3dModel> {
    config_model(preset.config(env), obs, act, device)
}

/// A model of `cfg` at the dims `obs`/`act`, with an identity normalizer (timing only).
fn config_model(
    cfg: d3d_nn::d3d::D3dConfig,
    obs: usize,
    act: usize,
    device: tch::Device,
) -> Result<d3d_nn::d3d::D3dModel> {
    use d3d_core::sequence::Normalizer;
    let meta = d3d_nn::d3d::ModelMeta {
        env: cfg.env.clone(),
        obs_dim: obs,
        act_dim: act,
        normalizer: Normalizer::Gaussian {
            mean: vec![0.0; obs],
            std: vec![1.0; obs],
        },
        return_scale: 1.0,
        step: 0,
        // random weights: unit step statistics cost what fitted ones do
        differences: (cfg.plan_space == d3d_nn::d3d::PlanSpace::Differences).then(|| {
            d3d_nn::d3d::StepStats {
                mean: vec![0.0; obs],
                std: vec![1.0; obs],
                max: vec![5.0; obs],
            }
        }),
    };
    Ok(d3d_nn::d3d::D3dModel::new(&cfg, meta, device)?)
}

/// Mean milliseconds of `iters` calls of `f` after 2 warm-up calls.
fn time_ms(iters: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    for _ in 0..2 {
        f()?;
    }
    let start = Instant::now();
    for _ in 0..iters {
        f()?;
    }
    Ok(start.elapsed().as_secs_f64() * 1e3 / iters as f64)
}

/// Mean milliseconds of a training step of `model` on a random batch of its config's shapes.
fn time_train_step(
    model: &mut d3d_nn::d3d::D3dModel,
    obs: usize,
    act: usize,
    iters: usize,
) -> Result<f64> {
    use d3d_nn::d3d::SequenceBatch;
    use tch::{Kind, Tensor};
    let cfg = model.cfg.clone();
    let dev = model.device();
    let (h, c, b, o) = (
        cfg.horizon as i64,
        cfg.history as i64,
        cfg.batch_size as i64,
        obs as i64,
    );
    let f = (Kind::Float, dev);
    let batch = SequenceBatch {
        actions: None,
        states: Tensor::randn([b, h, o], f).clamp(-1.0, 1.0),
        returns: Tensor::rand([b, 1], f),
        history: Tensor::randint_low(1, c + 1, [b], (Kind::Int64, dev)),
        s: Tensor::randn([b, o], f),
        s_next: Tensor::randn([b, o], f),
        a: Tensor::randn([b, act as i64], f),
        coarse: cfg.coarse.as_ref().map(|k| {
            (
                Tensor::randn([b, k.tokens as i64, o], f).clamp(-1.0, 1.0),
                Tensor::rand([b, 1], f),
            )
        }),
    };
    time_ms(iters, || {
        model.train_step(&batch)?;
        Ok(())
    })
}

fn d3d_bench(args: &D3dBenchArgs) -> Result<()> {
    use d3d_core::planning::Planner;
    use d3d_nn::d3d::{DiffusionPlanner, Preset};
    use d3d_nn::diffusion::{Sampler, WarmStartConfig};
    anyhow::ensure!(args.iters > 0, "--iters: must be at least 1");
    d3d_nn::set_threads(args.threads).context("--threads")?;
    let dev = d3d_algos::runtime::parse_device(&args.device)?;
    let spec = d3d_mujoco::make(&args.env, &EnvOptions::default())
        .context("--env")?
        .spec()
        .clone();
    let (obs, act) = (spec.obs_dim, spec.act_dim);
    let mut params = serde_json::Map::new();
    let mut horizon = serde_json::Map::new();
    let mut train = serde_json::Map::new();
    for (name, preset) in [("paper", Preset::Paper), ("cpu", Preset::Cpu)] {
        let mut model = bench_model(preset, &args.env, obs, act, dev)?;
        let (u, i) = model.param_counts();
        params.insert(
            name.into(),
            serde_json::json!({ "unet": u, "inverse": i, "total": u + i }),
        );
        let cfg = model.cfg.clone();
        horizon.insert(name.into(), cfg.horizon.into());
        let iters = if name == "paper" {
            args.iters.div_ceil(5).max(1)
        } else {
            args.iters
        };
        let ms = time_train_step(&mut model, obs, act, iters)?;
        train.insert(name.into(), ms.into());
    }
    // decisions, cpu preset: the full K-step DDPM, DDPM warm-started at k0 = 19 (DD App. E:
    // 20 steps), the preset's DDIM cold, and the preset's own sampler (DDIM warm-started)
    let mut decision = serde_json::Map::new();
    let base = bench_model(Preset::Cpu, &args.env, obs, act, dev)?;
    let k = base.cfg.diffusion_steps;
    let own = base.cfg.sampler.sampler.clone();
    let own_warm = base.cfg.sampler.warm_start;
    let mut samplers = vec![
        (format!("ddpm{k}"), Sampler::Ddpm, None),
        (
            format!("ddpm{k}_warm20"),
            Sampler::Ddpm,
            Some(WarmStartConfig { k0: 19, steps: 20 }),
        ),
    ];
    if let Sampler::Ddim { steps, .. } = own {
        samplers.push((format!("ddim{steps}"), own.clone(), None));
        if let Some(w) = own_warm {
            samplers.push((
                format!("ddim{steps}_warm{}", w.k0 + 1),
                own.clone(),
                own_warm,
            ));
        }
    }
    let (h, c) = (base.cfg.horizon, base.cfg.history);
    let one = vec![vec![vec![0.1; obs]; c]];
    let ten = vec![vec![vec![0.1; obs]; c]; 10];
    let hint1 = vec![Some(vec![vec![0.1; obs]; h])];
    let hint10 = vec![Some(vec![vec![0.1; obs]; h]); 10];
    let pair = [(vec![0.1; obs], vec![0.2; obs])];
    let pairs10 = vec![(vec![0.1; obs], vec![0.2; obs]); 10];
    let (mut batched10, mut sequential10) = (f64::NAN, f64::NAN);
    for (name, sampler, warm) in samplers {
        let mut model = bench_model(Preset::Cpu, &args.env, obs, act, dev)?;
        let slow = matches!(sampler, Sampler::Ddpm) && warm.is_none();
        let is_own = sampler == own && warm == own_warm;
        model.cfg.sampler.sampler = sampler;
        model.cfg.sampler.warm_start = warm;
        let mut p = DiffusionPlanner::new(model);
        let iters = if slow {
            args.iters.div_ceil(5).max(1)
        } else {
            args.iters
        };
        let ms = time_ms(iters, || {
            p.plan_warm(&one, &hint1)?;
            p.inverse(&pair)?;
            Ok(())
        })?;
        decision.insert(name, ms.into());
        if is_own {
            batched10 = time_ms(iters, || {
                p.plan_warm(&ten, &hint10)?;
                p.inverse(&pairs10)?;
                Ok(())
            })?;
            sequential10 = time_ms(iters, || {
                for _ in 0..10 {
                    p.plan_warm(&one, &hint1)?;
                    p.inverse(&pair)?;
                }
                Ok(())
            })?;
        }
    }
    // the given configs: a train step, and a decision (one env, warm hint) with their sampler
    let mut configs = serde_json::Map::new();
    for path in &args.configs {
        let flag = || format!("--config {}", path.display());
        let cfg: d3d_nn::d3d::D3dConfig =
            d3d_algos::config::read_config_file("d3d", &args.env, path).with_context(flag)?;
        let name = path.file_stem().map_or_else(
            || path.display().to_string(),
            |s| s.to_string_lossy().into(),
        );
        let mut model = config_model(cfg.clone(), obs, act, dev).with_context(flag)?;
        let (u, i) = model.param_counts();
        let train_ms = time_train_step(&mut model, obs, act, args.iters)?;
        let len = cfg.plan_length();
        let hint = vec![Some(vec![vec![0.1; obs]; len])];
        let hist = vec![vec![vec![0.1; obs]; cfg.history]];
        let mut p = DiffusionPlanner::new(model);
        let decision_ms = time_ms(args.iters, || {
            p.plan_warm(&hist, &hint)?;
            p.inverse(&pair)?;
            Ok(())
        })?;
        // 10 episodes' decisions in one batch against one after another
        let (hint10, hist10) = (vec![hint[0].clone(); 10], vec![hist[0].clone(); 10]);
        let batched = time_ms(args.iters, || {
            p.plan_warm(&hist10, &hint10)?;
            p.inverse(&pairs10)?;
            Ok(())
        })?;
        let sequential = time_ms(args.iters, || {
            for _ in 0..10 {
                p.plan_warm(&hist, &hint)?;
                p.inverse(&pair)?;
            }
            Ok(())
        })?;
        configs.insert(
            name,
            serde_json::json!({
                "params": { "unet": u, "inverse": i, "total": u + i },
                "horizon": cfg.horizon,
                "plan_length": len,
                "train_step_ms": train_ms,
                "decision_ms": decision_ms,
                "batched10_decision_ms": batched,
                "sequential10_decision_ms": sequential,
            }),
        );
    }
    let body = serde_json::json!({
        "env": args.env,
        "device": format!("{dev:?}").to_lowercase(),
        "threads": args.threads,
        "params": params,
        "horizon": horizon,
        "train_step_ms": train,
        "decision_ms": decision,
        "batched10_decision_ms": batched10,
        "sequential10_decision_ms": sequential10,
        "configs": configs,
    });
    if args.json {
        println!("{body}");
    } else {
        println!("{}", serde_json::to_string_pretty(&body)?);
    }
    Ok(())
}
