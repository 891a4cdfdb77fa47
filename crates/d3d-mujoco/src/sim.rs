//! The MuJoCo core shared by every task: Gymnasium's `MujocoEnv` (gymnasium/envs/mujoco/
//! mujoco_env.py, gymnasium 1.4.0): load the model XML, keep `init_qpos`/`init_qvel`,
//! `set_state` (copy qpos/qvel, then `mj_forward`), `do_simulation` (set ctrl, `mj_step` ×
//! frame_skip, then `mj_rnePostConstraint` so `cfrc_ext` is filled), `dt = timestep · frame_skip`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Once, RwLock};

use d3d_core::EnvError;
use mujoco_rs::prelude::*;

/// Where the model XMLs are: `$D3D_ASSETS`, else the `.deps/assets` folder the build saw
/// (scripts/deps.sh fills it from the gymnasium and gymnasium-robotics wheels), else
/// `.deps/assets` next to the executable's `target/` folder.
pub fn assets_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("D3D_ASSETS") {
        return PathBuf::from(dir);
    }
    let built = PathBuf::from(env!("D3D_ASSETS_DEFAULT"));
    if built.is_dir() {
        return built;
    }
    if let Ok(exe) = std::env::current_exe() {
        for up in exe.ancestors().skip(1).take(4) {
            let cand = up.join(".deps/assets");
            if cand.is_dir() {
                return cand;
            }
        }
    }
    built
}

/// Model folders set by the embedding program, keyed by the first component of a model's
/// path (`gymnasium`, `gymnasium_robotics`).
static ROOTS: RwLock<BTreeMap<String, PathBuf>> = RwLock::new(BTreeMap::new());

/// Takes the models under `prefix` (the first component of their paths, e.g. `gymnasium`)
/// from `dir` instead of [`assets_dir`]: the Python package points them at the installed
/// gymnasium's own files. `$D3D_ASSETS`, when set, still wins.
pub fn set_asset_root(prefix: &str, dir: PathBuf) {
    ROOTS
        .write()
        .unwrap_or_else(|e| e.into_inner())
        .insert(prefix.to_string(), dir);
}

/// Full path of a model file, e.g. `gymnasium/hopper.xml`: under `$D3D_ASSETS` when set, else
/// under the folder [`set_asset_root`] gave its first component, else under [`assets_dir`].
pub fn asset_path(rel: &str) -> PathBuf {
    if std::env::var_os("D3D_ASSETS").is_none() {
        if let Some((prefix, rest)) = rel.split_once('/') {
            let roots = ROOTS.read().unwrap_or_else(|e| e.into_inner());
            if let Some(dir) = roots.get(prefix) {
                return dir.join(rest);
            }
        }
    }
    assets_dir().join(rel)
}

static HOOK: Once = Once::new();

/// Routes MuJoCo's warnings to the `log` facade instead of MUJOCO_LOG.TXT in the working
/// directory. Called once before the first model loads.
fn install_hooks() {
    HOOK.call_once(|| {
        // SAFETY: runs once, before any other MuJoCo call of this process (guarded by Once).
        unsafe { mujoco_rs::logging::install_logging_hook() };
    });
}

/// Loads a model XML (path under the assets folder or absolute) with a clear error.
pub fn load_model(path: &Path) -> Result<MjModel, EnvError> {
    install_hooks();
    if !path.is_file() {
        return Err(EnvError::Asset {
            path: path.display().to_string(),
            message: "not found (run `make deps`, or set D3D_ASSETS to the model folder)".into(),
        });
    }
    MjModel::from_xml(path).map_err(|e| EnvError::Asset {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

/// One simulation: a shared model and this env's data.
pub struct Sim {
    model: Arc<MjModel>,
    data: MjData<Arc<MjModel>>,
    frame_skip: usize,
    init_qpos: Vec<f64>,
    init_qvel: Vec<f64>,
}

impl Sim {
    /// Loads `rel` (under the assets folder) with Gymnasium's frame skip.
    pub fn load(rel: &str, frame_skip: usize) -> Result<Self, EnvError> {
        let model = load_model(&asset_path(rel))?;
        Ok(Self::from_model(Arc::new(model), frame_skip))
    }

    /// From an already loaded (and possibly edited) model; several envs may share one model.
    pub fn from_model(model: Arc<MjModel>, frame_skip: usize) -> Self {
        let data = MjData::new(model.clone());
        let init_qpos = data.qpos().to_vec();
        let init_qvel = data.qvel().to_vec();
        Self {
            model,
            data,
            frame_skip,
            init_qpos,
            init_qvel,
        }
    }

    pub fn model(&self) -> &Arc<MjModel> {
        &self.model
    }
    pub fn data(&self) -> &MjData<Arc<MjModel>> {
        &self.data
    }
    pub fn data_mut(&mut self) -> &mut MjData<Arc<MjModel>> {
        &mut self.data
    }
    pub fn nq(&self) -> usize {
        self.init_qpos.len()
    }
    pub fn nv(&self) -> usize {
        self.init_qvel.len()
    }
    pub fn nu(&self) -> usize {
        self.data.ctrl().len()
    }
    pub fn frame_skip(&self) -> usize {
        self.frame_skip
    }
    /// Gymnasium's `dt = model.opt.timestep * frame_skip`.
    pub fn dt(&self) -> f64 {
        self.model.opt().timestep * self.frame_skip as f64
    }
    pub fn init_qpos(&self) -> &[f64] {
        &self.init_qpos
    }
    pub fn init_qvel(&self) -> &[f64] {
        &self.init_qvel
    }
    pub fn qpos(&self) -> &[f64] {
        self.data.qpos()
    }
    pub fn qvel(&self) -> &[f64] {
        self.data.qvel()
    }

    /// `mj_resetData` (Gymnasium's `reset` does this before `reset_model`).
    pub fn reset_data(&mut self) {
        self.data.reset();
    }

    /// Gymnasium's `set_state`: copy qpos and qvel, then `mj_forward`.
    pub fn set_state(&mut self, qpos: &[f64], qvel: &[f64]) -> Result<(), EnvError> {
        EnvError::check_vector("qpos", qpos, self.nq())?;
        EnvError::check_vector("qvel", qvel, self.nv())?;
        self.data.qpos_mut().copy_from_slice(qpos);
        self.data.qvel_mut().copy_from_slice(qvel);
        self.data.forward();
        Ok(())
    }

    /// Gymnasium's `do_simulation`: ctrl, `mj_step` × frame_skip, `mj_rnePostConstraint`.
    pub fn do_simulation(&mut self, ctrl: &[f64]) -> Result<(), EnvError> {
        EnvError::check_vector("action", ctrl, self.nu())?;
        self.data.ctrl_mut().copy_from_slice(ctrl);
        for _ in 0..self.frame_skip {
            self.data.step();
        }
        self.data.rne_post_constraint();
        Ok(())
    }

    /// The model's actuator control range as (low, high), f32 as Gymnasium's action space.
    pub fn ctrl_range(&self) -> (Vec<f32>, Vec<f32>) {
        let range = self.model.actuator_ctrlrange();
        let low = range.iter().map(|r| r[0] as f32).collect();
        let high = range.iter().map(|r| r[1] as f32).collect();
        (low, high)
    }
}
