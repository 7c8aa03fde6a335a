"""The simulated world: scenes (map cloud), the actor, its observations, and the zenoh publisher."""
