//! `imitdiff run`: one observation from files in, the action chunk out as JSON on stdout.

use crate::cli::args::{policy_dir, RunArgs};
use crate::cli::demo::ms;
use crate::cli::observation;
use imitdiff::{Policy, Result};
use serde_json::json;

pub fn run(args: RunArgs) -> Result<()> {
    let dir = policy_dir(args.policy.policy.as_deref())?;
    let seed = args.policy.seed;
    let mut policy = Policy::load(&dir, args.policy.backend)?;
    // clap has checked that exactly one of the two ways was taken.
    let loaded = match (&args.obs, &args.state) {
        (Some(f), _) => observation::read_json(f, policy.config())?,
        (None, state) => observation::from_options(
            policy.config(),
            &args.image,
            &args.mask,
            &args.mask_image,
            state.as_deref().unwrap_or_default(),
        )?,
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
