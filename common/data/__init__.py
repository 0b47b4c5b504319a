"""Trajectory data: the 8 + 12 step windows, the ETH/UCY, SDD and nuScenes loaders, the synthetic
crowd generator, and the dataset providers a vehicle trains on."""
