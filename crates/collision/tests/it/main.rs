//! Integration tests of the collision crate (one binary, one module per topic).

mod cli;
mod common;
mod mesh_loading;
mod phantom;
mod placement;
mod scene;
mod workspace;
