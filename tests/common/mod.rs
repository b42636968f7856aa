//! Shared by the integration tests: the one GPU device, and the CI rule that a missing adapter fails.
#![allow(dead_code)]

use imitdiff::backend::gpu::AdapterChoice;
use imitdiff::Gpu;
use std::io::Write;
use std::sync::OnceLock;

/// The GPU every test shares, or None when there is no adapter (outside CI). Under CI=true a missing adapter
/// fails the test instead of skipping it. The adapter's name goes straight to stderr, past the test harness's
/// output capture, so the test log always says what the GPU tests ran on.
pub fn gpu() -> Option<&'static Gpu> {
    static GPU: OnceLock<Option<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| match Gpu::new(AdapterChoice::Auto) {
        Ok(gpu) => {
            let _ = writeln!(std::io::stderr(), "GPU tests run on adapter: {}", gpu.describe());
            Some(gpu)
        }
        Err(e) if std::env::var("CI").as_deref() == Ok("true") => {
            panic!("CI=true but no GPU adapter could be opened: {e}")
        }
        Err(e) => {
            let _ = writeln!(std::io::stderr(), "skipping GPU tests: {e}");
            None
        }
    })
    .as_ref()
}
