"""Pure geometry: the sensor cone and lattice look-ups (:mod:`.cone`), point sets
(:mod:`.points`)."""
