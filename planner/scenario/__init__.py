"""The scenario model (what one sensing episode needs), its store and synthetic scenarios.

- :mod:`.model` — workspace, tumors, truth, anatomy and the :class:`Scenario` itself;
- :mod:`.store` — the on-disk form, one directory per scenario, written atomically;
- :mod:`.synthetic` — the paper's synthetic benchmark (curved surface, random tumors).
"""

from anatomap.planner.scenario.model import (
    FORMAT_VERSION,
    LABEL_BACKGROUND,
    LABEL_ORGAN,
    LABEL_TUMOR,
    Anatomy,
    LabelVolume,
    Scenario,
    SurfaceMesh,
    Tumor,
    Workspace,
    grid_edges,
    grid_faces,
    validate_scenario_id,
)
from anatomap.planner.scenario.store import (
    content_hash,
    list_scenarios,
    load_scenario,
    read_manifest,
    save_scenario,
    scenario_dir,
)

__all__ = [
    "FORMAT_VERSION",
    "LABEL_BACKGROUND",
    "LABEL_ORGAN",
    "LABEL_TUMOR",
    "Anatomy",
    "LabelVolume",
    "Scenario",
    "SurfaceMesh",
    "Tumor",
    "Workspace",
    "content_hash",
    "grid_edges",
    "grid_faces",
    "list_scenarios",
    "load_scenario",
    "read_manifest",
    "save_scenario",
    "scenario_dir",
    "validate_scenario_id",
]
