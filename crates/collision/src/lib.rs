//! Collision scene of the robot in the CT bore and the workspace analysis
