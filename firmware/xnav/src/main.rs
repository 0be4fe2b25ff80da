//! `xnav`: explain, bench, replay, report.
fn main() {
    eprintln!("xnav: not built yet");
    std::process::exit(2);
}
