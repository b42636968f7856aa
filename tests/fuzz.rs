//! Property-based fuzzing (proptest, a fixed seed so CI is repeatable) of the three readers of user data: the
//! safetensors reader, the config parser with its checks and the policy builders behind them, and mask and
//! frame decoding. The property is the same for all: a typed result, never a panic, abort or hang.

use imitdiff::model::weights::WeightFile;
use imitdiff::policy::preprocess::object_mask;
use imitdiff::{BackendChoice, Policy, PolicyConfig};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed};
use serde_json::{json, Value};
use std::path::Path;

const TINY: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/tiny_policy");

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(20261217), failure_persistence: None, ..Config::default() }
}

fn tiny_weights() -> Vec<u8> {
    std::fs::read(Path::new(TINY).join("model.safetensors")).unwrap()
}

proptest! {
    #![proptest_config(config(256))]

    /// Flipped, overwritten and truncated bytes, most of them in the header (where the parser works).
    #[test]
    fn safetensors_reader_never_panics(
        edits in prop::collection::vec((0usize..20_000, any::<u8>()), 1..8),
        cut in prop::option::of(0usize..600_000),
    ) {
        let mut bytes = tiny_weights();
        for (at, v) in edits {
            let at = at % bytes.len();
            bytes[at] = v;
        }
        if let Some(c) = cut {
            bytes.truncate(c.min(bytes.len()));
        }
        if let Ok(file) = WeightFile::from_bytes(&bytes, "fuzz.safetensors") {
            let keys: Vec<String> = file.keys().map(str::to_string).collect();
            for k in keys.iter().take(16) {
                let _ = file.get(k);
            }
        }
    }
}

/// Values a careless or hostile config might hold.
fn odd_number() -> impl Strategy<Value = Value> {
    prop_oneof![
        Just(json!(0)),
        Just(json!(1)),
        Just(json!(-1)),
        Just(json!(3)),
        Just(json!(1u64 << 31)),
        Just(json!(1u64 << 62)),
        Just(json!(u64::MAX)),
        Just(json!(1e300)),
        Just(json!(-1e300)),
        Just(json!(0.5)),
        Just(json!("text")),
        Just(json!(null)),
        Just(json!([])),
    ]
}

/// Every path to a number in `v`.
fn number_paths(v: &Value, at: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        Value::Number(_) => out.push(at.clone()),
        Value::Object(m) => {
            for (k, x) in m {
                at.push(k.clone());
                number_paths(x, at, out);
                at.pop();
            }
        }
        Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                at.push(i.to_string());
                number_paths(x, at, out);
                at.pop();
            }
        }
        _ => {}
    }
}

fn at_path<'a>(v: &'a mut Value, path: &[String]) -> &'a mut Value {
    path.iter().fold(v, |v, k| match v {
        Value::Array(a) => &mut a[k.parse::<usize>().unwrap()],
        other => &mut other[k.as_str()],
    })
}

proptest! {
    #![proptest_config(config(192))]

    /// One to three numbers of the tiny policy's config replaced by odd values: parsed, checked and, when the
    /// checks pass, loaded on the CPU backend.
    #[test]
    fn config_parser_checks_and_builders_never_panic(
        picks in prop::collection::vec((any::<prop::sample::Index>(), odd_number()), 1..4),
    ) {
        let text = std::fs::read_to_string(Path::new(TINY).join("config.json")).unwrap();
        let mut cfg: Value = serde_json::from_str(&text).unwrap();
        let mut paths = Vec::new();
        number_paths(&cfg, &mut Vec::new(), &mut paths);
        for (index, value) in picks {
            let path: &Vec<String> = index.get(&paths);
            *at_path(&mut cfg, path) = value;
        }
        let text = serde_json::to_string(&cfg).unwrap();
        if let Ok(parsed) = PolicyConfig::from_json(&text) {
            let budget = imitdiff::Budget::default();
            if parsed.budget_problems(&budget).is_empty() && parsed.problems().is_empty() {
                let dir = tempfile::Builder::new().prefix("imitdiff-fuzz-").tempdir().unwrap();
                std::fs::write(dir.path().join("config.json"), &text).unwrap();
                std::fs::copy(Path::new(TINY).join("model.safetensors"), dir.path().join("model.safetensors")).unwrap();
                let _ = Policy::load(&dir, BackendChoice::Cpu);
            }
        }
    }

    /// Mutated PNG masks and random bytes through the decoder and the mask rule.
    #[test]
    fn mask_and_frame_decoding_never_panics(
        which in 0usize..6,
        edits in prop::collection::vec((0usize..1000, any::<u8>()), 0..6),
    ) {
        let files = ["gray8.png", "label16.png", "rgb_blue3.png", "alpha_only.png", "rgba_opaque.png", "palette.png"];
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/masks");
        let mut bytes = std::fs::read(dir.join(files[which])).unwrap();
        for (at, v) in edits {
            let at = at % bytes.len();
            bytes[at] = v;
        }
        let mut reader = imitdiff::image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().unwrap();
        let mut limits = imitdiff::image::Limits::default();
        limits.max_alloc = Some(64 << 20);
        reader.limits(limits);
        if let Ok(img) = reader.decode() {
            let mask = object_mask(&img);
            prop_assert_eq!(mask.dimensions(), (img.width(), img.height()));
        }
    }
}
