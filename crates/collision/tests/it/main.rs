//! Integration tests of the collision crate (one binary, one module per topic).

mod agreement;
mod cli;
mod common;
mod gate_query;
mod mesh_loading;
mod phantom;
mod placement;
mod scene;
mod workspace;
