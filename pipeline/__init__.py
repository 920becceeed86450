"""anatomap pipeline: LiTS/MSD NIfTI volumes and segmentations in, scenarios out.

Modules, one concept each:

- :mod:`pipeline.discovery` — find LiTS / MSD Task03 / explicit volume-segmentation pairs;
- :mod:`pipeline.validation` — check a pair before any heavy work, then load its labels;
- :mod:`pipeline.surface` — liver mask and its watertight, outward, smoothed mesh;
- :mod:`pipeline.workspace` — the anterior surface a probe reaches, as a grid graph;
- :mod:`pipeline.tumors` — tumor components, volumes and seeded interior points;
- :mod:`pipeline.anatomy` — world-aligned truth, evaluation points and the hinge box;
- :mod:`pipeline.provenance` — digests and content-derived scenario ids;
- :mod:`pipeline.ingest` — :func:`~pipeline.ingest.ingest_pair` (one case into a store);
- :mod:`pipeline.batch` — :func:`~pipeline.batch.ingest_many` over an executor;
- :mod:`pipeline.phantoms` — LiTS-format phantom pairs (:func:`~pipeline.phantoms.write_phantoms`).

All coordinates are world RAS+ millimetres (nibabel's convention).
"""
