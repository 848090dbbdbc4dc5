//! Integration tests of the imaging crate on synthetic CTs of the MIRD phantom.

mod anatomy;
mod cli;
mod common;
mod import;
mod pipeline;
mod registration;
