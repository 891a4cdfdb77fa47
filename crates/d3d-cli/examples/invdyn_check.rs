//! Diagnostic: how well a dataset's actions can be recovered from its states, by an inverse
//! dynamics MLP fed the K states before s_t too: f(s_{t-K}, ..., s_t, s_{t+1}) -> a_t
//! (f_φ is K = 0). Trains one fresh net per K on the same pairs (inputs normalized with the
//! training split's statistics, raw actions, Adam), then prints the held-out action MSE (the
//! last 10% of episodes) with the MSE of predicting the mean action. A K > 0 far below K = 0
//! says s_t and s_{t+1} leave the action undetermined (observations without velocities, as
//! Adroit relocate's), which no planner can make up for.
//!
//!   cargo run --release -p d3d-cli --example invdyn_check -- DATASET.hdf5 [STEPS [K,K,...]]
//!
//! Before an episode's first state the first state is repeated. Net: Linear layers of 256
//! units (`INVDYN_CHECK_HIDDEN`), 3 of them, ReLU; batch 256, lr 1e-3, seed 0
//! (`INVDYN_CHECK_SEED`); `INVDYN_CHECK_DECAY=1` decays the lr linearly to 0 over the steps;
//! `INVDYN_CHECK_NORMALIZER=cdf` or `limits` maps the inputs as D3D's `normalizer` key does
//! (default `gaussian`: z-scores).
//!
//! `INVDYN_CHECK_EPISODES=n` then runs each K's net in closed loop (μ = 0, episode seeds 0, 1,
//! ...) on the env the dataset was collected in, as `closed_loop_check`'s `inverse-expert`: a
//! twin env stepped with the frozen expert's action gives s'_e, and the net acts on the states
//! it visited and s'_e. Does the lower action error of a K make f alone do the task.
use d3d_core::sequence::{Normalizer, NormalizerKind};
use d3d_core::MetaValue;
use d3d_mujoco::EnvOptions;
use serde::de::value::StrDeserializer;
use serde::Deserialize;
use tch::nn::{self, Module, OptimizerConfig};
use tch::{Device, Kind, Tensor};
#[path = "common/expert.rs"]
mod expert;
use expert::ExpertTwin;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).ok_or_else(|| anyhow::anyhow!("DATASET.hdf5"))?;
    let steps: usize = args.get(2).map_or(Ok(10_000), |s| s.parse())?;
    let ks: Vec<usize> = args
        .get(3)
        .map_or("0,1,2", String::as_str)
        .split(',')
        .map(str::parse)
        .collect::<Result<_, _>>()?;
    let hidden: i64 = std::env::var("INVDYN_CHECK_HIDDEN").map_or(Ok(256), |v| v.parse())?;
    let seed: i64 = std::env::var("INVDYN_CHECK_SEED").map_or(Ok(0), |v| v.parse())?;
    let decay = std::env::var("INVDYN_CHECK_DECAY").is_ok_and(|v| v == "1");
    // the names of D3D's `normalizer` key, read by the same serde derive
    let kind = match std::env::var("INVDYN_CHECK_NORMALIZER") {
        Err(_) => NormalizerKind::Gaussian,
        Ok(v) => NormalizerKind::deserialize(StrDeserializer::<serde::de::value::Error>::new(&v))
            .map_err(|e| anyhow::anyhow!("INVDYN_CHECK_NORMALIZER: {e}"))?,
    };
    let loop_episodes: u64 = std::env::var("INVDYN_CHECK_EPISODES").map_or(Ok(0), |v| v.parse())?;
    let (ds, _) = d3d_data::read_any(path)?;
    let (d, m) = (ds.obs_dim, ds.act_dim);
    let episodes = ds.episodes();
    anyhow::ensure!(
        episodes.len() >= 2,
        "{path}: {} episode(s); the check holds out whole episodes and needs 2 or more",
        episodes.len()
    );
    let split = episodes.len() - (episodes.len() / 10).max(1);
    let state = |i: usize| &ds.observations[i * d..(i + 1) * d];
    // the normalizer fitted on the training episodes' states (the first rows of the file)
    let train_obs = &ds.observations[..episodes[split].start * d];
    let norm = Normalizer::fit(kind, train_obs, d);
    // per state dim, the largest |normalized value| of the training states: the closed loop
    // reports the inputs that go past it
    let mut seen = vec![0.0f64; d];
    for row in train_obs.chunks(d) {
        for (j, v) in row.iter().enumerate() {
            seen[j] = seen[j].max(norm.normalize_one(j, f64::from(*v)).abs());
        }
    }
    println!(
        "{path}: {} episodes ({} held out), obs {d}, act {m}, {steps} steps per K",
        episodes.len(),
        episodes.len() - split
    );
    for &k in &ks {
        // rows [s_{t-k}, ..., s_t, s_{t+1}] and a_t, pairs inside an episode only
        let w = ((k + 2) * d) as i64;
        let rows = |eps: &[d3d_core::dataset::Episode]| {
            let (mut x, mut y) = (Vec::new(), Vec::new());
            for e in eps {
                for t in e.start..e.end.saturating_sub(1) {
                    let past = (0..=k)
                        .rev()
                        .map(|back| t.saturating_sub(back).max(e.start));
                    for i in past.chain([t + 1]) {
                        x.extend(
                            state(i)
                                .iter()
                                .enumerate()
                                .map(|(j, v)| norm.normalize_one(j, f64::from(*v)) as f32),
                        );
                    }
                    y.extend_from_slice(&ds.actions[t * m..(t + 1) * m]);
                }
            }
            let rows = (y.len() / m) as i64;
            (
                Tensor::from_slice(&x).view([rows, w]),
                Tensor::from_slice(&y).view([rows, m as i64]),
            )
        };
        let (xt, yt) = rows(&episodes[..split]);
        let (xv, yv) = rows(&episodes[split..]);
        tch::manual_seed(seed);
        let vs = nn::VarStore::new(Device::Cpu);
        let net = nn::seq()
            .add(nn::linear(vs.root() / "l0", w, hidden, Default::default()))
            .add_fn(|x| x.relu())
            .add(nn::linear(
                vs.root() / "l1",
                hidden,
                hidden,
                Default::default(),
            ))
            .add_fn(|x| x.relu())
            .add(nn::linear(
                vs.root() / "l2",
                hidden,
                m as i64,
                Default::default(),
            ));
        let mut opt = nn::Adam::default().build(&vs, 1e-3)?;
        let rows = xt.size()[0];
        let start = std::time::Instant::now();
        for i in 0..steps {
            if decay {
                opt.set_lr(1e-3 * (1.0 - i as f64 / steps as f64));
            }
            let idx = Tensor::randint(rows, [256], (Kind::Int64, Device::Cpu));
            let loss = net
                .forward(&xt.index_select(0, &idx))
                .mse_loss(&yt.index_select(0, &idx), tch::Reduction::Mean);
            opt.backward_step(&loss);
        }
        // per action dimension: held-out MSE, and that of the training mean action; the
        // overall figures are their means (every dimension has the same rows)
        let per_dim = |p: &Tensor| -> Vec<f64> {
            Vec::<f64>::try_from(
                (p - &yv)
                    .square()
                    .mean_dim(0, false, Kind::Float)
                    .to_kind(Kind::Double),
            )
            .unwrap_or_default()
        };
        let err = per_dim(&tch::no_grad(|| net.forward(&xv)));
        let base = per_dim(&yt.mean_dim(0, true, Kind::Float).expand_as(&yv));
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let train = tch::no_grad(|| net.forward(&xt).mse_loss(&yt, tch::Reduction::Mean));
        println!(
            "K = {k}: held-out action MSE {:.5} (train {:.5}; mean action {:.5}) in {:.0} s",
            mean(&err),
            train.double_value(&[]),
            mean(&base),
            start.elapsed().as_secs_f64()
        );
        let dims: Vec<String> = err
            .iter()
            .zip(&base)
            .enumerate()
            .map(|(j, (e, b))| format!("{j}:{e:.4}/{:.2}", e / b.max(1e-12)))
            .collect();
        println!(
            "  per dim (MSE/share of the mean action's): {}",
            dims.join(" ")
        );
        if loop_episodes > 0 {
            let env_id = match ds.metadata.get("env") {
                Some(MetaValue::Str(e)) => e.clone(),
                _ => anyhow::bail!("{path}: no metadata/env, so no env for the closed loop"),
            };
            closed_loop(&env_id, loop_episodes, k, &norm, &seen, &|x: &[f32]| {
                let x = Tensor::from_slice(x).view([1, w]);
                Vec::<f32>::try_from(tch::no_grad(|| net.forward(&x)).view([-1]))
                    .map_err(anyhow::Error::from)
            })?;
        }
    }
    Ok(())
}

/// `loop_episodes` episodes of `f(s_{t-k}, ..., s_t, s'_e)` in `env_id`, s'_e the state the
/// frozen expert's action reaches from s_t; prints each episode's return (and success steps on
/// Adroit) and the count of successes (success on > 25 steps, pen > 20, as `d3d eval`), then
/// how far the visited states go past the training states in the normalized space.
fn closed_loop(
    env_id: &str,
    loop_episodes: u64,
    k: usize,
    norm: &Normalizer,
    train_max: &[f64],
    f: &dyn Fn(&[f32]) -> anyhow::Result<Vec<f32>>,
) -> anyhow::Result<()> {
    let mut env = d3d_mujoco::make(env_id, &EnvOptions::default())?;
    let spec = env.spec().clone();
    let mut twin = ExpertTwin::new(env_id)?;
    let (mut wins, mut returns) = (0, Vec::new());
    // per state dim, the largest |normalized value| met; steps with any dim past training's
    let mut loop_max = vec![0.0f64; train_max.len()];
    let (mut outside, mut total) = (0usize, 0usize);
    for ep in 0..loop_episodes {
        let mut obs = env.reset(Some(ep))?;
        twin.reset(ep)?;
        // s_{t-k}, ..., s_t normalized, the first state repeated before the episode's start
        let mut hist = vec![norm.normalize(&obs); k + 1];
        let (mut ret, mut success) = (0.0, None);
        for _ in 0..spec.max_episode_steps {
            let (_, s_e) = twin.next(env.as_ref(), &obs)?;
            let s_e = norm.normalize(&s_e);
            let x: Vec<f32> = hist
                .iter()
                .chain([&s_e])
                .flatten()
                .map(|v| *v as f32)
                .collect();
            let a: Vec<f32> = f(&x)?
                .iter()
                .zip(spec.action_low.iter().zip(&spec.action_high))
                .map(|(a, (lo, hi))| a.clamp(*lo, *hi))
                .collect();
            let step = env.step(&a)?;
            ret += step.reward;
            total += 1;
            let z = norm.normalize(&step.obs);
            let mut out = false;
            for (j, v) in z.iter().enumerate() {
                loop_max[j] = loop_max[j].max(v.abs());
                out |= v.abs() > train_max[j];
            }
            outside += usize::from(out);
            if let Some(s) = step.success {
                *success.get_or_insert(0) += usize::from(s);
            }
            obs = step.obs;
            hist.remove(0);
            hist.push(z);
            if step.terminated || step.truncated {
                break;
            }
        }
        wins +=
            usize::from(success.is_some_and(|n| d3d_core::scores::episode_succeeded(env_id, n)));
        returns.push(ret);
        println!(
            "  closed loop, episode {ep}: return {ret:.1}{}",
            success.map_or(String::new(), |n| format!(", {n} success steps"))
        );
    }
    println!(
        "  closed loop (f on the expert's next state), K = {k}: mean return {:.1}, {wins} of {} \
         episodes a success",
        returns.iter().sum::<f64>() / returns.len().max(1) as f64,
        returns.len()
    );
    let mut dims: Vec<usize> = (0..loop_max.len()).collect();
    let ratio = |j: usize| loop_max[j] / train_max[j].max(1e-12);
    dims.sort_by(|i, j| ratio(*j).total_cmp(&ratio(*i)));
    let worst: Vec<String> = dims[..3.min(dims.len())]
        .iter()
        .map(|&j| format!("{j}: {:.2} (training {:.2})", loop_max[j], train_max[j]))
        .collect();
    println!(
        "  states past the training range (|normalized| above training's largest): {:.1}% of \
         steps; largest |normalized| against training's: {}",
        100.0 * outside as f64 / total.max(1) as f64,
        worst.join(", ")
    );
    Ok(())
}
