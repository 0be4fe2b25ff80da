//! `xnavd`: the onboard navigation daemon.
fn main() {
    eprintln!("xnavd: not built yet");
    std::process::exit(2);
}
