//! The registry's agents from Python ([`Agent`]: `reset(n)`, then `act` per step, batched) and
//! the evaluator ([`evaluate`]), which runs an [`Agent`] or a plain Python callable
//! `(observations, dropped) -> actions` under the CLI's protocol, seeds and report.

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::rc::Rc;

use d3d_algos::evaluate::{EnvRule, EvalSpec, LoadOptions, LoadedAgent};
use d3d_algos::policies::{resolve_policy, PolicyChoice};
use d3d_algos::{EnvBinding, EvalAgent};
use d3d_core::{Agent as CoreAgent, DropModel, EnvError, Estimation};
use d3d_nn::diffusion::{Sampler, WarmStartConfig};
use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;

use crate::progress::Bar;
use crate::{check_exists, value_error};

fn parse_estimation(s: &str) -> PyResult<Estimation> {
    s.parse()
        .map_err(|e| value_error(format!("estimation: {e}")))
}

/// A trained agent, batched over N episodes: `reset(n)`, then one `act` per step; the first
/// `act` after a reset gets the reset observations (never dropped).
#[pyclass(module = "d3d._d3d", unsendable)]
pub struct Agent {
    loaded: LoadedAgent,
    binding: EnvBinding,
    estimation: Estimation,
    seed: u64,
    /// Episodes of the last `reset`.
    n: usize,
    /// The episode seeds of a `reset` whose first observations have not come yet.
    pending: Option<Vec<u64>>,
}

/// The agent `source` names: a run folder of any registered algorithm, or (as `--policy`)
/// `expert` / `medium` (the shipped TD3 policies of `env`), `dapg` / `dapg-sample`, `random`,
/// or a policy file.
#[pyfunction]
#[pyo3(signature = (source, env=None, estimation=None, seed=0, device="cpu", target_return=None, sampler=None, warm_start=None, history=None))]
#[allow(clippy::too_many_arguments)]
pub fn load_agent(
    source: &str,
    env: Option<&str>,
    estimation: Option<&str>,
    seed: u64,
    device: &str,
    target_return: Option<f64>,
    sampler: Option<&str>,
    warm_start: Option<&str>,
    history: Option<usize>,
) -> PyResult<Agent> {
    let device = d3d_algos::runtime::parse_device(device).map_err(value_error)?;
    let sampler = sampler
        .map(|s| s.parse::<Sampler>())
        .transpose()
        .map_err(|e| value_error(format!("sampler: {e}")))?;
    let warm_start = warm_start
        .map(|w| match w {
            "off" => Ok(None),
            w => w.parse::<WarmStartConfig>().map(Some),
        })
        .transpose()
        .map_err(|e| value_error(format!("warm_start: {e} or off")))?;
    let opts = LoadOptions {
        device,
        target_return,
        sampler,
        warm_start,
        history,
    };
    let path = PathBuf::from(source);
    let mut loaded = if path.is_dir() {
        d3d_algos::registry::load_run(&path, &opts).map_err(value_error)?
    } else {
        opts.no_planner_options("the --policy agents have no planner")
            .map_err(value_error)?;
        let env_guess = env.unwrap_or("Hopper-v4");
        let choice = resolve_policy(source, env_guess)
            .map_err(|e| value_error(format!("--policy {source}: {e}")))?;
        match choice {
            PolicyChoice::Random => LoadedAgent::random(),
            PolicyChoice::File(p) => {
                check_exists("policy", &p)?;
                LoadedAgent::policy_file(&p, "td3", "TD3", "--policy", device)
                    .map_err(value_error)?
            }
            PolicyChoice::Dapg { path, action } => {
                LoadedAgent::dapg(&path, action, env_guess).map_err(value_error)?
            }
        }
    };
    let binding = EnvBinding::new(&mut loaded, env, None).map_err(value_error)?;
    let has = loaded.agent.estimations();
    let estimation = match estimation {
        None => has[0],
        Some(e) => {
            let e = parse_estimation(e)?;
            if !has.contains(&e) {
                return Err(value_error(format!(
                    "estimation: {} runs only {}",
                    loaded.name,
                    has.iter().map(|e| e.name()).collect::<Vec<_>>().join(", ")
                )));
            }
            e
        }
    };
    loaded
        .agent
        .setting(estimation, seed)
        .map_err(value_error)?;
    Ok(Agent {
        loaded,
        binding,
        estimation,
        seed,
        n: 0,
        pending: None,
    })
}

#[pymethods]
impl Agent {
    /// The registry tag (`d3d`, `dt`, ...; `td3` for a policy file, `random`, `dapg`).
    #[getter]
    fn algo(&self) -> &str {
        &self.loaded.algo
    }
    /// The method's name as papers write it.
    #[getter]
    fn name(&self) -> &str {
        &self.loaded.name
    }
    /// One line saying what runs.
    #[getter]
    fn summary(&self) -> &str {
        &self.loaded.summary
    }
    /// The task it acts on.
    #[getter]
    fn env(&self) -> &str {
        &self.binding.id
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.binding.spec.obs_dim
    }
    #[getter]
    fn act_dim(&self) -> usize {
        self.binding.spec.act_dim
    }
    #[getter]
    fn estimation(&self) -> &'static str {
        self.estimation.name()
    }
    /// The estimation modes it can run (`hold` only for every baseline).
    #[getter]
    fn estimations(&self) -> Vec<&'static str> {
        self.loaded
            .agent
            .estimations()
            .iter()
            .map(|e| e.name())
            .collect()
    }

    /// Starts `n` episodes (episode i with seed `seeds[i]`, default i); the next `act` gets
    /// their first observations.
    #[pyo3(signature = (n, seeds=None))]
    fn reset(&mut self, n: usize, seeds: Option<Vec<u64>>) -> PyResult<()> {
        if !(1..=d3d_algos::evaluate::MAX_BATCH * 64).contains(&n) {
            return Err(value_error("n: must be at least 1"));
        }
        let seeds = seeds.unwrap_or_else(|| (0..n as u64).collect());
        if seeds.len() != n {
            return Err(value_error(format!(
                "seeds: {} seeds for n = {n}",
                seeds.len()
            )));
        }
        self.n = n;
        self.pending = Some(seeds);
        Ok(())
    }

    /// One decision for every episode: `observations` [n, obs_dim] (rows where `dropped` is
    /// true are ignored: the agent puts its own estimate there), `rewards` the delivered
    /// rewards of the last step (eq. 2; DT and DeFog need them), `active` false for episodes
    /// that are over. Returns the actions [n, act_dim] (float32).
    #[pyo3(signature = (observations, dropped=None, rewards=None, active=None))]
    fn act<'py>(
        &mut self,
        py: Python<'py>,
        observations: PyReadonlyArray2<'py, f64>,
        dropped: Option<PyReadonlyArray1<'py, bool>>,
        rewards: Option<PyReadonlyArray1<'py, f64>>,
        active: Option<PyReadonlyArray1<'py, bool>>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let n = self.n;
        if n == 0 {
            return Err(value_error("act: call reset(n) first"));
        }
        let dim = self.binding.spec.obs_dim;
        let shape = observations.shape().to_vec();
        if shape != [n, dim] {
            return Err(value_error(format!(
                "observations: shape {shape:?}, expected [{n}, {dim}] (reset(n) started {n})"
            )));
        }
        let flags = |a: Option<PyReadonlyArray1<'py, bool>>, what: &str, default: bool| match a {
            None => Ok(vec![default; n]),
            Some(a) => {
                let v = a.as_slice().map_err(value_error)?.to_vec();
                if v.len() != n {
                    return Err(value_error(format!(
                        "{what}: {} values for n = {n}",
                        v.len()
                    )));
                }
                Ok(v)
            }
        };
        let dropped = flags(dropped, "dropped", false)?;
        let active = flags(active, "active", true)?;
        let obs_flat = observations.as_slice().map_err(value_error)?;
        let obs: Vec<Option<Vec<f64>>> = obs_flat
            .chunks(dim)
            .zip(dropped.iter().zip(&active))
            .map(|(o, (d, a))| (!d && *a).then(|| o.to_vec()))
            .collect();
        let reads_rewards = self.loaded.agent.reads_rewards();
        let agent = self.loaded.agent.agent();
        let rewards = match rewards {
            Some(r) => {
                let v = r.as_slice().map_err(value_error)?.to_vec();
                if v.len() != n {
                    return Err(value_error(format!(
                        "rewards: {} values for n = {n}",
                        v.len()
                    )));
                }
                v
            }
            None if self.pending.is_none() && reads_rewards => {
                return Err(value_error(format!(
                    "rewards: {} conditions on the return to go: pass the delivered rewards \
                     of the last step",
                    self.loaded.name
                )))
            }
            None => vec![0.0; n],
        };
        if let Some(seeds) = self.pending.take() {
            if obs.iter().any(|o| o.is_none()) {
                self.pending = Some(seeds);
                return Err(value_error(
                    "observations: the first act after reset needs every episode's reset \
                     observation (none dropped or inactive)",
                ));
            }
            let first: Vec<Vec<f64>> = obs.iter().flatten().cloned().collect();
            agent.reset(&seeds, &first).map_err(value_error)?;
        }
        let actions = agent.act(&obs, &rewards, &active).map_err(value_error)?;
        let act_dim = self.binding.spec.act_dim;
        let flat: Vec<f32> = actions.into_iter().flatten().collect();
        PyArray1::from_vec(py, flat).reshape([n, act_dim])
    }

    /// The states the agent put in place of the dropped observations at its last `act`
    /// ([n, obs_dim], NaN rows where it put none); None for agents that hold the last one.
    fn substitutes<'py>(&mut self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
        let dim = self.binding.spec.obs_dim;
        let n = self.n;
        let Some(subs) = self.loaded.agent.agent().substitutes() else {
            return Ok(None);
        };
        let mut flat = Vec::with_capacity(n * dim);
        for i in 0..n {
            match subs.get(i).and_then(|s| s.as_ref()) {
                Some(s) => flat.extend_from_slice(s),
                None => flat.extend(std::iter::repeat_n(f64::NAN, dim)),
            }
        }
        Ok(Some(PyArray1::from_vec(py, flat).reshape([n, dim])?))
    }

    fn __repr__(&self) -> String {
        format!(
            "<d3d.Agent {} on {}, estimation {}>",
            self.loaded.summary,
            self.binding.id,
            self.estimation.name()
        )
    }
}

/// A Python callable `(observations [n, obs_dim] float64, dropped [n] bool) -> actions
/// [n, act_dim]` as an agent. Dropped rows are zeros (eq. 1), or the last received observation
/// with `hold_last`; episodes that are over come as dropped rows, their actions ignored. A
/// callable with a `reset(n)` method has it called as each batch of episodes starts.
struct PyPolicy {
    f: Py<PyAny>,
    obs_dim: usize,
    act_dim: usize,
    hold_last: bool,
    last: Vec<Vec<f64>>,
    /// The exception the callable raised, re-raised as it is once the evaluator stops.
    error: Rc<RefCell<Option<PyErr>>>,
}

impl PyPolicy {
    fn fail(&self, e: PyErr) -> EnvError {
        *self.error.borrow_mut() = Some(e);
        EnvError::Invalid("the policy raised an exception".into())
    }
}

impl CoreAgent for PyPolicy {
    fn reset(&mut self, _seeds: &[u64], first_obs: &[Vec<f64>]) -> Result<(), EnvError> {
        self.last = first_obs.to_vec();
        Python::attach(|py| {
            let f = self.f.bind(py);
            if f.hasattr("reset")? {
                f.call_method1("reset", (first_obs.len(),))?;
            }
            Ok::<_, PyErr>(())
        })
        .map_err(|e| self.fail(e))
    }

    fn act(
        &mut self,
        obs: &[Option<Vec<f64>>],
        _reward: &[f64],
        _active: &[bool],
    ) -> Result<Vec<Vec<f32>>, EnvError> {
        let n = obs.len();
        let (dim, act_dim) = (self.obs_dim, self.act_dim);
        let mut flat = Vec::with_capacity(n * dim);
        let mut dropped = Vec::with_capacity(n);
        for (i, o) in obs.iter().enumerate() {
            match o {
                Some(o) => {
                    flat.extend_from_slice(o);
                    self.last[i].clone_from(o);
                }
                None if self.hold_last => flat.extend_from_slice(&self.last[i]),
                None => flat.extend(std::iter::repeat_n(0.0, dim)),
            }
            dropped.push(o.is_none());
        }
        let out = Python::attach(|py| -> PyResult<Vec<f32>> {
            let o = PyArray1::from_vec(py, flat).reshape([n, dim])?;
            let d = PyArray1::from_vec(py, dropped);
            let a = self.f.bind(py).call1((o, d))?;
            let np = py.import("numpy")?;
            let a = np.call_method1("ascontiguousarray", (a, "float32"))?;
            let a = a.cast_into::<numpy::PyArrayDyn<f32>>()?;
            let shape = a.shape().to_vec();
            if shape != [n, act_dim] {
                return Err(value_error(format!(
                    "the policy returned actions of shape {shape:?}, expected [{n}, {act_dim}]"
                )));
            }
            Ok(a.readonly().as_slice().map_err(value_error)?.to_vec())
        })
        .map_err(|e| self.fail(e))?;
        Ok(out.chunks(act_dim).map(|c| c.to_vec()).collect())
    }
}

struct PyPolicyEval(PyPolicy);

impl EvalAgent for PyPolicyEval {
    fn agent(&mut self) -> &mut dyn CoreAgent {
        &mut self.0
    }
}

/// Lets a registry agent's evaluation cross `py.detach`, which asks for `Send` only so that no
/// Python object is touched without the GIL.
struct NoPython<T>(T);

// SAFETY: only a registry agent (Rust networks, no Python object) and the evaluation's spec
// and progress are wrapped, and `detach` runs the closure on the calling thread; the progress
// takes the GIL itself (`Python::attach`) for its signal check. The Python callable's agent is
// never wrapped.
unsafe impl<T> Send for NoPython<T> {}

impl<T> NoPython<T> {
    fn into_inner(self) -> T {
        self.0
    }
}

/// Evaluates `agent` (an [`Agent`] or a callable) under frame drops exactly as `d3d eval`
/// does and returns its report as JSON text (written to `json` too, atomically, if given).
#[pyfunction]
#[pyo3(signature = (agent, env=None, drop_rates=None, episodes=10, seed=0, estimation=None, burst_length=None, hold_last=false, label=None, dataset=None, json=None, threads=None, progress=true))]
#[allow(clippy::too_many_arguments)]
pub fn evaluate(
    py: Python<'_>,
    agent: &Bound<'_, PyAny>,
    env: Option<&str>,
    drop_rates: Option<Vec<f64>>,
    episodes: usize,
    seed: u64,
    estimation: Option<Vec<String>>,
    burst_length: Option<f64>,
    hold_last: bool,
    label: Option<String>,
    dataset: Option<String>,
    json: Option<PathBuf>,
    threads: Option<usize>,
    progress: bool,
) -> PyResult<String> {
    if let Some(t) = threads {
        d3d_nn::set_threads(t).map_err(|e| value_error(format!("threads: {e}")))?;
    }
    let rates = drop_rates.unwrap_or_else(|| vec![0.0, 0.2, 0.4, 0.6, 0.8]);
    let drops = rates
        .iter()
        .map(|&r| crate::env::drop_model(r, burst_length, None))
        .collect::<PyResult<Vec<DropModel>>>()?;
    let estimations = match estimation {
        None => vec![Estimation::Iterative, Estimation::Direct, Estimation::Hold],
        Some(v) => v
            .iter()
            .map(|s| parse_estimation(s))
            .collect::<PyResult<_>>()?,
    };
    let drop_model = if burst_length.is_some() {
        "gilbertelliott"
    } else {
        "bernoulli"
    };
    let spec = |binding: EnvBinding| EvalSpec {
        env: binding,
        drops: drops.clone(),
        drop_model: drop_model.into(),
        estimations: estimations.clone(),
        episodes,
        seed,
        label: label.clone(),
        dataset: dataset.clone(),
    };
    let bar = |spec: &EvalSpec, a: &LoadedAgent| Bar::new(progress, spec.max_steps(a), "env steps");
    let report = if let Ok(mut a) = agent.cast::<Agent>().map(|a| a.borrow_mut()) {
        let a = &mut *a;
        let binding = match env {
            Some(id) if id != a.binding.id => {
                EnvBinding::new(&mut a.loaded, Some(id), None).map_err(value_error)?
            }
            _ => a.binding.clone(),
        };
        let spec = spec(binding);
        let mut bar = bar(&spec, &a.loaded);
        // a registry agent runs with the GIL released, so Python threads go on meanwhile
        let job = NoPython((&mut a.loaded, &spec, &mut bar));
        let report = py.detach(move || {
            let (loaded, spec, bar) = job.into_inner();
            d3d_algos::evaluate(loaded, spec, bar)
        });
        // the agent's own setting again, its episodes to be started anew
        a.loaded
            .agent
            .setting(a.estimation, a.seed)
            .map_err(value_error)?;
        a.n = 0;
        a.pending = None;
        bar.finish(report, value_error)?
    } else if agent.is_callable() {
        let id = env.ok_or_else(|| value_error("env: a callable policy needs env"))?;
        let (obs_dim, act_dim) = d3d_mujoco::dims(id, &Default::default())
            .map_err(|e| value_error(format!("env: {e}")))?;
        let error = Rc::new(RefCell::new(None));
        let policy = PyPolicy {
            f: agent.clone().unbind(),
            obs_dim,
            act_dim,
            hold_last,
            last: Vec::new(),
            error: error.clone(),
        };
        let name = label.clone().unwrap_or_else(|| "python".into());
        let what = agent
            .getattr("__qualname__")
            .or_else(|_| agent.get_type().getattr("__qualname__"))
            .map(|q| q.to_string())
            .unwrap_or_else(|_| "callable".into());
        let mut extra = BTreeMap::new();
        extra.insert("policy".into(), format!("python:{what}").into());
        extra.insert("hold_last".into(), hold_last.into());
        let mut loaded = LoadedAgent {
            algo: "python".into(),
            name: name.clone(),
            origin: "policy".into(),
            env_rule: EnvRule::Policy { env: id.into() },
            dims: Some((obs_dim, act_dim)),
            use_contact_forces: None,
            summary: format!("{name} (Python callable {what})"),
            extra,
            agent: Box::new(PyPolicyEval(policy)),
        };
        let binding = EnvBinding::new(&mut loaded, Some(id), None).map_err(value_error)?;
        let spec = spec(binding);
        let mut bar = bar(&spec, &loaded);
        let report = d3d_algos::evaluate(&mut loaded, &spec, &mut bar);
        if let Some(e) = error.borrow_mut().take() {
            return Err(e);
        }
        bar.finish(report, value_error)?
    } else {
        return Err(pyo3::exceptions::PyTypeError::new_err(
            "agent: expected a d3d.Agent or a callable (observations, dropped) -> actions",
        ));
    };
    if let Some(path) = &json {
        report
            .write(path)
            .map_err(|e| value_error(format!("json {}: {e}", path.display())))?;
    }
    report.to_json().map_err(value_error)
}
