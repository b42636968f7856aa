//! The `imitdiff` command line: `demo`, `run`, `bench`, `info`, `selftest`, `completions` (grammar in cli/args.rs).

mod cli;

use clap::{CommandFactory, Parser};
use cli::args::{Cli, Command};
use std::process::ExitCode;

fn main() -> ExitCode {
    log::set_logger(&LOGGER).map(|()| log::set_max_level(log::LevelFilter::Warn)).ok();
    quiet_vulkan_loader();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo(a) => cli::demo::run(a),
        Command::Run(a) => cli::run::run(a),
        Command::Bench(a) => cli::bench::run(a),
        Command::Info => cli::info::info(),
        Command::Selftest => cli::info::selftest(),
        Command::Completions { shell } => {
            clap_complete::generate(shell, &mut Cli::command(), "imitdiff", &mut std::io::stdout());
            Ok(())
        }
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// Mesa's Vulkan drivers print "XDG_RUNTIME_DIR is invalid or not set" on every start without one. A compute-only
/// program needs none of what lives there, so when it is missing the CLI points it at a private directory of its
/// own (created 0700, as the XDG spec asks) before any thread starts or any driver loads.
fn quiet_vulkan_loader() {
    #[cfg(unix)]
    {
        use std::os::unix::fs::{DirBuilderExt, MetadataExt, PermissionsExt};
        let valid = |p: &std::path::Path| std::fs::metadata(p).is_ok_and(|m| m.is_dir());
        if std::env::var_os("XDG_RUNTIME_DIR").is_some_and(|d| valid(d.as_ref())) {
            return;
        }
        let Ok(uid) = std::fs::metadata("/proc/self").map(|m| m.uid()) else { return };
        let dir = std::env::temp_dir().join(format!("imitdiff-runtime-{uid}"));
        let _ = std::fs::DirBuilder::new().mode(0o700).create(&dir);
        // Someone else's directory, or one others can write, is no place to point anything at.
        let ours =
            std::fs::metadata(&dir).is_ok_and(|m| m.is_dir() && m.uid() == uid && m.permissions().mode() & 0o077 == 0);
        if ours {
            // Single-threaded here: nothing else reads the environment yet.
            std::env::set_var("XDG_RUNTIME_DIR", &dir);
        }
    }
}

/// Warnings (such as the CPU fallback) to stderr.
struct StderrLogger;
static LOGGER: StderrLogger = StderrLogger;

impl log::Log for StderrLogger {
    fn enabled(&self, m: &log::Metadata) -> bool {
        m.level() <= log::Level::Warn
    }
    fn log(&self, r: &log::Record) {
        // wgpu logs its own warnings through the same facade; only the runtime's are for the user.
        if self.enabled(r.metadata()) && r.target().starts_with("imitdiff") {
            eprintln!("{}: {}", r.level().as_str().to_lowercase(), r.args());
        }
    }
    fn flush(&self) {}
}
