//! The `imitdiff` command line's subcommands (the binary's own modules; the library knows nothing of them).

pub mod args;
pub mod bench;
pub mod demo;
pub mod info;
pub mod observation;
pub mod picture;
pub mod profile;
pub mod run;
