//! Frozen pretrained encoders whose outputs Tenma consumes as precomputed tokens.

pub mod dinov2;
