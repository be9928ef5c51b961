//! A recorded episode as plain data: what `tenma demos` writes to MCAP and training reads back.

use serde::{Deserialize, Serialize};

use crate::image::Image;

/// Everything that identifies an episode and how to interpret its arrays.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    pub task: String,
    pub variant: String,
    pub seed: u64,
    /// Embodiment id, the key of the standardizer's statistics (e.g. "bimanual_fr5").
    pub embodiment: String,
    /// The language instruction the episode was recorded under.
    pub prompt: String,
    pub control_hz: f64,
    /// `layout::ActionMode::name()` of the actions.
    pub action_mode: String,
    pub cameras: Vec<String>,
    pub proprio_names: Vec<String>,
    pub action_names: Vec<String>,
    pub success: bool,
}

/// One control step: the observation the action was chosen from, and the action.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Simulation time of the observation, in seconds.
    pub time: f64,
    /// One image per camera, in `EpisodeMeta::cameras` order.
    pub images: Vec<Image>,
    pub proprio: Vec<f32>,
    pub action: Vec<f32>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRecord {
    pub meta: EpisodeMeta,
    pub frames: Vec<Frame>,
}
