"""The simulated sensing world: the query lattice, cone incidence and the sensor (:mod:`.world`)."""
