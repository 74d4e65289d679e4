//! `osl-model check` and `osl-model card` as a user runs them: the shipped pair is accepted with
//! its per-tick cost; every lie of a card is refused with exit 1 and the field named; a card
//! written from a training set is the one training would write, and check accepts it.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use osl_ml::dataset::{self, GenConfig};
use osl_ml::train::{Norm, RoleSpec};
use osl_model::{
    ModelCard, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS, Prediction, Provenance, Role, TcnWeights,
    tcn_onnx_bytes,
};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn osl_model(args: &[&Path]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_osl-model"))
        .args(args)
        .output()
        .expect("osl-model runs")
}

fn text(o: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// `osl-model card ONNX --role swing --stats-from PARQUET`, the card written beside the model.
fn card_swing(onnx: &Path, parquet: &Path) -> Output {
    osl_model(&[
        Path::new("card"),
        onnx,
        Path::new("--role"),
        Path::new("swing"),
        Path::new("--stats-from"),
        parquet,
    ])
}

fn check(onnx: &Path, card: &Path) -> Output {
    let config = repo().join("rt-config/sim.toml");
    osl_model(&[
        Path::new("check"),
        onnx,
        card,
        Path::new("--ticks"),
        Path::new("300"),
        Path::new("--config"),
        &config,
    ])
}

#[test]
fn the_shipped_models_are_accepted_with_their_cost_and_pool_use() {
    for role in ["stance", "swing"] {
        let dir = repo().join("models");
        let o = check(
            &dir.join(format!("{role}.onnx")),
            &dir.join(format!("{role}.card.toml")),
        );
        let t = text(&o);
        assert!(o.status.success(), "{role}: {t}");
        for line in [
            "ACCEPTED",
            "the outputs depend on the last 187 samples, as the card says",
            "streaming tick p50",
            "0 reached the system allocator",
        ] {
            assert!(t.contains(line), "{role}: no {line:?} in\n{t}");
        }
    }
}

#[test]
fn each_lie_of_a_card_is_refused_naming_the_field() {
    let dir = tempfile::tempdir().expect("temp dir");
    let onnx = dir.path().join("stance.onnx");
    std::fs::copy(repo().join("models/stance.onnx"), &onnx).expect("copy model");
    let good = std::fs::read_to_string(repo().join("models/stance.card.toml")).expect("card");
    let line = |key: &str| {
        good.lines()
            .find(|l| l.starts_with(&format!("{key} = ")))
            .unwrap_or_else(|| panic!("no {key} in the card"))
            .to_string()
    };
    let zero_std = {
        let l = line("norm_std");
        let (open, comma) = (l.find('[').expect("[") + 1, l.find(',').expect(","));
        format!("{}0.0{}", &l[..open], &l[comma..])
    };
    let swapped = line("inputs").replacen(
        "\"knee_pos\", \"knee_vel\"",
        "\"knee_vel\", \"knee_pos\"",
        1,
    );
    let cases = [
        (
            line("onnx_sha256"),
            format!("onnx_sha256 = \"{}\"", "0".repeat(64)),
            "onnx_sha256",
        ),
        (
            line("receptive_field"),
            "receptive_field = 186".into(),
            "receptive_field",
        ),
        (line("norm_std"), zero_std, "norm_std"),
        (line("inputs"), swapped, "inputs"),
        (
            line("sample_period_s"),
            "sample_period_s = 0.005".into(),
            "sample_period_s",
        ),
        (line("lead_ms"), "horizon_steps = 30".into(), "lead_ms"),
    ];
    for (from, to, field) in cases {
        let card = dir.path().join("lie.card.toml");
        std::fs::write(&card, good.replacen(&from, &to, 1)).expect("write card");
        let o = check(&onnx, &card);
        let t = text(&o);
        assert_eq!(o.status.code(), Some(1), "{field}: {t}");
        assert!(t.contains("REFUSED") && t.contains(field), "{field}: {t}");
    }
}

#[test]
fn a_card_claiming_more_history_than_the_graph_uses_is_refused() {
    // Four levels: the outputs depend on 1 + 2·3·15 = 91 samples; the card says the runtime's
    // 187, which the card-against-caller check alone cannot see.
    let w = TcnWeights::random(3, 28, 2, PAPER_FILTERS, PAPER_KERNEL, PAPER_LEVELS - 1);
    let bytes = tcn_onnx_bytes(&w).expect("valid weights");
    let card = ModelCard::for_role(
        Role::Stance,
        &bytes,
        187,
        vec![0.0; 28],
        vec![1.0; 28],
        Prediction::Lead { lead_s: 0.0 },
        Provenance::default(),
    );
    let dir = tempfile::tempdir().expect("temp dir");
    let (onnx, card_path) = (dir.path().join("m.onnx"), dir.path().join("m.card.toml"));
    std::fs::write(&onnx, &bytes).expect("write model");
    card.write(&card_path).expect("write card");
    let o = check(&onnx, &card_path);
    let t = text(&o);
    assert_eq!(o.status.code(), Some(1), "{t}");
    assert!(
        t.contains(
            "receptive_field: the card says 187, the graph's outputs depend on the last 91 samples"
        ),
        "{t}"
    );
}

#[test]
fn card_from_a_training_set_is_what_training_writes_and_check_accepts_it() {
    let gen_cfg = GenConfig {
        seed: 5,
        subjects: 1,
        strides_per_subject: 6,
        rt: osl_ml::shipped_config(),
        subject_tables: Default::default(),
    };
    let recs = vec![dataset::record_subject(&gen_cfg, 1, |_| {}).expect("records")];
    let dir = tempfile::tempdir().expect("temp dir");
    let parquet = dir.path().join("demos.parquet");
    dataset::write_parquet(&parquet, &recs).expect("write");
    let onnx = dir.path().join("swing.onnx");
    std::fs::copy(repo().join("models/swing.onnx"), &onnx).expect("copy model");
    let card = dir.path().join("swing.card.toml");
    let o = card_swing(&onnx, &parquet);
    assert!(o.status.success(), "{}", text(&o));
    assert!(text(&o).contains("receptive field 187"), "{}", text(&o));

    let written = ModelCard::read(&card).expect("the default path is MODEL.card.toml");
    let recs = dataset::read_parquet(&parquet).expect("read back");
    let norm = Norm::fit(&[&recs[0]], &RoleSpec { role: Role::Swing }.inputs());
    assert_eq!(written.input.mean, norm.mean);
    assert_eq!(written.input.std, norm.std);
    assert_eq!(written.role, Role::Swing);
    assert_eq!(written.receptive_field, 187);
    let o = check(&onnx, &card);
    assert!(
        o.status.success() && text(&o).contains("ACCEPTED"),
        "{}",
        text(&o)
    );

    // An existing card is not overwritten without --force.
    let o = card_swing(&onnx, &parquet);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(text(&o).contains("--force"), "{}", text(&o));
}

#[test]
fn osl_ml_train_on_dataset_files_writes_a_pair_that_check_accepts() {
    let gen_cfg = GenConfig {
        seed: 9,
        subjects: 3,
        strides_per_subject: 5,
        rt: osl_ml::shipped_config(),
        subject_tables: Default::default(),
    };
    let mut recs: Vec<_> = (1..=3)
        .map(|id| dataset::record_subject(&gen_cfg, id, |_| {}).expect("records"))
        .collect();
    // Subject 1 walked twice in the first session: a second trial of the same subject, cut
    // after 60 samples (shorter than a training sequence: left out, not refused).
    let mut again = recs[0].clone();
    again.info.trial = 1;
    let keep = 60;
    for v in [
        &mut again.mode,
        &mut again.stance,
        &mut again.phase,
        &mut again.near_fall,
    ] {
        v.truncate(keep);
    }
    for c in &mut again.cols {
        c.truncate(keep);
    }
    recs.insert(1, again);
    let dir = tempfile::tempdir().expect("temp dir");
    // Two files, as two sessions of a lab would be: subjects 1 (two trials) and 2, and subject 3.
    let (a, b) = (dir.path().join("a.parquet"), dir.path().join("b.parquet"));
    dataset::write_parquet(&a, &recs[..3]).expect("write a");
    dataset::write_parquet(&b, &recs[3..]).expect("write b");
    assert_eq!(dataset::read_parquet(&a).expect("read a").len(), 3);
    let out = dir.path().join("trained");
    let train = |files: &[&Path]| {
        let mut args: Vec<&Path> = vec![Path::new("train"), Path::new("--data")];
        args.extend_from_slice(files);
        for a in ["--val-subjects", "3"]
            .iter()
            .chain(&common::SHORT_TRAINING)
            .chain(&["--out"])
        {
            args.push(Path::new(a));
        }
        args.push(&out);
        Command::new(env!("CARGO_BIN_EXE_osl-ml"))
            .args(&args)
            .output()
            .expect("osl-ml runs")
    };
    let o = train(&[&a, &b]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(
        text(&o).contains("left out 1 trial(s) shorter than a training sequence"),
        "{}",
        text(&o)
    );
    for role in ["stance", "swing"] {
        let o = check(
            &out.join(format!("{role}.onnx")),
            &out.join(format!("{role}.card.toml")),
        );
        assert!(
            o.status.success() && text(&o).contains("ACCEPTED"),
            "{role}: {}",
            text(&o)
        );
    }
    let card = ModelCard::read(&out.join("stance.card.toml")).expect("card");
    assert!(
        card.provenance
            .description
            .contains("early stopping on [3]"),
        "{}",
        card.provenance.description
    );
    assert!(
        card.provenance
            .description
            .contains("trained on subjects [1, 1, 2]"),
        "{}",
        card.provenance.description
    );
    // A subject in two files is refused, naming both; so is one file named twice.
    let c = dir.path().join("c.parquet");
    dataset::write_parquet(&c, &recs[3..]).expect("write c");
    for files in [[b.as_path(), c.as_path()], [a.as_path(), a.as_path()]] {
        let o = train(&files);
        assert!(!o.status.success());
        assert!(text(&o).contains(" is in "), "{}", text(&o));
    }
}
