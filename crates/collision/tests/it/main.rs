//! Integration tests of the collision crate (one binary, one module per topic).

mod common;
mod mesh_loading;
mod phantom;
mod scene;
mod workspace;
