//! `imitdiff run`: one observation from files in, the action chunk out as JSON on stdout.

use crate::cli::args::Args;
use crate::cli::demo::ms;
use crate::cli::observation;
use imitdiff::{BackendChoice, Policy, Result};
use serde_json::json;
use std::path::PathBuf;

pub fn run(mut args: Args) -> Result<()> {
    let dir = PathBuf::from(args.get_or("policy", "weights/demo")?);
    let backend: BackendChoice = args.get_or("backend", "auto")?.parse()?;
    let seed: u64 = args.parsed("seed", 0)?;
    let obs_file = args.get("obs")?;
    let (images, masks, mask_images) = (args.all("image"), args.all("mask"), args.all("mask-image"));
    let state = args.get("state")?;
    args.finish()?;

    let mut policy = Policy::load(&dir, backend)?;
    let loaded = match (obs_file, state) {
        (Some(f), None) if images.is_empty() => observation::read_json(&PathBuf::from(f), policy.config())?,
        (None, Some(state)) => observation::from_options(policy.config(), &images, &masks, &mask_images, &state)?,
        _ => {
            return Err(crate::cli::args::usage(
                "give either --obs FILE.json, or --image CAM=FILE for every camera (with --mask / --mask-image) and --state".into(),
            ))
        }
    };
    policy.set_seed(seed);
    let chunk = policy.act(&loaded.observation)?;
    let t = policy.timings();
    let out = json!({
        "backend": policy.backend_name(),
        "sampler": policy.sampler().name(),
        "seed": seed,
        "trained": policy.config().trained,
        "chunk_len": chunk.chunk_len,
        "action_dim": chunk.action_dim,
        "execute": [chunk.execute.start, chunk.execute.end],
        "actions": chunk.rows().collect::<Vec<_>>(),
        "timings_ms": {"preprocess": ms(t.preprocess), "perception": ms(t.perception), "action_head": ms(t.action_head)},
    });
    println!("{}", serde_json::to_string_pretty(&out).expect("a JSON value serialises"));
    Ok(())
}
