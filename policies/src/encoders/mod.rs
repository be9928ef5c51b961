//! Frozen pretrained encoders whose outputs Tenma consumes as precomputed tokens.

pub mod dinov2;
pub mod minilm;
pub mod t5;
pub mod unigram;
pub mod wordpiece;
