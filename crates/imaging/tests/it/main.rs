//! Integration tests of the imaging crate on synthetic CTs of the MIRD phantom.

mod common;
mod import;
mod pipeline;
