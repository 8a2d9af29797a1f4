//! The streaming engine: a render's stages and what they share.

pub mod resume;
