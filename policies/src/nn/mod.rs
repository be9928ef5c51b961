//! Shared building blocks. Every policy in the crate uses these, so each concept has exactly one
//! implementation. All of them have a backward pass: candle 0.11's fused CPU kernels
//! (`candle_nn::ops::rms_norm`, `softmax_last_dim`, `layer_norm`) silently drop gradients, so the
//! norms, softmax and GELU here are our own fused kernels with hand-written backward passes.

pub mod adaln;
pub mod attention;
pub mod embedding;
pub mod fastmath;
pub mod init;
pub mod interpolate;
pub mod linear;
pub mod matmul;
pub mod mlp;
pub mod norm;
pub mod ops;

pub use adaln::{AdaLnZero, modulate};
pub use attention::{Attention, AttentionConfig, KeyValue, additive_mask};
pub use embedding::{TimestepEmbedder, sinusoidal, sinusoidal_grid, sinusoidal_range};
pub use init::seeded_var_builder;
pub use linear::{Linear, linear};
pub use matmul::matmul;
pub use mlp::{Mlp, Tokenizer};
pub use norm::{LayerNorm, RmsNorm, layer_norm, rms_norm};
pub use ops::{bias_add, gelu_erf, gelu_tanh, scaled_masked_softmax, silu, softmax_last_dim};
