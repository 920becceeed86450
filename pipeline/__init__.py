"""anatomap pipeline: LiTS/MSD NIfTI volumes and segmentations in, scenarios out.

Modules, one concept each:

- :mod:`.discovery` — find LiTS / MSD Task03 / explicit volume-segmentation pairs;
- :mod:`.validation` — check a pair before any heavy work, then load its labels;
- :mod:`.surface` — liver mask and its watertight, outward, smoothed mesh;
- :mod:`.workspace` — the anterior surface a probe reaches, as a grid graph;
- :mod:`.tumors` — tumor components, volumes and seeded interior points;
- :mod:`.anatomy` — world-aligned truth, evaluation points and the hinge box;
- :mod:`.provenance` — digests and content-derived scenario ids;
- :mod:`.ingest` — :func:`~.ingest.ingest_pair` (one case into a store);
- :mod:`.batch` — :func:`~.batch.ingest_many` over an executor;
- :mod:`.phantoms` — LiTS-format phantom pairs (:func:`~.phantoms.write_phantoms`).

All coordinates are world RAS+ millimetres (nibabel's convention).
"""
