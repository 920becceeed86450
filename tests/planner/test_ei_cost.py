"""The EI term of the edge cost: the paper's form scales with the graph's resolution,
the ``length`` form does not."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from anatomap.planner.config import EpisodeConfig
from anatomap.planner.planning.base import _ei_cost


def _ctx(lengths: list[float], g: list[float], form: str, lam: float) -> SimpleNamespace:
    n = len(g)
    edges = np.array([[k, k + 1] for k in range(n - 1)])
    geo = SimpleNamespace(edges=edges, edge_lengths_mm=np.asarray(lengths, dtype=float))
    cfg = EpisodeConfig().replace(planner={"ei_cost": form, "lam": lam})
    return SimpleNamespace(geometry=geo, g=np.asarray(g, dtype=float), config=cfg)


@pytest.mark.parametrize("k", [2, 4, 8])
def test_length_form_is_additive_under_subdivision(k: int) -> None:
    whole = _ei_cost(_ctx([6.0], [0.02, 0.02], "length", 3.0))  # type: ignore[arg-type]
    split = _ei_cost(_ctx([6.0 / k] * k, [0.02] * (k + 1), "length", 3.0))  # type: ignore[arg-type]
    assert split.sum() == pytest.approx(whole.sum())
    paper_whole = _ei_cost(_ctx([6.0], [0.02, 0.02], "integral", 7000.0))  # type: ignore[arg-type]
    paper_split = _ei_cost(_ctx([6.0 / k] * k, [0.02] * (k + 1), "integral", 7000.0))  # type: ignore[arg-type]
    assert paper_split.sum() == pytest.approx(
        k * k * paper_whole.sum()
    )  # the k² the issue measured
