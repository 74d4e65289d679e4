//! Properties of the label mapping and the sample decoder over arbitrary library answers: never a
//! panic, a missing label always named, every field read from its own label's position.

use osl_actpack::labels::{Fields, REQUIRED};
use proptest::prelude::*;

proptest! {
    #[test]
    fn any_order_maps_each_field_to_its_label(seed in any::<u64>(), extra in 0usize..8) {
        let mut labels: Vec<String> = REQUIRED.iter().map(|s| s.to_string()).collect();
        for i in 0..extra {
            labels.push(format!("genvar_{i}"));
        }
        // A deterministic shuffle from the seed.
        let mut s = seed;
        for i in (1..labels.len()).rev() {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            labels.swap(i, (s >> 33) as usize % (i + 1));
        }
        let f = Fields::map(&labels).expect("all present");
        // Each position holds its own index: a field must read its label's position.
        let raw: Vec<i32> = (0..labels.len() as i32).collect();
        let d = f.decode(&raw).expect("long enough");
        let at = |n: &str| labels.iter().position(|l| l == n).expect("listed") as i32;
        prop_assert_eq!(d.mot_ang, at("mot_ang"));
        prop_assert_eq!(d.mot_cur, at("mot_cur"));
        prop_assert_eq!(d.status_ex, at("status_ex"));
        prop_assert_eq!(d.gyro, [at("gyrox"), at("gyroy"), at("gyroz")]);
    }

    #[test]
    fn a_missing_label_is_named(drop in 0usize..REQUIRED.len()) {
        let labels: Vec<&str> = REQUIRED.iter().enumerate().filter(|(i, _)| *i != drop).map(|(_, l)| *l).collect();
        prop_assert_eq!(Fields::map(&labels), Err(REQUIRED[drop]));
    }

    #[test]
    fn any_read_decodes_or_is_too_short(raw in proptest::collection::vec(any::<i32>(), 0..40)) {
        let labels: Vec<&str> = REQUIRED.to_vec();
        let f = Fields::map(&labels).expect("all present");
        prop_assert_eq!(f.decode(&raw).is_some(), raw.len() >= REQUIRED.len());
    }
}
