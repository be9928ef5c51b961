//! Frozen pretrained encoders whose outputs Tenma consumes as precomputed tokens.

pub mod dinov2;
pub mod minilm;
pub mod wordpiece;
