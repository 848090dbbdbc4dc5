//! no_std wire protocol between the host and the board daemon
