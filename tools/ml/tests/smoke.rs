//! End-to-end training smoke test on tiny data: dataset → Parquet → train both roles a few
//! steps → loss decreased → ONNX + card load in the runtime → tract streaming equals burn.

use osl_ml::dataset::{self, GenConfig};
use osl_ml::export::{onnx_and_card, parity};
use osl_ml::train::{Init, RoleSpec, TrainConfig, train, train_from};
use osl_model::{Provenance, Role};

#[test]
fn tiny_training_reduces_loss_and_exports_a_model_tract_streams_identically() {
    let cfg = osl_ml::shipped_config();
    let gen_cfg = GenConfig {
        seed: 11,
        subjects: 3,
        strides_per_subject: 14,
        rt: cfg.clone(),
        subject_tables: Default::default(),
    };
    let recs: Vec<_> = (1..=3)
        .map(|id| dataset::record_subject(&gen_cfg, id, |_| {}).expect("records"))
        .collect();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("demos.parquet");
    dataset::write_parquet(&path, &recs).expect("write");
    let recs = dataset::read_parquet(&path).expect("read back");

    let mut tc = TrainConfig::shipped(3);
    tc.batch = 4;
    tc.loss_steps = 100;
    tc.steps_per_epoch = 8;
    tc.max_epochs = 2;
    tc.val_sequences = 8;
    tc.dropout = 0.0;
    for role in [Role::Stance, Role::Swing] {
        let spec = RoleSpec { role };
        let tr = [&recs[0], &recs[1]];
        let val = [&recs[2]];
        let t = train(spec, &tr, &val, &tc, false).expect("train");
        let best = t.epochs[t.best_epoch - 1].val_loss;
        assert!(
            best < t.initial_val_loss,
            "{role:?}: validation loss {best} not below the initial {}",
            t.initial_val_loss
        );
        // Fine-tuning starts from exactly the kept network (its unscaled head and statistics):
        // on the same validation data its initial loss is the first run's best.
        let ft = train_from(spec, &tr, &val, &tc, false, Init::From(&t)).expect("fine-tune");
        assert!(
            (ft.initial_val_loss - best).abs() <= 1e-5 * best.max(1e-6),
            "{role:?}: fine-tuning starts at {} instead of {best}",
            ft.initial_val_loss
        );
        assert_eq!(
            ft.norm, t.norm,
            "{role:?}: fine-tuning refitted the input statistics"
        );
        let (bytes, card) =
            onnx_and_card(&t.model, &t.norm, role, Provenance::default()).expect("export loads");
        // Held-out subject, 600 samples: 414 compared steps after the warm-up.
        let p = parity(&t.model, &bytes, &card, spec, &recs[2], 600).expect("parity");
        assert_eq!(p.steps, 600 - 186);
        assert!(p.max_abs_diff <= 1e-4, "{role:?}: {p:?}");
    }
}
