//! Board daemon: 1 kHz synchronised PID over the FPGA registers, safety supervision, network server
