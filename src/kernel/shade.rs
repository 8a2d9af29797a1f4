//! Hillshade kernels (placeholder, being written).
