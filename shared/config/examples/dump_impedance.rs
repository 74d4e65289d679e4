//! Prints the tuned impedance parameters as the `[impedance]` TOML table of an rt-config.
fn main() {
    #[derive(serde::Serialize)]
    struct Wrap {
        impedance: osl_config::ImpedanceParams,
    }
    let text = toml::to_string(&Wrap {
        impedance: osl_config::ImpedanceParams::default(),
    })
    .expect("serializable");
    print!("{text}");
}
