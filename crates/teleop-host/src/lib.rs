//! Teleoperation host: input devices, 400 Hz loop, controller link, simulation, recording
