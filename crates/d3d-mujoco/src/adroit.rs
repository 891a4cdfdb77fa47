//! placeholder, filled in by the adroit work
use crate::{EnvOptions, MujocoTask};
use d3d_core::EnvError;

pub fn make(_id: &str, _opts: &EnvOptions) -> Result<Option<Box<dyn MujocoTask>>, EnvError> {
    Ok(None)
}
