"""On-vehicle perception (detection, tracking, trajectory building)."""
