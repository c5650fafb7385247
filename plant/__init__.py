"""The plant: the robot's true state, its kinematics and integrators, and the plant process."""
