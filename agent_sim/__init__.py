"""Built-in MAVLink SITL: a team of PX4-like quadcopters with zoom cameras in one process."""
