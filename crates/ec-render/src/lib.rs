//! Headless multi-view renderer (skeleton).
//!
//! Planned (issue "ec-render"): a physics-independent scene description (boxes, T-blocks as
//! compound boxes, the Panda's links and closed gripper), the two cameras of the original
//! (front and side, vertical FOV 35°, up = +z), four directional lights plus ambient, 2×
//! supersampling, batched rendering of many environments × views with one readback, RGB u8
//! output in view order (front, side), on wgpu 30 (llvmpipe / lavapipe on CPU machines).
//! Nothing is implemented yet: `cargo xtask collect --images` refuses to run until it is.
