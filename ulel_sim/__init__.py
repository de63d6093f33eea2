"""ulel_sim package."""
