//! `sim-harness`: eval, fly, bench.
fn main() {
    eprintln!("sim-harness: not built yet");
    std::process::exit(2);
}
