//! Adroit hand tasks (AdroitHandDoor/Pen/Relocate/Hammer-v1, and -v2) with the semantics of
//! gymnasium-robotics 1.4.2: `gymnasium_robotics/envs/adroit_hand/adroit_{door,pen,relocate,
//! hammer}.py` (model load, actuator gain/bias edits, action rescaling, observations, dense
//! rewards, `info["success"]`, `reset_model`, `get_env_state`/`set_env_state`), on gymnasium
//! 1.4.0's `envs/mujoco/mujoco_env.py` (`set_state`, `do_simulation`) under the `TimeLimit`
//! wrapper, and `gymnasium_robotics/utils/rotations.py` (`euler2quat`, `quat2euler`).
//!
//! What is the same in all four tasks is written once in `Adroit`; a `Task` supplies the
//! task's object ids, observation, reward, episode placement and state extras.
//!
//! Differences from `gymnasium.make(id)`, on purpose:
//! - `AdroitHandPen-v1` is registered with `max_episode_steps=200`; d3d uses 100 (the D3D
//!   paper's and D4RL's pen episode length). The parity reference passes `max_episode_steps=100`.
//! - The placement RNG is `ChaCha8Rng`, not NumPy's PCG64: the same seed gives another placement
//!   than Gymnasium (the placement distributions are Gymnasium's).
//!
//! The `-v1` rewards are those of gymnasium-robotics 1.4.2, which differ from D4RL's `-v0` envs
//! for door, relocate and hammer: the "get to handle / object / hammer" term is `+0.1·distance`
//! (since gymnasium-robotics 1.2.1's refactor) where D4RL's is `-0.1·distance`, so it pays the
//! hand for moving away from the object. The `-v2` IDs are the same tasks with D4RL's sign, as
//! upstream fixed it (Gymnasium-Robotics PRs #220 and #306, released after 1.4.2); pen has no
//! such term and its `-v2` is its `-v1`. D4RL's normalization constants hold for `-v2`.

use std::sync::Arc;

use d3d_core::{Env, EnvError, EnvSpec, Step};
use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::sim::{asset_path, load_model, Sim};
use crate::{EnvOptions, EnvState, MujocoTask};

/// Every Adroit env of gymnasium-robotics uses `frame_skip=5` (timestep 0.002, so dt = 0.01).
const FRAME_SKIP: usize = 5;

/// The data type every task reads from.
type Data = MjData<Arc<MjModel>>;

/// The Adroit IDs this module builds: gymnasium-robotics 1.4.2's `-v1`, then the `-v2` with
/// D4RL's reward sign.
pub const IDS: &[&str] = &[
    Door::IDS[0],
    Pen::IDS[0],
    Relocate::IDS[0],
    Hammer::IDS[0],
    Door::IDS[1],
    Pen::IDS[1],
    Relocate::IDS[1],
    Hammer::IDS[1],
];

/// The reward version of an Adroit ID.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Version {
    /// gymnasium-robotics 1.4.2: the reach term `+0.1·distance`.
    V1,
    /// D4RL's and upstream's fix: `-0.1·distance`.
    V2,
}

impl Version {
    /// The sign of the reach term's 0.1·distance.
    fn reach_sign(self) -> f64 {
        match self {
            Self::V1 => 1.0,
            Self::V2 => -1.0,
        }
    }
}

/// Builds the Adroit task `id`; `Ok(None)` when `id` is not an Adroit ID.
pub fn make(id: &str, opts: &EnvOptions) -> Result<Option<Box<dyn MujocoTask>>, EnvError> {
    fn build<T: Task>(version: Version) -> Result<Box<dyn MujocoTask>, EnvError> {
        Ok(Box::new(Adroit::<T>::new(version)?))
    }
    type Build = fn(Version) -> Result<Box<dyn MujocoTask>, EnvError>;
    fn find<T: Task>(id: &str) -> Option<(Build, Version)> {
        match T::IDS.iter().position(|i| *i == id)? {
            0 => Some((build::<T>, Version::V1)),
            _ => Some((build::<T>, Version::V2)),
        }
    }
    let Some((build, version)) = find::<Door>(id)
        .or_else(|| find::<Pen>(id))
        .or_else(|| find::<Relocate>(id))
        .or_else(|| find::<Hammer>(id))
    else {
        return Ok(None);
    };
    if opts.use_contact_forces.is_some() {
        return Err(EnvError::Invalid(format!(
            "`use_contact_forces` is an Ant option; {id} does not take it"
        )));
    }
    build(version).map(Some)
}

// ---------------------------------------------------------------------------------------------
// What every Adroit env shares
// ---------------------------------------------------------------------------------------------

/// A model array entry that fixes an episode (goal, target or object placement).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Field {
    BodyPos(usize),
    BodyQuat(usize),
    SitePos(usize),
}

impl Field {
    fn len(self) -> usize {
        match self {
            Field::BodyPos(_) | Field::SitePos(_) => 3,
            Field::BodyQuat(_) => 4,
        }
    }

    fn read(self, model: &MjModel) -> &[f64] {
        match self {
            Field::BodyPos(body) => &model.body_pos()[body],
            Field::BodyQuat(body) => &model.body_quat()[body],
            Field::SitePos(site) => &model.site_pos()[site],
        }
    }

    fn slot(self, model: &mut MjModel) -> &mut [f64] {
        match self {
            Field::BodyPos(body) => &mut model.body_pos_mut()[body],
            Field::BodyQuat(body) => &mut model.body_quat_mut()[body],
            Field::SitePos(site) => &mut model.site_pos_mut()[site],
        }
    }
}

/// A new value for a [`Field`] (`value` has `field.len()` entries).
#[derive(Debug, Clone, PartialEq)]
struct ModelEdit {
    field: Field,
    value: Vec<f64>,
}

impl ModelEdit {
    fn new(field: Field, value: &[f64]) -> Self {
        Self {
            field,
            value: value.to_vec(),
        }
    }

    fn apply(&self, model: &mut MjModel) {
        for (slot, v) in self.field.slot(model).iter_mut().zip(&self.value) {
            *slot = *v;
        }
    }

    fn is_current(&self, model: &MjModel) -> bool {
        self.field.read(model) == self.value.as_slice()
    }
}

/// Where `get_env_state` reads a key's values.
#[derive(Debug, Clone, Copy)]
enum Source {
    Model(Field),
    BodyXpos(usize),
    SiteXpos(usize),
    /// `qpos[:n]`.
    QposHead(usize),
}

/// One key of gymnasium-robotics' env-state dict beyond qpos/qvel: where `get_env_state`
/// reads it and which model field `set_env_state` writes it to (`None`: informational only,
/// `set_state` accepts and ignores it, so `set_state(get_state())` works).
#[derive(Debug, Clone, Copy)]
struct StateKey {
    name: &'static str,
    get: Source,
    set: Option<Field>,
}

impl StateKey {
    /// A model field read and written as it is.
    fn field(name: &'static str, field: Field) -> Self {
        Self {
            name,
            get: Source::Model(field),
            set: Some(field),
        }
    }

    /// A key `get_env_state` reports and `set_env_state` does not read.
    fn info(name: &'static str, get: Source) -> Self {
        Self {
            name,
            get,
            set: None,
        }
    }

    fn read(&self, data: &Data) -> Vec<f64> {
        match self.get {
            Source::Model(field) => field.read(data.model()).to_vec(),
            Source::BodyXpos(body) => body_xpos(data, body).to_vec(),
            Source::SiteXpos(site) => site_xpos(data, site).to_vec(),
            Source::QposHead(n) => data.qpos()[..n.min(data.qpos().len())].to_vec(),
        }
    }
}

/// The part of an Adroit env that differs between tasks.
trait Task: Sized + Send + 'static {
    /// Gymnasium IDs: the `-v1` and the `-v2` (D4RL's reward sign).
    const IDS: [&'static str; 2];
    /// Model XML under the assets folder.
    const XML: &'static str;
    const OBS_DIM: usize;
    /// nq = nv and nu of the model (the observation slices rely on them).
    const NQ: usize;
    const ACT_DIM: usize;
    /// `TimeLimit`'s `max_episode_steps`.
    const MAX_EPISODE_STEPS: usize;

    /// Looks up the ids of the task's bodies, sites, joints and sensors.
    fn new(model: &MjModel) -> Result<Self, EnvError>;
    /// `reset_model`'s placement draws, in Gymnasium's order, as model edits.
    fn sample_placement(&self, model: &MjModel, rng: &mut ChaCha8Rng) -> Vec<ModelEdit>;
    /// Runs after `reset_model`'s `set_state` (pen measures its lengths there).
    fn after_reset(&mut self, _data: &Data) {}
    /// The keys of `get_env_state`/`set_env_state` beyond qpos/qvel.
    fn state_keys(&self) -> Vec<StateKey>;
    /// `_get_obs`.
    fn obs(&self, data: &Data) -> Vec<f64>;
    /// The dense reward of `step` and `info["success"]`; `reach` is the sign of the
    /// "get to the object" term's 0.1·distance ([`Version::reach_sign`]).
    fn reward(&self, data: &Data, reach: f64) -> Outcome;
}

/// What a step scores: the dense reward and `info["success"]`.
struct Outcome {
    reward: f64,
    success: bool,
}

/// An Adroit env: gymnasium-robotics' `AdroitHand*Env` inside `TimeLimit`.
struct Adroit<T: Task> {
    task: T,
    version: Version,
    sim: Sim,
    spec: EnvSpec,
    /// `np.mean(actuator_ctrlrange, axis=1)` and `0.5 * (high - low)`.
    act_mean: Vec<f64>,
    act_rng: Vec<f64>,
    rng: ChaCha8Rng,
    state_keys: Vec<StateKey>,
    /// `TimeLimit._elapsed_steps`; `None` until the first reset (`OrderEnforcing`).
    elapsed: Option<usize>,
}

impl<T: Task> Adroit<T> {
    fn new(version: Version) -> Result<Self, EnvError> {
        let id = match version {
            Version::V1 => T::IDS[0],
            Version::V2 => T::IDS[1],
        };
        let model = load_model_with_gains(T::XML)?;
        let task = T::new(&model)?;
        let sim = Sim::from_model(Arc::new(model), FRAME_SKIP);
        for (what, expected, got) in [
            ("nq", T::NQ, sim.nq()),
            ("nv", T::NQ, sim.nv()),
            ("nu", T::ACT_DIM, sim.nu()),
        ] {
            if got != expected {
                return Err(EnvError::Dimension {
                    what: format!("{id} model ({}) {what}", T::XML),
                    expected,
                    got,
                });
            }
        }
        let ranges = sim.model().actuator_ctrlrange();
        let act_mean = ranges.iter().map(|r| (r[0] + r[1]) / 2.0).collect();
        let act_rng = ranges.iter().map(|r| 0.5 * (r[1] - r[0])).collect();
        let act_dim = sim.nu();
        let spec = EnvSpec {
            id: id.to_string(),
            obs_dim: T::OBS_DIM,
            act_dim,
            max_episode_steps: T::MAX_EPISODE_STEPS,
            action_low: vec![-1.0; act_dim],
            action_high: vec![1.0; act_dim],
        };
        let env = Self {
            version,
            sim,
            spec,
            act_mean,
            act_rng,
            // Gymnasium seeds an unseeded env from OS entropy.
            rng: ChaCha8Rng::from_rng(&mut rand::rng()),
            state_keys: task.state_keys(),
            elapsed: None,
            task,
        };
        let obs_len = env.task.obs(env.sim.data()).len();
        if obs_len != T::OBS_DIM {
            return Err(EnvError::Dimension {
                what: format!("{id} observation"),
                expected: T::OBS_DIM,
                got: obs_len,
            });
        }
        Ok(env)
    }

    /// Continues the simulation on a copy of the model with `edits` applied (Python writes
    /// `env.model` in place; here the model is shared with its `MjData`, so it is copied). The
    /// simulation state (qpos, qvel, warm start, ctrl, time, ...) carries over unchanged.
    fn edit_model(&mut self, edits: &[ModelEdit]) -> Result<(), EnvError> {
        let current = self.sim.data().model();
        if edits.iter().all(|e| e.is_current(current)) {
            return Ok(());
        }
        let mut model = current.clone();
        for edit in edits {
            edit.apply(&mut model);
        }
        let mut sim = Sim::from_model(Arc::new(model), FRAME_SKIP);
        sim.data_mut()
            .copy_state_from_data(self.sim.data(), MjtState::mjSTATE_INTEGRATION as u32)
            .map_err(|e| EnvError::Simulator(e.to_string()))?;
        self.sim = sim;
        Ok(())
    }
}

impl<T: Task> Env for Adroit<T> {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// `MujocoEnv.reset`: `mj_resetData`, then the task's `reset_model` (placement draws, then
    /// `set_state(init_qpos, init_qvel)`); `TimeLimit` restarts its count.
    fn reset(&mut self, seed: Option<u64>) -> Result<Vec<f64>, EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        let edits = self
            .task
            .sample_placement(self.sim.data().model(), &mut self.rng);
        self.edit_model(&edits)?;
        self.sim.reset_data();
        let (qpos, qvel) = (self.sim.init_qpos().to_vec(), self.sim.init_qvel().to_vec());
        self.sim.set_state(&qpos, &qvel)?;
        self.task.after_reset(self.sim.data());
        self.elapsed = Some(0);
        Ok(self.task.obs(self.sim.data()))
    }

    /// `step`: clip to [-1, 1], `ctrl = act_mean + a · act_rng`, `do_simulation` × 5 frames,
    /// observation, dense reward, `success`; never `terminated`; `truncated` once `TimeLimit`'s
    /// count reaches `max_episode_steps` (and on every later step, as Gymnasium's).
    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        let Some(elapsed) = self.elapsed else {
            return Err(EnvError::Invalid(format!(
                "{}: step before the first reset",
                self.spec.id
            )));
        };
        EnvError::check_vector("action", action, self.spec.act_dim)?;
        let ctrl: Vec<f64> = action
            .iter()
            .zip(self.act_mean.iter().zip(&self.act_rng))
            .map(|(&a, (&mean, &rng))| mean + f64::from(a.clamp(-1.0, 1.0)) * rng)
            .collect();
        self.sim.do_simulation(&ctrl)?;
        let obs = self.task.obs(self.sim.data());
        let reach = self.version.reach_sign();
        let Outcome { reward, success } = self.task.reward(self.sim.data(), reach);
        let elapsed = elapsed + 1;
        self.elapsed = Some(elapsed);
        Ok(Step {
            obs,
            reward,
            terminated: false,
            truncated: elapsed >= T::MAX_EPISODE_STEPS,
            success: Some(success),
        })
    }
}

impl<T: Task> MujocoTask for Adroit<T> {
    /// `get_env_state`.
    fn get_state(&self) -> EnvState {
        EnvState {
            qpos: self.sim.qpos().to_vec(),
            qvel: self.sim.qvel().to_vec(),
            extra: self
                .state_keys
                .iter()
                .map(|k| (k.name.to_string(), k.read(self.sim.data())))
                .collect(),
        }
    }

    /// `set_env_state`: the placement edits from the extras, then `set_state(qpos, qvel)`.
    fn set_state(&mut self, state: &EnvState) -> Result<Vec<f64>, EnvError> {
        EnvError::check_vector("qpos", &state.qpos, self.sim.nq())?;
        EnvError::check_vector("qvel", &state.qvel, self.sim.nv())?;
        if let Some(unknown) = (state.extra.keys())
            .find(|name| !self.state_keys.iter().any(|k| k.name == name.as_str()))
        {
            let keys: Vec<_> = self.state_keys.iter().map(|k| k.name).collect();
            return Err(EnvError::Invalid(format!(
                "{} state: unknown key `{unknown}` (it has {})",
                self.spec.id,
                keys.join(", ")
            )));
        }
        let mut edits = Vec::new();
        for key in &self.state_keys {
            let Some(field) = key.set else { continue };
            let what = format!("{} state `{}`", self.spec.id, key.name);
            let value = (state.extra.get(key.name))
                .ok_or_else(|| EnvError::Invalid(format!("{what}: missing")))?;
            EnvError::check_vector(&what, value, field.len())?;
            edits.push(ModelEdit::new(field, value));
        }
        self.edit_model(&edits)?;
        self.sim.set_state(&state.qpos, &state.qvel)?;
        Ok(self.task.obs(self.sim.data()))
    }
}

/// Loads an Adroit XML and makes gymnasium-robotics' "change actuator sensitivity" edits:
/// wrist actuators A_WRJ1..=A_WRJ0 get gain (10, 0, 0) and bias (0, -10, 0); finger actuators
/// A_FFJ3..=A_THJ0 get gain (1, 0, 0) and bias (0, -1, 0) (first three entries of each).
fn load_model_with_gains(xml: &str) -> Result<MjModel, EnvError> {
    let mut model = load_model(&asset_path(xml))?;
    let actuator = |name: &str| id_of(&model, MjtObjBase::mjOBJ_ACTUATOR, name);
    let wrist = actuator("A_WRJ1")?..=actuator("A_WRJ0")?;
    let fingers = actuator("A_FFJ3")?..=actuator("A_THJ0")?;
    for (range, kp) in [(wrist, 10.0), (fingers, 1.0)] {
        for act in range {
            // SAFETY: every Adroit actuator is a position servo (gaintype fixed, biastype
            // affine); MuJoCo reads these entries as plain coefficients, never as indices.
            let gain = unsafe { model.actuator_gainprm_mut() };
            gain[act][..3].copy_from_slice(&[kp, 0.0, 0.0]);
            model.actuator_biasprm_mut()[act][..3].copy_from_slice(&[0.0, -kp, 0.0]);
        }
    }
    Ok(model)
}

/// `MujocoModelNames`' name → id lookup, as an error when the model lacks the name.
fn id_of(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize, EnvError> {
    model
        .name_to_id(kind, name)
        .ok_or_else(|| EnvError::Simulator(format!("the model has no {kind:?} named `{name}`")))
}

/// `np.random.Generator.uniform(low, high)`: `low + (high - low) · U[0, 1)`.
fn uniform(rng: &mut ChaCha8Rng, low: f64, high: f64) -> f64 {
    low + (high - low) * rng.random::<f64>()
}

fn body_xpos(data: &Data, body: usize) -> [f64; 3] {
    data.xpos()[body]
}

fn site_xpos(data: &Data, site: usize) -> [f64; 3] {
    data.site_xpos()[site]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// `np.linalg.norm` of a vector: `sqrt(x · x)`.
fn norm(a: &[f64]) -> f64 {
    dot(a, a).sqrt()
}

// ---------------------------------------------------------------------------------------------
// gymnasium_robotics/utils/rotations.py
// ---------------------------------------------------------------------------------------------

/// `rotations.euler2quat` (static x-y-z Euler angles → w-x-y-z quaternion).
pub fn euler2quat(euler: [f64; 3]) -> [f64; 4] {
    let (ai, aj, ak) = (euler[2] / 2.0, -euler[1] / 2.0, euler[0] / 2.0);
    let (si, sj, sk) = (ai.sin(), aj.sin(), ak.sin());
    let (ci, cj, ck) = (ai.cos(), aj.cos(), ak.cos());
    let (cc, cs) = (ci * ck, ci * sk);
    let (sc, ss) = (si * ck, si * sk);
    [
        cj * cc + sj * ss,
        cj * cs - sj * sc,
        -(cj * ss + sj * cc),
        cj * sc - sj * cs,
    ]
}

/// `rotations.quat2euler` = `mat2euler(quat2mat(q))`.
pub fn quat2euler(quat: [f64; 4]) -> [f64; 3] {
    const FLOAT_EPS: f64 = f64::EPSILON;
    const EPS4: f64 = FLOAT_EPS * 4.0;
    let [w, x, y, z] = quat;
    let nq = w * w + x * x + y * y + z * z;
    let mat = if nq > FLOAT_EPS {
        let s = 2.0 / nq;
        let (xs, ys, zs) = (x * s, y * s, z * s);
        let (wx, wy, wz) = (w * xs, w * ys, w * zs);
        let (xx, xy, xz) = (x * xs, x * ys, x * zs);
        let (yy, yz, zz) = (y * ys, y * zs, z * zs);
        [
            [1.0 - (yy + zz), xy - wz, xz + wy],
            [xy + wz, 1.0 - (xx + zz), yz - wx],
            [xz - wy, yz + wx, 1.0 - (xx + yy)],
        ]
    } else {
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    };
    let cy = (mat[2][2] * mat[2][2] + mat[1][2] * mat[1][2]).sqrt();
    if cy > EPS4 {
        [
            -mat[1][2].atan2(mat[2][2]),
            -(-mat[0][2]).atan2(cy),
            -mat[0][1].atan2(mat[0][0]),
        ]
    } else {
        [0.0, -(-mat[0][2]).atan2(cy), -(-mat[1][0]).atan2(mat[1][1])]
    }
}

// ---------------------------------------------------------------------------------------------
// The four tasks
// ---------------------------------------------------------------------------------------------

/// adroit_door.py: undo the latch and swing the door open.
struct Door {
    /// `jnt_dofadr[door_hinge]` (used as a qpos index, as the source does).
    door_hinge: usize,
    grasp_site: usize,
    handle_site: usize,
    door_body: usize,
}

impl Task for Door {
    const IDS: [&'static str; 2] = ["AdroitHandDoor-v1", "AdroitHandDoor-v2"];
    const XML: &'static str = "gymnasium_robotics/adroit_hand/adroit_door.xml";
    const NQ: usize = 30;
    const ACT_DIM: usize = 28;
    const OBS_DIM: usize = 39;
    const MAX_EPISODE_STEPS: usize = 200;

    fn new(model: &MjModel) -> Result<Self, EnvError> {
        let hinge = id_of(model, MjtObjBase::mjOBJ_JOINT, "door_hinge")?;
        Ok(Self {
            door_hinge: model.jnt_dofadr()[hinge] as usize,
            grasp_site: id_of(model, MjtObjBase::mjOBJ_SITE, "S_grasp")?,
            handle_site: id_of(model, MjtObjBase::mjOBJ_SITE, "S_handle")?,
            door_body: id_of(model, MjtObjBase::mjOBJ_BODY, "frame")?,
        })
    }

    fn sample_placement(&self, _model: &MjModel, rng: &mut ChaCha8Rng) -> Vec<ModelEdit> {
        let x = uniform(rng, -0.3, -0.2);
        let y = uniform(rng, 0.25, 0.35);
        let z = uniform(rng, 0.252, 0.35);
        vec![ModelEdit::new(Field::BodyPos(self.door_body), &[x, y, z])]
    }

    fn state_keys(&self) -> Vec<StateKey> {
        vec![StateKey::field(
            "door_body_pos",
            Field::BodyPos(self.door_body),
        )]
    }

    /// qpos[1:-2], latch, door hinge, palm, handle, palm − handle, door open (±1).
    fn obs(&self, data: &Data) -> Vec<f64> {
        let qpos = data.qpos();
        let nq = qpos.len();
        let handle = site_xpos(data, self.handle_site);
        let palm = site_xpos(data, self.grasp_site);
        let door = qpos[self.door_hinge];
        let door_open = if door > 1.0 { 1.0 } else { -1.0 };
        let mut obs = Vec::with_capacity(Self::OBS_DIM);
        obs.extend_from_slice(&qpos[1..nq - 2]);
        obs.push(qpos[nq - 1]);
        obs.push(door);
        obs.extend_from_slice(&palm);
        obs.extend_from_slice(&handle);
        obs.extend_from_slice(&sub(palm, handle));
        obs.push(door_open);
        obs
    }

    fn reward(&self, data: &Data, reach: f64) -> Outcome {
        let goal_distance = data.qpos()[self.door_hinge];
        let success = goal_distance >= 1.35;
        let handle = site_xpos(data, self.handle_site);
        let palm = site_xpos(data, self.grasp_site);
        let mut reward = reach * 0.1 * norm(&sub(palm, handle));
        reward += -0.1 * (goal_distance - 1.57) * (goal_distance - 1.57);
        reward += -1e-5 * dot(data.qvel(), data.qvel());
        if goal_distance > 0.2 {
            reward += 2.0;
        }
        if goal_distance > 1.0 {
            reward += 8.0;
        }
        if goal_distance > 1.35 {
            reward += 10.0;
        }
        Outcome { reward, success }
    }
}

/// adroit_pen.py: reorient the pen to the target orientation.
struct Pen {
    target_body: usize,
    obj_body: usize,
    eps_ball_site: usize,
    obj_top: usize,
    obj_bottom: usize,
    tar_top: usize,
    tar_bottom: usize,
    /// Measured by `reset_model` (1.0 before the first reset, as in the source).
    pen_length: f64,
    tar_length: f64,
}

impl Pen {
    fn orientations(&self, data: &Data) -> ([f64; 3], [f64; 3]) {
        let scale = |v: [f64; 3], len: f64| [v[0] / len, v[1] / len, v[2] / len];
        let obj = sub(
            site_xpos(data, self.obj_top),
            site_xpos(data, self.obj_bottom),
        );
        let tar = sub(
            site_xpos(data, self.tar_top),
            site_xpos(data, self.tar_bottom),
        );
        (scale(obj, self.pen_length), scale(tar, self.tar_length))
    }
}

impl Task for Pen {
    const IDS: [&'static str; 2] = ["AdroitHandPen-v1", "AdroitHandPen-v2"];
    const XML: &'static str = "gymnasium_robotics/adroit_hand/adroit_pen.xml";
    const NQ: usize = 30;
    const ACT_DIM: usize = 24;
    const OBS_DIM: usize = 45;
    const MAX_EPISODE_STEPS: usize = 100;

    fn new(model: &MjModel) -> Result<Self, EnvError> {
        let site = |name| id_of(model, MjtObjBase::mjOBJ_SITE, name);
        Ok(Self {
            target_body: id_of(model, MjtObjBase::mjOBJ_BODY, "target")?,
            obj_body: id_of(model, MjtObjBase::mjOBJ_BODY, "Object")?,
            eps_ball_site: site("eps_ball")?,
            obj_top: site("object_top")?,
            obj_bottom: site("object_bottom")?,
            tar_top: site("target_top")?,
            tar_bottom: site("target_bottom")?,
            pen_length: 1.0,
            tar_length: 1.0,
        })
    }

    /// Target roll and pitch uniform in [-1, 1], yaw 0, as `body_quat` of `target`.
    fn sample_placement(&self, _model: &MjModel, rng: &mut ChaCha8Rng) -> Vec<ModelEdit> {
        let roll = uniform(rng, -1.0, 1.0);
        let pitch = uniform(rng, -1.0, 1.0);
        let quat = euler2quat([roll, pitch, 0.0]);
        vec![ModelEdit::new(Field::BodyQuat(self.target_body), &quat)]
    }

    fn after_reset(&mut self, data: &Data) {
        let obj = sub(
            site_xpos(data, self.obj_top),
            site_xpos(data, self.obj_bottom),
        );
        let tar = sub(
            site_xpos(data, self.tar_top),
            site_xpos(data, self.tar_bottom),
        );
        self.pen_length = norm(&obj);
        self.tar_length = norm(&tar);
    }

    fn state_keys(&self) -> Vec<StateKey> {
        vec![StateKey::field(
            "desired_orien",
            Field::BodyQuat(self.target_body),
        )]
    }

    /// qpos[:-6], pen position, pen velocity (qvel[-6:]), pen and target orientations, pen −
    /// goal position, pen − target orientation.
    fn obs(&self, data: &Data) -> Vec<f64> {
        let qpos = data.qpos();
        let qvel = data.qvel();
        let obj_pos = body_xpos(data, self.obj_body);
        let desired_pos = site_xpos(data, self.eps_ball_site);
        let (obj_orien, desired_orien) = self.orientations(data);
        let mut obs = Vec::with_capacity(Self::OBS_DIM);
        obs.extend_from_slice(&qpos[..qpos.len() - 6]);
        obs.extend_from_slice(&obj_pos);
        obs.extend_from_slice(&qvel[qvel.len() - 6..]);
        obs.extend_from_slice(&obj_orien);
        obs.extend_from_slice(&desired_orien);
        obs.extend_from_slice(&sub(obj_pos, desired_pos));
        obs.extend_from_slice(&sub(obj_orien, desired_orien));
        obs
    }

    fn reward(&self, data: &Data, _reach: f64) -> Outcome {
        let obj_pos = body_xpos(data, self.obj_body);
        let desired_loc = site_xpos(data, self.eps_ball_site);
        let (obj_orien, desired_orien) = self.orientations(data);
        let goal_distance = norm(&sub(obj_pos, desired_loc));
        let orien_similarity = dot(&obj_orien, &desired_orien);
        let success = goal_distance < 0.075 && orien_similarity > 0.95;
        let mut reward = -goal_distance + orien_similarity;
        if goal_distance < 0.075 && orien_similarity > 0.9 {
            reward += 10.0;
        }
        if goal_distance < 0.075 && orien_similarity > 0.95 {
            reward += 50.0;
        }
        if obj_pos[2] < 0.075 {
            reward -= 5.0;
        }
        Outcome { reward, success }
    }
}

/// adroit_relocate.py: move the ball to the target.
struct Relocate {
    target_site: usize,
    grasp_site: usize,
    obj_body: usize,
}

impl Task for Relocate {
    const IDS: [&'static str; 2] = ["AdroitHandRelocate-v1", "AdroitHandRelocate-v2"];
    const XML: &'static str = "gymnasium_robotics/adroit_hand/adroit_relocate.xml";
    const NQ: usize = 36;
    const ACT_DIM: usize = 30;
    const OBS_DIM: usize = 39;
    const MAX_EPISODE_STEPS: usize = 200;

    fn new(model: &MjModel) -> Result<Self, EnvError> {
        Ok(Self {
            target_site: id_of(model, MjtObjBase::mjOBJ_SITE, "target")?,
            grasp_site: id_of(model, MjtObjBase::mjOBJ_SITE, "S_grasp")?,
            obj_body: id_of(model, MjtObjBase::mjOBJ_BODY, "Object")?,
        })
    }

    /// Ball x ∈ [-0.15, 0.15], y ∈ [-0.15, 0.3] (z kept); target x, y ∈ [-0.2, 0.2],
    /// z ∈ [0.15, 0.35].
    fn sample_placement(&self, model: &MjModel, rng: &mut ChaCha8Rng) -> Vec<ModelEdit> {
        let mut obj = model.body_pos()[self.obj_body];
        obj[0] = uniform(rng, -0.15, 0.15);
        obj[1] = uniform(rng, -0.15, 0.3);
        let target = [
            uniform(rng, -0.2, 0.2),
            uniform(rng, -0.2, 0.2),
            uniform(rng, 0.15, 0.35),
        ];
        vec![
            ModelEdit::new(Field::BodyPos(self.obj_body), &obj),
            ModelEdit::new(Field::SitePos(self.target_site), &target),
        ]
    }

    /// As the source: `get_env_state` gives world positions (`xpos`, `site_xpos`) for
    /// `obj_pos`, `target_pos` and `palm_pos`, and `set_env_state` writes `obj_pos` and
    /// `target_pos` as the ball's `body_pos` and the target's `site_pos`.
    fn state_keys(&self) -> Vec<StateKey> {
        vec![
            StateKey::info("hand_qpos", Source::QposHead(30)),
            StateKey {
                name: "obj_pos",
                get: Source::BodyXpos(self.obj_body),
                set: Some(Field::BodyPos(self.obj_body)),
            },
            StateKey {
                name: "target_pos",
                get: Source::SiteXpos(self.target_site),
                set: Some(Field::SitePos(self.target_site)),
            },
            StateKey::info("palm_pos", Source::SiteXpos(self.grasp_site)),
        ]
    }

    /// qpos[:-6], palm − ball, palm − target, ball − target.
    fn obs(&self, data: &Data) -> Vec<f64> {
        let qpos = data.qpos();
        let obj = body_xpos(data, self.obj_body);
        let palm = site_xpos(data, self.grasp_site);
        let target = site_xpos(data, self.target_site);
        let mut obs = Vec::with_capacity(Self::OBS_DIM);
        obs.extend_from_slice(&qpos[..qpos.len() - 6]);
        obs.extend_from_slice(&sub(palm, obj));
        obs.extend_from_slice(&sub(palm, target));
        obs.extend_from_slice(&sub(obj, target));
        obs
    }

    fn reward(&self, data: &Data, reach: f64) -> Outcome {
        let obj = body_xpos(data, self.obj_body);
        let palm = site_xpos(data, self.grasp_site);
        let target = site_xpos(data, self.target_site);
        let goal_distance = norm(&sub(obj, target));
        let success = goal_distance < 0.1;
        let mut reward = reach * 0.1 * norm(&sub(palm, obj));
        if obj[2] > 0.04 {
            reward += 1.0;
            reward += -0.5 * norm(&sub(palm, target));
            reward += -0.5 * norm(&sub(obj, target));
        }
        if goal_distance < 0.1 {
            reward += 10.0;
        }
        if goal_distance < 0.05 {
            reward += 20.0;
        }
        Outcome { reward, success }
    }
}

/// adroit_hammer.py: hammer the nail into the board.
struct Hammer {
    target_site: usize,
    grasp_site: usize,
    obj_body: usize,
    tool_site: usize,
    goal_site: usize,
    board_body: usize,
    /// `sensor_name2id["S_nail"]`, used as a `sensordata` index as the source does.
    nail_sensor: usize,
}

impl Task for Hammer {
    const IDS: [&'static str; 2] = ["AdroitHandHammer-v1", "AdroitHandHammer-v2"];
    const XML: &'static str = "gymnasium_robotics/adroit_hand/adroit_hammer.xml";
    const NQ: usize = 33;
    const ACT_DIM: usize = 26;
    const OBS_DIM: usize = 46;
    const MAX_EPISODE_STEPS: usize = 200;

    fn new(model: &MjModel) -> Result<Self, EnvError> {
        let site = |name| id_of(model, MjtObjBase::mjOBJ_SITE, name);
        let nail_sensor = id_of(model, MjtObjBase::mjOBJ_SENSOR, "S_nail")?;
        if nail_sensor >= model.nsensordata() as usize {
            return Err(EnvError::Simulator(format!(
                "sensor id {nail_sensor} of `S_nail` is outside sensordata"
            )));
        }
        Ok(Self {
            target_site: site("S_target")?,
            grasp_site: site("S_grasp")?,
            obj_body: id_of(model, MjtObjBase::mjOBJ_BODY, "Object")?,
            tool_site: site("tool")?,
            goal_site: site("nail_goal")?,
            board_body: id_of(model, MjtObjBase::mjOBJ_BODY, "nail_board")?,
            nail_sensor,
        })
    }

    /// Board height uniform in [0.1, 0.25] (x, y kept).
    fn sample_placement(&self, model: &MjModel, rng: &mut ChaCha8Rng) -> Vec<ModelEdit> {
        let mut pos = model.body_pos()[self.board_body];
        pos[2] = uniform(rng, 0.1, 0.25);
        vec![ModelEdit::new(Field::BodyPos(self.board_body), &pos)]
    }

    fn state_keys(&self) -> Vec<StateKey> {
        vec![
            StateKey::field("board_pos", Field::BodyPos(self.board_body)),
            StateKey::info("target_pos", Source::SiteXpos(self.target_site)),
        ]
    }

    /// qpos[:-6], clip(qvel, ±1)[-6:], palm, hammer position, hammer Euler angles, nail
    /// position, clip(nail force sensor, ±1).
    fn obs(&self, data: &Data) -> Vec<f64> {
        let qpos = data.qpos();
        let qvel = data.qvel();
        let mut obs = Vec::with_capacity(Self::OBS_DIM);
        obs.extend_from_slice(&qpos[..qpos.len() - 6]);
        obs.extend(qvel[qvel.len() - 6..].iter().map(|v| v.clamp(-1.0, 1.0)));
        obs.extend_from_slice(&site_xpos(data, self.grasp_site));
        obs.extend_from_slice(&body_xpos(data, self.obj_body));
        obs.extend_from_slice(&quat2euler(data.xquat()[self.obj_body]));
        obs.extend_from_slice(&site_xpos(data, self.target_site));
        obs.push(data.sensordata()[self.nail_sensor].clamp(-1.0, 1.0));
        obs
    }

    fn reward(&self, data: &Data, reach: f64) -> Outcome {
        let hamm = body_xpos(data, self.obj_body);
        let palm = site_xpos(data, self.grasp_site);
        let head = site_xpos(data, self.tool_site);
        let nail = site_xpos(data, self.target_site);
        let goal = site_xpos(data, self.goal_site);
        let goal_distance = norm(&sub(nail, goal));
        let success = goal_distance < 0.01;
        let mut reward = reach * 0.1 * norm(&sub(palm, hamm));
        reward -= norm(&sub(head, nail));
        reward -= 10.0 * norm(&sub(nail, goal));
        reward -= 1e-2 * norm(data.qvel());
        if hamm[2] > 0.04 && head[2] > 0.04 {
            reward += 2.0;
        }
        if goal_distance < 0.020 {
            reward += 25.0;
        }
        if goal_distance < 0.010 {
            reward += 75.0;
        }
        Outcome { reward, success }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quat2euler_inverts_euler2quat() {
        for euler in [[0.3, -0.7, 0.0], [-1.0, 1.0, 0.5], [0.0, 0.0, 0.0]] {
            let back = quat2euler(euler2quat(euler));
            for k in 0..3 {
                assert!((back[k] - euler[k]).abs() < 1e-12, "{euler:?} -> {back:?}");
            }
        }
    }

    #[test]
    fn zero_quaternion_is_identity() {
        assert_eq!(quat2euler([0.0; 4]), [0.0, 0.0, 0.0]);
    }
}
