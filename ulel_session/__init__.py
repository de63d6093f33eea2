"""ulel_session package."""
