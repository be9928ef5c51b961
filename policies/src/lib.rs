//! Candle models for Tenma-sim: shared blocks, diffusion, the cross-embodiment standardizer, the
//! `Policy` trait and the Tenma model.

pub mod diffusion;
pub mod encoders;
pub mod error;
pub mod nn;
pub mod policy;
pub mod rng;
pub mod standardizer;
pub mod tenma;
pub mod train;

pub use error::{Error, Result};
