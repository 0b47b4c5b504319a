"""The vehicle agent: pulls tasks, trains locally, uploads model updates."""
