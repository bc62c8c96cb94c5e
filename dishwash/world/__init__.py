"""The simulated world: the FR3 station, kitchens, dishes, water and task checks."""
