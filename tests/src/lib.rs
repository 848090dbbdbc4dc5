//! System tests across the crates, and the harness they share: the real
//! `hps-controller` binary on loopback ([`daemon`]).

pub mod daemon;
