//! Diagnostic: falls per mode and subject of the demonstrator over a short recording.
use osl_ml::dataset::{GenConfig, record_subject};
fn main() {
    let cfg = osl_ml::shipped_config();
    let strides: u32 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(150);
    let g = GenConfig {
        seed: 1,
        subjects: 18,
        strides_per_subject: strides,
        rt: cfg.clone(),
        subject_tables: Default::default(),
    };
    for id in 1..=18 {
        let r = record_subject(&g, id, |_| {}).expect("records");
        println!(
            "subject {id:2} mass {:5.1} h {:.2} load {:.2} strides {:?} falls {} per mode {:?}",
            r.info.mass_kg,
            r.info.height_m,
            r.info.loading_scale,
            r.info.strides,
            r.info.falls,
            r.info.falls_per_mode
        );
    }
}
