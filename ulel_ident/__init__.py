"""ulel_ident package: identification of the arm model (pure numpy cores, no ROS)."""
