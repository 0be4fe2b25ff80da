//! The loop's schedulers ([`xnav_logic::ticker`]): absolute deadlines, or a tick per new
//! frame with a deadline fallback.

pub use xnav_logic::ticker::*;
