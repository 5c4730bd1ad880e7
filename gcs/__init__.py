"""Ground control station: live path tracking and the offline tools (`rover-gcs`)."""
