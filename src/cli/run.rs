//! `imitdiff run`: one observation from files in, the action chunk out as JSON on stdout.

use crate::cli::args::{policy_dir, RunArgs};
use crate::cli::demo::ms;
use crate::cli::observation;
use imitdiff::{Error, Policy, Result};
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
            &args.boxes,
            &args.points,
            state.as_deref().unwrap_or_default(),
        )?,
    };
    policy.set_seed(seed);
    let chunk = policy.act(&loaded.observation)?;
    let t = policy.timings();
    let cameras = &policy.config().cameras;
    let mut objects = serde_json::Map::new();
    for (cam, found) in cameras.iter().zip(&chunk.objects).filter(|(_, f)| !f.is_empty()) {
        let rows = found.iter().enumerate().map(|(k, o)| {
            let pixels = o.mask.pixels().filter(|p| p.0[0] != 0).count();
            json!({"status": o.status.name(), "missed": o.status.missed(), "iou": o.iou, "prompt": o.prompt.coords(),
                   "mask_pixels": pixels,
                   "mask": args.save_masks.as_ref().map(|d| d.join(format!("{cam}-{k}.png")))})
        });
        objects.insert(cam.clone(), rows.collect());
        if let Some(dir) = &args.save_masks {
            std::fs::create_dir_all(dir)
                .map_err(|e| Error::Input { name: dir.display().to_string(), msg: e.to_string() })?;
            for (k, o) in found.iter().enumerate() {
                let path = dir.join(format!("{cam}-{k}.png"));
                o.mask
                    .save(&path)
                    .map_err(|e| Error::Input { name: path.display().to_string(), msg: e.to_string() })?;
            }
        }
    }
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
        "objects": objects,
    });
    println!("{}", serde_json::to_string_pretty(&out).expect("a JSON value serialises"));
    Ok(())
}
