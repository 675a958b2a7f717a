//! Helpers shared by the integration tests in `tests/*.rs`.

pub use ec_render::private_runtime_dir;
