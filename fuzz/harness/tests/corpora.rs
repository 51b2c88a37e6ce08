//! Replays every committed fuzz input through the same entry functions the fuzz targets call:
//! each file of `fuzz/corpus/<target>/` and of `fuzz/artifacts/<target>/` (crash reproducers).
//! A missing or empty corpus directory fails the test, so the corpora cannot silently vanish.
//! Each hand-written seed must be in its corpus byte for byte as `seeds` builds it now, so the
//! committed seeds cannot go stale when a preset or a format changes.

use std::path::{Path, PathBuf};

use qbatch_fuzz_harness::{TARGETS, Verdict, entry, seeds};

fn fuzz_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The files of a directory, sorted; `None` if it does not exist.
fn files(dir: &Path) -> Option<Vec<PathBuf>> {
    let entries = std::fs::read_dir(dir).ok()?;
    let mut files: Vec<PathBuf> = entries
        .map(|e| e.expect("a readable directory entry").path())
        .filter(|p| p.is_file())
        .collect();
    files.sort();
    Some(files)
}

fn replay(target: &str, inputs: &[PathBuf]) {
    let run = entry(target).expect("a known target");
    for path in inputs {
        let data = std::fs::read(path).expect("a readable corpus file");
        let outcome = std::panic::catch_unwind(|| run(&data));
        assert!(
            outcome.is_ok(),
            "{target}: a property fails on {}",
            path.display()
        );
    }
}

#[test]
fn every_corpus_input_keeps_its_target_properties() {
    for target in TARGETS {
        let dir = fuzz_dir().join("corpus").join(target);
        let inputs = files(&dir).unwrap_or_else(|| panic!("{} is missing", dir.display()));
        assert!(!inputs.is_empty(), "{} is empty", dir.display());
        replay(target, &inputs);
    }
}

#[test]
fn every_crash_reproducer_now_passes() {
    for target in TARGETS {
        let dir = fuzz_dir().join("artifacts").join(target);
        if let Some(inputs) = files(&dir) {
            replay(target, &inputs);
        }
    }
}

#[test]
fn every_fuzz_target_has_its_entry_and_source() {
    for target in TARGETS {
        let source = fuzz_dir().join("fuzz_targets").join(format!("{target}.rs"));
        let text = std::fs::read_to_string(&source)
            .unwrap_or_else(|_| panic!("{} is missing", source.display()));
        assert!(
            text.contains(&format!("qbatch_fuzz_harness::{target}(")),
            "{} does not call its harness entry",
            source.display()
        );
    }
}

#[test]
fn every_seed_gets_its_verdict_and_is_in_the_corpus_as_built() {
    for seed in seeds::all() {
        let run = entry(seed.target).expect("a known target");
        assert_eq!(
            run(&seed.bytes),
            seed.expected,
            "{} seed {}",
            seed.target,
            seed.name
        );
        let file = fuzz_dir()
            .join("corpus")
            .join(seed.target)
            .join(format!("seed-{}", seed.name));
        let stored =
            std::fs::read(&file).unwrap_or_else(|_| panic!("{} is missing", file.display()));
        assert!(
            stored == seed.bytes,
            "{} is not the seed as built now: rerun `cargo run -p qbatch-fuzz-harness --example write_seeds`",
            file.display()
        );
    }
}

#[test]
fn a_valid_document_with_a_changed_number_is_refused_by_the_target() {
    let spec = qbatch_core::presets::rotate();
    let mut doc = seeds::policy_document(&spec, 1);
    let good = serde_json::to_vec(&doc).unwrap();
    assert_eq!(
        qbatch_fuzz_harness::policy_verifier(&good),
        Verdict::Accepted
    );
    doc.input_scaling.scale[0] *= 2.0;
    let changed = serde_json::to_vec(&doc).unwrap();
    assert_eq!(
        qbatch_fuzz_harness::policy_verifier(&changed),
        Verdict::Refused
    );
}
