//! Empty on purpose: `[build-dependencies]` only take part in feature resolution when the
//! crate has a build script (see the feature pins in Cargo.toml).
fn main() {}
