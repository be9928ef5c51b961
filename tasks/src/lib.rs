//! MuJoCo simulation layer of Tenma-sim: the bimanual kitchen-table scene, the 6-DOF arms with
//! parallel-jaw grippers, four observation cameras, damped least-squares IK and a dm_env-style
//! environment; `embodiment` composes the other robots of cross-embodiment pretraining.
//!
//! Layering: `scene` writes MJCF, `sim` owns the compiled model and names, `ik` and `camera`
//! work on a `Sim`, and `env` puts them together behind `reset` / `step`.

pub mod arm;
pub mod camera;
pub mod embodiment;
pub mod env;
pub mod error;
pub mod ik;
pub mod image;
pub mod layout;
pub mod pretraining;
pub mod record;
pub mod rotation;
pub mod scene;
pub mod sim;
pub mod task;

pub use env::{ArmCommand, Env, EnvConfig, Observation, StepInfo, StepType, TimeStep};
pub use error::SimError;
pub use image::Image;
pub use layout::ActionMode;
pub use record::{EpisodeMeta, EpisodeRecord, Frame};
pub use scene::{CAMERAS, SceneParams, SceneXml};
pub use sim::{Pose, Sim};
