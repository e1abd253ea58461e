//! The encoders against `golden/encoders.safetensors` (HF transformers + Pillow outputs).

use policy_service::verify::encoders as golden;
use std::path::PathBuf;

fn golden_path() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/golden/encoders.safetensors")
}

#[test]
fn encoders_match_golden() {
    let checks = golden::verify(&golden_path()).expect("golden file runs");
    for c in &checks {
        println!(
            "{:<48} max_abs {:.3e} mean_abs {:.3e} max_rel {:.3e} {}",
            c.name,
            c.max_abs,
            c.mean_abs,
            c.max_rel,
            if c.passed { "ok" } else { "FAIL" }
        );
    }
    assert!(
        checks.len() >= 9,
        "expected 6 preprocessing, 1 SigLIP and 2 T5 checks, got {}",
        checks.len()
    );
    assert!(
        checks.iter().all(|c| c.passed),
        "some encoder checks failed"
    );
}

#[test]
fn other_golden_kinds_and_non_safetensors_are_typed_errors() {
    use policy_service::encoders::EncoderError;
    let forward = golden_path().with_file_name("rdt_tiny_forward.safetensors");
    assert!(matches!(
        golden::verify(&forward),
        Err(EncoderError::Golden { .. })
    ));
    let readme = golden_path().with_file_name("README.md");
    assert!(matches!(
        golden::verify(&readme),
        Err(EncoderError::File { .. })
    ));
}
