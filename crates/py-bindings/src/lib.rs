//! Python module for analysis scripts
