//! Weight files: f16 and bf16 checkpoints load upcast, and every problem of a file that does not fit the model
//! (missing, mis-shaped, wrong dtype, unexpected, corrupt) is reported in one error naming the file and tensors.

use imitdiff::model::weights::WeightFile;
use imitdiff::Error;
use safetensors::tensor::TensorView;
use safetensors::Dtype;

fn file(tensors: &[(&str, Dtype, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, d, s, b)| (n.to_string(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    safetensors::serialize(views, None).unwrap()
}

fn problems(r: imitdiff::Result<()>) -> Vec<String> {
    match r {
        Err(Error::Weights { file, problems }) => {
            assert_eq!(file, "test.safetensors");
            problems
        }
        other => panic!("expected a weights error, got {other:?}"),
    }
}

#[test]
fn half_precision_checkpoints_are_upcast() {
    let vals = [1.5f32, -2.25, 0.0, 65504.0];
    let f16: Vec<u8> = vals.iter().flat_map(|v| half::f16::from_f32(*v).to_le_bytes()).collect();
    let bf16: Vec<u8> = vals.iter().flat_map(|v| half::bf16::from_f32(*v).to_le_bytes()).collect();
    let f32b: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
    let bytes = file(&[
        ("a.f16", Dtype::F16, vec![2, 2], f16),
        ("a.bf16", Dtype::BF16, vec![4], bf16),
        ("a.f32", Dtype::F32, vec![4], f32b),
    ]);
    let wf = WeightFile::from_bytes(&bytes, "test.safetensors").unwrap();
    wf.read("a.", |r| {
        assert_eq!(r.take("f16", &[2, 2])?.data, vals);
        assert_eq!(r.take("bf16", &[4])?.data, [1.5, -2.25, 0.0, 65536.0]); // bf16 rounds 65504 up
        assert_eq!(r.take("f32", &[4])?.data, vals);
        Ok(())
    })
    .unwrap();
}

#[test]
fn every_problem_is_listed_at_once() {
    let bytes = file(&[
        ("m.good", Dtype::F32, vec![2], vec![0; 8]),
        ("m.wrong_shape", Dtype::F32, vec![3], vec![0; 12]),
        ("m.ints", Dtype::I32, vec![2], vec![0; 8]),
        ("m.extra", Dtype::F32, vec![1], vec![0; 4]),
        ("other.ignored", Dtype::F32, vec![1], vec![0; 4]),
    ]);
    let wf = WeightFile::from_bytes(&bytes, "test.safetensors").unwrap();
    let p = problems(wf.read("m.", |r| {
        r.take("good", &[2])?;
        r.take("wrong_shape", &[2, 2])?;
        r.take("ints", &[2])?;
        r.take("missing", &[5])?;
        Ok(())
    }));
    let all = p.join("\n");
    assert_eq!(p.len(), 4, "{all}");
    assert!(all.contains("`m.wrong_shape` has shape [3], expected [2, 2]"), "{all}");
    assert!(all.contains("`m.ints` has dtype I32"), "{all}");
    assert!(all.contains("missing `m.missing` (expected shape [5])"), "{all}");
    assert!(all.contains("unexpected `m.extra`"), "{all}");
    assert!(!all.contains("other.ignored"), "keys outside the prefix are not this model's: {all}");
}

#[test]
fn a_corrupt_file_is_an_error_not_a_panic() {
    let mut bytes = file(&[("x", Dtype::F32, vec![4], vec![0; 16])]);
    bytes.truncate(bytes.len() - 5);
    assert!(matches!(WeightFile::from_bytes(&bytes, "test.safetensors"), Err(Error::Weights { .. })));
    assert!(matches!(
        WeightFile::from_bytes(b"not a safetensors file", "test.safetensors"),
        Err(Error::Weights { .. })
    ));
    match WeightFile::open("/nonexistent/model.safetensors") {
        Err(Error::Weights { file, problems }) => {
            assert!(file.contains("model.safetensors") && problems[0].contains("cannot read"))
        }
        other => panic!("{:?}", other.map(|_| ())),
    }
}
