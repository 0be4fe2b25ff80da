//! Helpers for the HIL tests in `tests/tests/`: spawning `xnavd` and `sim-harness`.
