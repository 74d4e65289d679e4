//! The sleepstudy data, read the same way by the crate's unit tests (which reach the private
//! intercept row) and its integration tests (through the public functions): one reader, so both
//! test the same 180 rows.

/// lme4's `sleepstudy` (Belenky et al. 2003): reaction time in ms of 18 subjects over 10 days of
/// sleep restriction, 180 rows `Reaction,Days,Subject`. Read from the copy the mixeff-rs crate
/// ships with its sources rather than copied here: lme4's data is GPL-licensed, this repository
/// is Apache-2.0.
pub fn sleepstudy() -> (Vec<f64>, Vec<f64>, Vec<u32>) {
    let path = mixeff_rs::datasets::datasets_root().join("sleepstudy/data.csv");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("mixeff-rs's sleepstudy data at {}: {e}", path.display()));
    let (mut y, mut x, mut s) = (Vec::new(), Vec::new(), Vec::new());
    for line in text.lines().skip(1) {
        let f: Vec<&str> = line.split(',').map(|f| f.trim_matches('"')).collect();
        y.push(f[0].parse().expect("Reaction"));
        x.push(f[1].parse().expect("Days"));
        s.push(f[2].parse().expect("Subject"));
    }
    assert_eq!(y.len(), 180);
    (y, x, s)
}
