"""ulel_control package."""
