"""ulel_pso package."""
