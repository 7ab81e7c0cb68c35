"""Scene graphs of recon.pairs: exact pair sets, ordering, symmetrisation, errors."""

from __future__ import annotations

import pytest

from recon.pairs import AUTO_COMPLETE_MAX_VIEWS, GraphSpec, make_pairs, parse_graph


def unordered(pairs):
    return {(min(i, j), max(i, j)) for i, j in pairs}


def test_complete_is_every_pair_then_reversed():
    pairs = make_pairs(4, "complete")
    assert pairs[:6] == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert pairs[6:] == [(j, i) for i, j in pairs[:6]]
    assert make_pairs(4, "complete", symmetrize=False) == pairs[:6]
    assert len(make_pairs(7, "complete")) == 7 * 6


def test_swin_cyclic_and_noncyclic():
    cyc = make_pairs(8, "swin-2", symmetrize=False)
    assert len(cyc) == 16
    assert (0, 7) in cyc and (0, 6) in cyc and (1, 7) in cyc  # wrap-around offsets 1 and 2
    non = make_pairs(8, "swin-2-noncyclic", symmetrize=False)
    assert len(non) == 7 + 6
    assert (0, 7) not in non and all(j - i in (1, 2) for i, j in non)
    assert len(make_pairs(5, "swin-3-noncyclic", symmetrize=False)) == 4 + 3 + 2
    # default window is 3; a window covering everything degenerates to the complete graph
    assert unordered(make_pairs(6, "swin")) == unordered(make_pairs(6, "complete"))
    assert len(make_pairs(6, "swin")) == 30


def test_oneref_and_logwin():
    pairs = make_pairs(5, "oneref-2", symmetrize=False)
    assert pairs == [(0, 2), (1, 2), (2, 3), (2, 4)]
    assert make_pairs(3, "oneref", symmetrize=False) == [(0, 1), (0, 2)]
    lw = make_pairs(10, "logwin-3-noncyclic", symmetrize=False)
    assert all(j - i in (1, 2, 4) for i, j in lw) and len(lw) == 9 + 8 + 6


def test_auto_switches_to_sparse_graph():
    small = make_pairs(AUTO_COMPLETE_MAX_VIEWS, "auto")
    assert len(small) == AUTO_COMPLETE_MAX_VIEWS * (AUTO_COMPLETE_MAX_VIEWS - 1)
    big = make_pairs(20, "auto", symmetrize=False)
    # swin-4 cyclic (80) + oneref-0 (19) - 8 pairs of view 0 already in the window
    assert len(big) == 91
    assert all((0, j) in big for j in range(1, 20))


def test_symmetric_no_duplicates_no_self_pairs():
    for graph in ("complete", "swin-3", "swin-2-noncyclic", "oneref-1", "auto", "logwin-2"):
        pairs = make_pairs(6, graph)
        assert len(pairs) == len(set(pairs))
        assert all(i != j for i, j in pairs)
        assert set(pairs) == {(j, i) for i, j in pairs}


def test_parse_graph_and_errors():
    assert parse_graph("swin-5-noncyclic") == GraphSpec("swin", k=5, cyclic=False)
    assert parse_graph(" Complete ").name == "complete"
    assert parse_graph("oneref-3").to_json()["name"] == "oneref-3"
    for bad in ("foo", "swin-0", "swin-x", "", "oneref-", "complete-2"):
        with pytest.raises(ValueError, match="scene graph"):
            parse_graph(bad)
    with pytest.raises(ValueError, match="at least 2 views"):
        make_pairs(1, "complete")
    with pytest.raises(ValueError, match="reference view"):
        make_pairs(3, "oneref-5")
