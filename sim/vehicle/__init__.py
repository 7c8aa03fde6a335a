"""PX4-compatible simulated quadrotor: dynamics, commander, MAVLink server, faults."""
