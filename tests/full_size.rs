//! Opt-in: the full-size blocks of the paper's real-world preset against PyTorch — open_clip ViT-B/16 at 224 px
//! and timm convnext_base at 448 px, random-initialised. Needs Python with torch, open_clip and timm
//! (tools/requirements.txt), and writes a 0.7 GB fixture to a temporary directory, so it is ignored by default:
//!
//!     cargo test --release --test full_size -- --ignored
//!
//! Set IMITDIFF_PYTHON to choose the interpreter (default python3).

mod common;

use imitdiff::model::convnext::{ConvNext, ConvNextConfig};
use imitdiff::model::vit::{Vit, VitActivation, VitConfig};
use imitdiff::model::weights::WeightFile;
use imitdiff::{Graph, Tensor};

#[test]
#[ignore = "needs PyTorch, open_clip and timm; run with --ignored"]
fn full_size_vit_b16_and_convnext_base_match_pytorch() {
    let scratch = tempfile::Builder::new().prefix("imitdiff-full-size-").tempdir().unwrap();
    let dir = scratch.path();
    let python = std::env::var("IMITDIFF_PYTHON").unwrap_or_else(|_| "python3".into());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tools/fixtures/gen_full_size_fixture.py");
    let status = std::process::Command::new(&python).arg(script).arg(&dir).status().expect("run the fixture generator");
    assert!(status.success(), "{python} {script} failed");
    let path = dir.join("full_size.safetensors");
    let file = WeightFile::open(&path).unwrap();

    let cfg = VitConfig::vit_b16(224, VitActivation::QuickGelu);
    let mut g = Graph::new();
    let x = g.input("lr", [1, 3, 224, 224]).unwrap();
    let vit = file.read("perception.vit.", |r| Vit::declare(&mut g, &cfg, r)).unwrap();
    let t = vit.tokens(&mut g, x).unwrap();
    g.output(t);
    let lr = [file.get("data.lr").unwrap()];
    common::check_against_reference("ViT-B/16 224", g, &lr, &[&file.get("data.tokens").unwrap()], 1e-4, 1e-3);

    let mut g = Graph::new();
    let x = g.input("hr", [1, 3, 448, 448]).unwrap();
    let net = file.read("perception.convnext.", |r| ConvNext::declare(&mut g, &ConvNextConfig::base(), r)).unwrap();
    for m in net.features(&mut g, x).unwrap() {
        g.output(m);
    }
    let want: Vec<Tensor> = (0..4).map(|i| file.get(&format!("data.stage{i}")).unwrap()).collect();
    let want: Vec<&Tensor> = want.iter().collect();
    common::check_against_reference("ConvNeXt-Base 448", g, &[file.get("data.hr").unwrap()], &want, 1e-4, 1e-3);
}
