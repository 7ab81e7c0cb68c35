"""Scene graphs: which ordered view pairs get a pairwise pointmap prediction.

Graph names (`parse_graph`):
- ``complete``: every unordered pair {i, j}, i < j  -> N(N-1)/2 pairs.
- ``swin-K`` / ``swin-K-noncyclic``: each view i with i+1 .. i+K (a sliding window over the
  given order; cyclic by default, i.e. offsets wrap around N). ``swin`` means ``swin-3``.
- ``logwin-K`` / ``logwin-K-noncyclic``: each view i with i + 2^0, ..., i + 2^(K-1).
- ``oneref-R``: reference view R with every other view (``oneref`` means R = 0).
- ``auto``: ``complete`` for N <= AUTO_COMPLETE_MAX_VIEWS (12: at most 132 ordered pairs),
  beyond that the union of ``swin-4`` (cyclic) and ``oneref-0``, which keeps the number of
  pairs linear in N and every view within two edges of view 0.

`make_pairs` returns each unordered pair once as (i, j) with i < j in a stable order (graph
order), and with ``symmetrize=True`` appends the reversed pairs (j, i) after the originals, as
DUSt3R does. Duplicates are removed; self-pairs never occur.
"""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

#: `auto` uses the complete graph up to this many views.
AUTO_COMPLETE_MAX_VIEWS = 12
#: Window size of the sliding window `auto` uses beyond AUTO_COMPLETE_MAX_VIEWS.
AUTO_WINDOW = 4

_GRAPH_HELP = "complete, swin[-K][-noncyclic], logwin[-K][-noncyclic], oneref[-R], auto"


@dataclass(frozen=True)
class GraphSpec:
    """A parsed scene-graph name. `k` is the window size (swin/logwin), `ref` the reference view."""

    kind: str  # "complete" | "swin" | "logwin" | "oneref" | "auto"
    k: int = 0
    cyclic: bool = True
    ref: int = 0

    @property
    def name(self) -> str:
        if self.kind in ("swin", "logwin"):
            return f"{self.kind}-{self.k}" + ("" if self.cyclic else "-noncyclic")
        if self.kind == "oneref":
            return f"oneref-{self.ref}"
        return self.kind

    def to_json(self) -> dict:
        return {**asdict(self), "name": self.name}


def parse_graph(name: str) -> GraphSpec:
    """Parse a scene-graph name (see the module docstring); ValueError for anything else."""
    if not isinstance(name, str):
        raise ValueError(f"scene graph must be a string ({_GRAPH_HELP}), got {name!r}")
    text = name.strip().lower()
    if text in ("complete", "auto"):
        return GraphSpec(text)
    m = re.fullmatch(r"(swin|logwin)(?:-(\d+))?(-noncyclic)?", text)
    if m:
        k = int(m.group(2)) if m.group(2) is not None else 3
        if k < 1:
            raise ValueError(f"scene graph {name!r}: window size must be >= 1")
        return GraphSpec(m.group(1), k=k, cyclic=m.group(3) is None)
    m = re.fullmatch(r"oneref(?:-(\d+))?", text)
    if m:
        return GraphSpec("oneref", ref=int(m.group(1)) if m.group(1) is not None else 0)
    raise ValueError(f"unknown scene graph {name!r}; expected one of {_GRAPH_HELP}")


def _window_offsets(spec: GraphSpec) -> list[int]:
    if spec.kind == "swin":
        return list(range(1, spec.k + 1))
    return [2**e for e in range(spec.k)]  # logwin


def _unordered_pairs(n_views: int, spec: GraphSpec) -> list[tuple[int, int]]:
    if spec.kind == "auto":
        if n_views <= AUTO_COMPLETE_MAX_VIEWS:
            return _unordered_pairs(n_views, GraphSpec("complete"))
        window = _unordered_pairs(n_views, GraphSpec("swin", k=AUTO_WINDOW, cyclic=True))
        return window + _unordered_pairs(n_views, GraphSpec("oneref", ref=0))
    if spec.kind == "complete":
        return [(i, j) for i in range(n_views) for j in range(i + 1, n_views)]
    if spec.kind == "oneref":
        if spec.ref >= n_views:
            raise ValueError(f"scene graph {spec.name}: reference view {spec.ref} >= number of views {n_views}")
        return [(min(spec.ref, j), max(spec.ref, j)) for j in range(n_views) if j != spec.ref]
    pairs = []
    for i in range(n_views):
        for off in _window_offsets(spec):
            j = i + off
            if spec.cyclic:
                j %= n_views
            elif j >= n_views:
                continue
            if j != i:
                pairs.append((min(i, j), max(i, j)))
    return pairs


def make_pairs(n_views: int, graph: str | GraphSpec = "auto", symmetrize: bool = True) -> list[tuple[int, int]]:
    """Ordered view-index pairs (i, j) of the scene graph `graph` over views 0..n_views-1.

    Each unordered pair appears once as (i, j), i < j; with `symmetrize` the reversed pairs
    follow in the same order. ValueError for n_views < 2 or an unknown graph name.
    """
    spec = graph if isinstance(graph, GraphSpec) else parse_graph(graph)
    if int(n_views) != n_views or n_views < 2:
        raise ValueError(f"a scene graph needs at least 2 views, got {n_views}")
    n_views = int(n_views)
    seen: set[tuple[int, int]] = set()
    pairs: list[tuple[int, int]] = []
    for p in _unordered_pairs(n_views, spec):
        if p not in seen:
            seen.add(p)
            pairs.append(p)
    if symmetrize:
        pairs = pairs + [(j, i) for i, j in pairs]
    return pairs
