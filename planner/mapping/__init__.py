"""The map: Bayesian Hilbert map (:mod:`.hilbert_map`), expected improvement and vertex
values (:mod:`.acquisition`), expected newly observed tumor volume (:mod:`.information`)."""
