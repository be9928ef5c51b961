//! Image and language encoders: the frozen pretrained ones whose outputs Tenma consumes as
//! precomputed tokens, and the trainable ResNet trunk, pooling and spatial softmax of the baselines.

pub mod dinov2;
pub mod efficientnet;
pub mod minilm;
pub mod patch_stem;
pub mod pool;
pub mod resnet;
pub mod spatial_softmax;
pub mod t5;
pub mod unigram;
pub mod wordpiece;
