//! robot-agent: the robot side of qbatch.
