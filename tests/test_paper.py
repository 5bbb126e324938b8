"""The paper's figures (kipode.paper) against the paper's own text."""

from pathlib import Path

import pytest

from kipode import paper

TEX = Path(__file__).resolve().parents[2] / "shared" / "paper" / "ki-pode-bmvc2022.tex"


def test_tables():
    assert len(paper.YCBV_TABLE) == 22 and paper.YCBV_TABLE["All"]["Ki-Pode"] == 4.09
    assert paper.YCBV_TABLE["foam brick"]["IV"] == -12.0
    assert paper.TLESS_TABLE["IPDF"] == 9.8 and paper.TLESS_TABLE["Ki-Pode"] == 3.3
    assert paper.figure("upper_bounds") == 6.1 and paper.FIGURES["upper_bounds"].values[-1] == 12.4
    assert paper.figure("tless") == paper.TLESS_TABLE["IPDF"]
    prior = tuple(paper.YCBV_TABLE["All"][m] for m in paper.YCBV_METHODS[:4])
    assert paper.FIGURES["ycbv_meanll_prior"].values == prior
    assert "Table 1, bowl: I 1.37" in paper.ycbv_row("bowl")


def test_unknown_names():
    with pytest.raises(KeyError, match="the figures: ycbv_meanll_kipode"):
        paper.figure("ycb")
    with pytest.raises(KeyError, match="the rows: master chef can"):
        paper.ycbv_row("drill")


@pytest.mark.skipif(not TEX.exists(), reason="the paper's text is not beside the repository")
def test_every_figure_is_in_the_paper():
    tex = TEX.read_text()
    for name, fig in paper.FIGURES.items():
        for v in fig.text.split(", "):
            assert v in tex, (name, v)
    for obj in paper.YCBV_TABLE:
        assert obj in tex
