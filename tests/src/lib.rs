//! Helpers shared by the integration tests in `tests/*.rs`.

/// Points `XDG_RUNTIME_DIR` at a private directory when it is unset (Mesa's lavapipe complains
/// otherwise). Call it before creating a renderer.
pub fn private_runtime_dir() {
    if std::env::var_os("XDG_RUNTIME_DIR").is_none() {
        let d = std::env::temp_dir().join(format!("ec-xdg-{}", std::process::id()));
        let _ = std::fs::create_dir_all(&d);
        // SAFETY: tests call this before starting the renderer's threads; concurrent test
        // threads only ever set the same value.
        unsafe { std::env::set_var("XDG_RUNTIME_DIR", d) };
    }
}
