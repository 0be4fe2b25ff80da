//! The flight-log container: writer (off the loop thread), rotation, crash-tolerant reader.
//! To be built by the daemon work (issue 4); the harness and the tool use the same code.
