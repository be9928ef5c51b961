use thiserror::Error;

#[derive(Debug, Error)]
pub enum SimError {
    #[error("MuJoCo could not compile the scene: {0}")]
    Compile(String),
    #[error("the scene has no {kind} named '{name}'")]
    MissingElement { kind: &'static str, name: String },
    #[error(
        "offscreen rendering failed: {0} (software rendering needs Debian's libegl1, libegl-mesa0 and libgl1-mesa-dri: run `just setup`)"
    )]
    Renderer(String),
    #[error("action has {got} values, the {mode} action space has {expected}")]
    ActionSize { mode: &'static str, expected: usize, got: usize },
    #[error("action value {index} ('{name}') is not finite: {value}")]
    ActionNotFinite { index: usize, name: String, value: f32 },
    #[error("invalid environment config: {0}")]
    Config(String),
    #[error("step() called before reset() or after the episode ended; call reset() first")]
    NeedsReset,
}

pub type Result<T, E = SimError> = std::result::Result<T, E>;
