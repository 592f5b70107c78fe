"""Toy datasets for tbd-vla. `reach2d` is a 2D reaching world with no physics engine."""
