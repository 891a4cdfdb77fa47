//! `d3d replay`: sets a state as Gymnasium's `set_state` does (then `mj_forward`), steps the
//! given actions and prints JSON lines — `{"obs": [...]}`, then per action
//! `{"obs": [...], "reward": r, "terminated": b, "truncated": b}` (plus `"success"` on Adroit).
//! Physics goes on past termination, as an unwrapped Gymnasium env does. This is how users and
//! the parity tests compare d3d with Gymnasium.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;
use d3d_mujoco::{EnvOptions, EnvState};
use serde_json::{json, Value};

#[derive(Args)]
pub struct ReplayArgs {
    /// Gymnasium ID of the task.
    #[arg(long)]
    env: String,
    /// JSON file: {"qpos": [...], "qvel": [...], "actions": [[...], ...]} plus, for Adroit,
    /// the extra state keys of gymnasium-robotics' set_env_state (e.g. "desired_orien").
    #[arg(long)]
    input: PathBuf,
    /// Ant: observe the 84 contact forces (Ant-v4: 111 dims, as D4RL's ant data).
    #[arg(long)]
    use_contact_forces: Option<bool>,
}

/// A parsed replay file.
struct ReplayInput {
    state: EnvState,
    actions: Vec<Vec<f32>>,
}

fn numbers(key: &str, v: &Value) -> Result<Vec<f64>> {
    let arr = v
        .as_array()
        .with_context(|| format!("`{key}` must be an array of numbers"))?;
    arr.iter()
        .enumerate()
        .map(|(i, x)| {
            x.as_f64()
                .with_context(|| format!("`{key}`[{i}] is not a number ({x})"))
        })
        .collect()
}

fn parse_input(text: &str) -> Result<ReplayInput> {
    let value: Value = serde_json::from_str(text).context("not valid JSON")?;
    let Value::Object(mut map) = value else {
        bail!("expected a JSON object with qpos, qvel and actions");
    };
    let mut take = |key: &str| {
        map.remove(key)
            .with_context(|| format!("missing key `{key}`"))
    };
    let qpos = numbers("qpos", &take("qpos")?)?;
    let qvel = numbers("qvel", &take("qvel")?)?;
    let actions_v = take("actions")?;
    let rows = actions_v
        .as_array()
        .context("`actions` must be an array of arrays")?;
    let actions = rows
        .iter()
        .enumerate()
        .map(|(t, row)| {
            numbers(&format!("actions[{t}]"), row)
                .map(|r| r.into_iter().map(|x| x as f32).collect::<Vec<f32>>())
        })
        .collect::<Result<Vec<_>>>()?;
    let extra = map
        .iter()
        .map(|(k, v)| numbers(k, v).map(|n| (k.clone(), n)))
        .collect::<Result<BTreeMap<_, _>>>()?;
    Ok(ReplayInput {
        state: EnvState { qpos, qvel, extra },
        actions,
    })
}

pub fn run(args: &ReplayArgs) -> Result<()> {
    let opts = EnvOptions {
        use_contact_forces: args.use_contact_forces,
    };
    let mut env = d3d_mujoco::make(&args.env, &opts).context("--env")?;
    let file = args.input.display().to_string();
    let text = std::fs::read_to_string(&args.input)
        .with_context(|| format!("replay file {file}: cannot read"))?;
    let input = parse_input(&text).with_context(|| format!("replay file {file}"))?;
    let act_dim = env.spec().act_dim;
    for (t, a) in input.actions.iter().enumerate() {
        if a.len() != act_dim {
            bail!(
                "replay file {file}: actions[{t}] has {} values, {} takes {act_dim}",
                a.len(),
                args.env
            );
        }
        if let Some(i) = a.iter().position(|x| !x.is_finite()) {
            bail!("replay file {file}: actions[{t}][{i}] is not finite as float32");
        }
    }
    env.reset(Some(0)).context("reset")?;
    let obs = env
        .set_state(&input.state)
        .with_context(|| format!("replay file {file}"))?;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    writeln!(out, "{}", json!({ "obs": obs }))?;
    for a in &input.actions {
        let st = env.step(a).context("step")?;
        let mut line = json!({
            "obs": st.obs,
            "reward": st.reward,
            "terminated": st.terminated,
            "truncated": st.truncated,
        });
        if let (Some(s), Some(m)) = (st.success, line.as_object_mut()) {
            m.insert("success".into(), Value::Bool(s));
        }
        writeln!(out, "{line}")?;
    }
    out.flush()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_state_actions_and_extras() {
        let r = parse_input(
            r#"{"qpos":[1,2],"qvel":[3],"actions":[[0.5],[1]],"desired_orien":[0,1,0]}"#,
        )
        .expect("valid");
        assert_eq!(r.state.qpos, vec![1.0, 2.0]);
        assert_eq!(r.actions, vec![vec![0.5f32], vec![1.0]]);
        assert_eq!(r.state.extra["desired_orien"], vec![0.0, 1.0, 0.0]);
    }

    #[test]
    fn reports_missing_and_bad_keys() {
        let e = parse_input(r#"{"qpos":[1],"actions":[]}"#)
            .err()
            .map(|e| format!("{e:#}"));
        assert!(e.is_some_and(|e| e.contains("missing key `qvel`")));
        let e = parse_input(r#"{"qpos":[1],"qvel":["x"],"actions":[]}"#)
            .err()
            .map(|e| format!("{e:#}"));
        assert!(e.is_some_and(|e| e.contains("`qvel`[0] is not a number")));
        assert!(parse_input("[1,2").is_err());
    }
}
