//! Recorded episodes on disk: what `tenma demos` writes and training reads back.

mod mcap;
mod ros2;

pub use self::mcap::{read_episode, write_episode};
