//! Compositing of layers (placeholder, being written).
