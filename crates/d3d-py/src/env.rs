//! The tasks seen through the frame-drop wrapper: [`Env`] (one, behind `gymnasium.make("d3d/ID")`)
//! and [`VecEnv`] (N stepped on a thread pool of their own with the GIL released, Gymnasium's
//! next-step autoreset). A dropped step's observation is zeros (paper eq. 1); the reward is the
//! delivered one (eq. 2); the truth stays in the returned bookkeeping.

use std::collections::BTreeMap;
use std::sync::Mutex;

use d3d_core::{DropConfig, DropModel, DropStats, DroppedStep, Env as _, EnvSpec, FrameDrop};
use d3d_mujoco::{EnvOptions, EnvState, MujocoTask};
use numpy::{
    PyArray1, PyArray2, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods,
};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use rayon::prelude::*;

use crate::value_error;

type Task = FrameDrop<Box<dyn MujocoTask>>;

/// The drop model of the Python arguments: `mask` (explicit flags of steps 1, 2, ...), else
/// Gilbert–Elliott with mean burst `burst_length`, else Bernoulli(`drop_rate`); validated.
pub(crate) fn drop_model(
    drop_rate: f64,
    burst_length: Option<f64>,
    mask: Option<Vec<bool>>,
) -> PyResult<DropModel> {
    let model = match (mask, burst_length) {
        (Some(_), _) if drop_rate != 0.0 => {
            return Err(value_error("mask: give a mask or a drop_rate, not both"))
        }
        (Some(_), Some(_)) => {
            return Err(value_error("mask: a mask has no burst_length"));
        }
        (Some(mask), None) => DropModel::Mask { mask },
        (None, Some(mean_burst)) => DropModel::GilbertElliott {
            rate: drop_rate,
            mean_burst,
        },
        (None, None) => DropModel::bernoulli(drop_rate),
    };
    let name = match &model {
        DropModel::GilbertElliott { rate, .. } if (0.0..1.0).contains(rate) => "burst_length",
        _ => "drop_rate",
    };
    model
        .validate()
        .map_err(|e| value_error(format!("{name}: {e}")))?;
    Ok(model)
}

fn make_task(
    id: &str,
    model: &DropModel,
    drop_seed: u64,
    use_contact_forces: Option<bool>,
) -> PyResult<Task> {
    let env = d3d_mujoco::make(id, &EnvOptions { use_contact_forces }).map_err(value_error)?;
    FrameDrop::new(
        env,
        DropConfig {
            model: model.clone(),
            seed: drop_seed,
        },
    )
    .map_err(|e| value_error(format!("drop_rate: {e}")))
}

/// The episode's drop bookkeeping into a step's `info`.
fn stats_dict(s: &DropStats, d: &Bound<'_, PyDict>) -> PyResult<()> {
    d.set_item("true_return", s.true_return)?;
    d.set_item("delivered_return", s.delivered_return)?;
    d.set_item("pending_reward", s.pending_reward)?;
    d.set_item("steps", s.steps)?;
    d.set_item("dropped_steps", s.dropped)?;
    d.set_item("drop_fraction", s.drop_fraction)?;
    d.set_item("longest_dropped_run", s.longest_dropped_run)?;
    Ok(())
}

/// The task's action bounds (low, high).
fn action_bounds(spec: &EnvSpec) -> (Vec<f32>, Vec<f32>) {
    (spec.action_low.clone(), spec.action_high.clone())
}

/// One task under frame drops (the native half of `d3d.envs.D3DEnv`).
#[pyclass(module = "d3d._d3d")]
pub struct Env {
    task: Mutex<Task>,
    spec: EnvSpec,
}

impl Env {
    fn task(&self) -> std::sync::MutexGuard<'_, Task> {
        self.task.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[pymethods]
impl Env {
    #[new]
    #[pyo3(signature = (id, drop_rate=0.0, burst_length=None, mask=None, drop_seed=0, use_contact_forces=None))]
    fn new(
        id: &str,
        drop_rate: f64,
        burst_length: Option<f64>,
        mask: Option<Vec<bool>>,
        drop_seed: u64,
        use_contact_forces: Option<bool>,
    ) -> PyResult<Self> {
        let model = drop_model(drop_rate, burst_length, mask)?;
        let task = make_task(id, &model, drop_seed, use_contact_forces)?;
        let spec = task.inner().spec().clone();
        Ok(Self {
            task: Mutex::new(task),
            spec,
        })
    }

    #[getter]
    fn id(&self) -> &str {
        &self.spec.id
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.spec.obs_dim
    }
    #[getter]
    fn act_dim(&self) -> usize {
        self.spec.act_dim
    }
    #[getter]
    fn max_episode_steps(&self) -> usize {
        self.spec.max_episode_steps
    }
    #[getter]
    fn action_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        action_bounds(&self.spec)
    }
    /// The drop model (`model`: bernoulli / gilbert-elliott / mask, and its parameters) and the
    /// drop seed, as JSON text.
    #[getter]
    fn drop_config(&self) -> PyResult<String> {
        serde_json::to_string(self.task().config()).map_err(value_error)
    }

    /// Starts an episode (`seed`: reseeds the task and the drop pattern, None continues their
    /// streams); the reset observation is never dropped.
    #[pyo3(signature = (seed=None))]
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seed: Option<u64>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let obs = self.task().reset(seed).map_err(value_error)?;
        Ok(PyArray1::from_vec(py, obs))
    }

    /// One step: (observation, delivered reward, terminated, truncated, info), the observation
    /// zeros on a dropped step; info has `dropped`, `true_reward`, the episode's bookkeeping
    /// (`true_return`, `delivered_return`, `pending_reward`, ...) and, on Adroit, `success`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &self,
        py: Python<'py>,
        action: PyReadonlyArray1<'py, f32>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f64>>,
        f64,
        bool,
        bool,
        Bound<'py, PyDict>,
    )> {
        let action = action.as_slice().map_err(value_error)?;
        let mut task = self.task();
        let st = task
            .step(action)
            .map_err(|e| value_error(format!("action: {e}")))?;
        let info = PyDict::new(py);
        info.set_item("dropped", st.dropped)?;
        info.set_item("true_reward", st.true_reward)?;
        if let Some(s) = st.success {
            info.set_item("success", s)?;
        }
        stats_dict(task.stats(), &info)?;
        let obs = st.obs.unwrap_or_else(|| vec![0.0; self.spec.obs_dim]);
        Ok((
            PyArray1::from_vec(py, obs),
            st.reward,
            st.terminated,
            st.truncated,
            info,
        ))
    }

    /// The simulator state: `qpos`, `qvel` and, on Adroit, the task's own keys.
    fn get_state(&self) -> BTreeMap<String, Vec<f64>> {
        let EnvState { qpos, qvel, extra } = self.task().inner().get_state();
        let mut out = extra;
        out.insert("qpos".into(), qpos);
        out.insert("qvel".into(), qvel);
        out
    }

    /// Sets the state as Gymnasium's `set_state` does (then `mj_forward`) and returns its
    /// observation; `state` as [`Env::get_state`] gives it.
    fn set_state<'py>(
        &self,
        py: Python<'py>,
        mut state: BTreeMap<String, Vec<f64>>,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let mut take = |k: &str| {
            state
                .remove(k)
                .ok_or_else(|| value_error(format!("state: missing `{k}`")))
        };
        let qpos = take("qpos")?;
        let qvel = take("qvel")?;
        let st = EnvState {
            qpos,
            qvel,
            extra: state,
        };
        let obs = self
            .task()
            .inner_mut()
            .set_state(&st)
            .map_err(|e| value_error(format!("state: {e}")))?;
        Ok(PyArray1::from_vec(py, obs))
    }
}

/// What a step of every env of a [`VecEnv`] returns, before it becomes numpy arrays.
struct Batch {
    obs: Vec<f64>,
    reward: Vec<f64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    dropped: Vec<bool>,
    true_reward: Vec<f64>,
    true_return: Vec<f64>,
}

type StepOut<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyArray1<bool>>,
    Bound<'py, PyDict>,
);

/// N copies of a task under frame drops, stepped together on `threads` threads with the GIL
/// released. Autoreset is Gymnasium's next-step mode: the step after an env's episode ended
/// resets it (the action is ignored) and returns its reset observation, reward 0 and no flags.
#[pyclass(module = "d3d._d3d")]
pub struct VecEnv {
    state: Mutex<VecState>,
    spec: EnvSpec,
    pool: rayon::ThreadPool,
}

struct VecState {
    tasks: Vec<Task>,
    /// The env's episode ended at the last step: the next one resets it.
    ended: Vec<bool>,
}

impl VecEnv {
    fn state(&self) -> std::sync::MutexGuard<'_, VecState> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[pymethods]
impl VecEnv {
    #[new]
    #[pyo3(signature = (id, num_envs, drop_rate=0.0, burst_length=None, mask=None, drop_seed=0, use_contact_forces=None, threads=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        id: &str,
        num_envs: usize,
        drop_rate: f64,
        burst_length: Option<f64>,
        mask: Option<Vec<bool>>,
        drop_seed: u64,
        use_contact_forces: Option<bool>,
        threads: Option<usize>,
    ) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(value_error("num_envs: must be at least 1"));
        }
        let threads = threads.unwrap_or_else(d3d_algos::runtime::cores);
        if !(1..=1024).contains(&threads) {
            return Err(value_error("threads: must be 1 to 1024"));
        }
        let model = drop_model(drop_rate, burst_length, mask)?;
        let tasks = (0..num_envs)
            .map(|_| make_task(id, &model, drop_seed, use_contact_forces))
            .collect::<PyResult<Vec<_>>>()?;
        let spec = tasks[0].inner().spec().clone();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| value_error(format!("threads: {e}")))?;
        Ok(Self {
            state: Mutex::new(VecState {
                ended: vec![false; num_envs],
                tasks,
            }),
            spec,
            pool,
        })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.state().tasks.len()
    }
    #[getter]
    fn id(&self) -> &str {
        &self.spec.id
    }
    #[getter]
    fn obs_dim(&self) -> usize {
        self.spec.obs_dim
    }
    #[getter]
    fn act_dim(&self) -> usize {
        self.spec.act_dim
    }
    #[getter]
    fn max_episode_steps(&self) -> usize {
        self.spec.max_episode_steps
    }
    #[getter]
    fn action_bounds(&self) -> (Vec<f32>, Vec<f32>) {
        action_bounds(&self.spec)
    }

    /// Resets every env, env i with `seeds[i]` (None: its streams continue); returns the
    /// observations [N, obs_dim].
    fn reset<'py>(
        &self,
        py: Python<'py>,
        seeds: Vec<Option<u64>>,
    ) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let mut st = self.state();
        let n = st.tasks.len();
        if seeds.len() != n {
            return Err(value_error(format!(
                "seed: {} seeds for {n} envs",
                seeds.len()
            )));
        }
        let dim = self.spec.obs_dim;
        let st = &mut *st;
        let obs: Vec<Vec<f64>> = py
            .detach(|| {
                self.pool.install(|| {
                    st.tasks
                        .par_iter_mut()
                        .zip(seeds.par_iter())
                        .map(|(t, s)| t.reset(*s))
                        .collect::<Result<_, _>>()
                })
            })
            .map_err(value_error)?;
        st.ended.iter_mut().for_each(|e| *e = false);
        let flat: Vec<f64> = obs.into_iter().flatten().collect();
        PyArray1::from_vec(py, flat).reshape([n, dim])
    }

    /// One step of every env: actions [N, act_dim] → (observations [N, obs_dim], delivered
    /// rewards, terminated, truncated, info with arrays `dropped`, `true_reward`, `true_return`
    /// (the episode's so far) and `autoreset` (the envs reset by this step)).
    fn step<'py>(
        &self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, f32>,
    ) -> PyResult<StepOut<'py>> {
        let mut st = self.state();
        let n = st.tasks.len();
        let (obs_dim, act_dim) = (self.spec.obs_dim, self.spec.act_dim);
        let shape = actions.shape().to_vec();
        if shape != [n, act_dim] {
            return Err(value_error(format!(
                "actions: shape {shape:?}, expected [{n}, {act_dim}]"
            )));
        }
        let actions = actions.as_slice().map_err(value_error)?;
        let st = &mut *st;
        let autoreset = st.ended.clone();
        let steps: Vec<(Option<DroppedStep>, Vec<f64>, f64)> = py
            .detach(|| {
                self.pool.install(|| {
                    st.tasks
                        .par_iter_mut()
                        .zip(actions.par_chunks(act_dim))
                        .zip(st.ended.par_iter())
                        .map(|((t, a), ended)| {
                            if *ended {
                                let obs = t.reset(None)?;
                                Ok((None, obs, 0.0))
                            } else {
                                let s = t.step(a)?;
                                let ret = t.stats().true_return;
                                Ok((Some(s), Vec::new(), ret))
                            }
                        })
                        .collect::<Result<Vec<_>, d3d_core::EnvError>>()
                })
            })
            .map_err(|e| value_error(format!("actions: {e}")))?;
        let mut b = Batch {
            obs: Vec::with_capacity(n * obs_dim),
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            dropped: vec![false; n],
            true_reward: vec![0.0; n],
            true_return: vec![0.0; n],
        };
        for (i, (step, reset_obs, ret)) in steps.into_iter().enumerate() {
            match step {
                None => {
                    b.obs.extend(reset_obs);
                    st.ended[i] = false;
                }
                Some(s) => {
                    match &s.obs {
                        Some(o) => b.obs.extend_from_slice(o),
                        None => b.obs.extend(std::iter::repeat_n(0.0, obs_dim)),
                    }
                    b.reward[i] = s.reward;
                    b.terminated[i] = s.terminated;
                    b.truncated[i] = s.truncated;
                    b.dropped[i] = s.dropped;
                    b.true_reward[i] = s.true_reward;
                    b.true_return[i] = ret;
                    st.ended[i] = s.terminated || s.truncated;
                }
            }
        }
        let info = PyDict::new(py);
        info.set_item("dropped", PyArray1::from_vec(py, b.dropped))?;
        info.set_item("true_reward", PyArray1::from_vec(py, b.true_reward))?;
        info.set_item("true_return", PyArray1::from_vec(py, b.true_return))?;
        info.set_item("autoreset", PyArray1::from_vec(py, autoreset))?;
        Ok((
            PyArray1::from_vec(py, b.obs).reshape([n, obs_dim])?,
            PyArray1::from_vec(py, b.reward),
            PyArray1::from_vec(py, b.terminated),
            PyArray1::from_vec(py, b.truncated),
            info,
        ))
    }
}
