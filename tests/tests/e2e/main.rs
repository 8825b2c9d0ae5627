//! End-to-end tests: the real binaries, real pseudo-terminals, real Zenoh sessions on loopback.
//! One test binary, a module per area.

mod bridge;
