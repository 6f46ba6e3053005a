//! Joint training's pure parts (issue #5): the state that checkpoints hold, the step's rays
//! and the SaNeRF loss. The `TrainStep` stages in [`crate::stages`] are thin systems around
//! these; nothing here touches the ECS or IO.

pub mod eval;
pub mod loss;
pub mod polish;
pub mod rays;
pub mod refine;
pub mod register;
pub mod sfm_start;
pub mod state;
pub mod step;
