"""The paper's figures in one table: every number of Iversen, Haugaard and Buch (BMVC 2022) a lesson cites.

A lesson that quotes the paper prints the figure from here (``print(kipode.paper.cite("tless"))``), so
the number in its prose is one a cell printed, and a misquote shows as a difference from this file.
Each figure keeps the text the paper prints (``"12.0"``, not ``12``), its unit and where in the paper it
stands (Table 1 is YCB-V, Table 2 is T-LESS, Fig. 2 is the recursion study).

Example:
    >>> figure("tless_meanll_kipode")
    3.3
    >>> print(cite("upper_bounds"))
    Fig. 2 caption: theoretical upper bound on the log-likelihood at recursions 2-5: 6.1, 8.2, 10.3, 12.4 nats
    >>> YCBV_TABLE["bowl"]["Ki-Pode"], YCBV_TABLE["All"]["I"]
    (-1.5, 0.86)
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Figure", "FIGURES", "YCBV_METHODS", "YCBV_TABLE", "TLESS_TABLE", "figure", "cite", "ycbv_row"]


@dataclass(frozen=True)
class Figure:
    """One figure of the paper.

    Args:
        text: the value as the paper prints it (one number, or several joined by ", ").
        what: what it measures, in a few words.
        unit: its unit ("" for counts and scores without one).
        where: where the paper states it ("Table 2", "Sec. 4", "Fig. 2 caption").
    """

    text: str
    what: str
    unit: str
    where: str

    @property
    def values(self) -> tuple[float, ...]:
        """The numbers of ``text``, as floats."""
        return tuple(float(v) for v in self.text.split(", "))

    def __str__(self) -> str:
        unit = f" {self.unit}" if self.unit else ""
        return f"{self.where}: {self.what}: {self.text}{unit}"


# Table 1 (tab:result_table): meanLL on YCB-V, the four best methods of Okorn et al. (I: Conf w/DenseFusion,
# II: Reg ISO w/DenseFusion, III: Comp w/PoseCNN, IV: Dropout w/PoseCNN) and Ki-Pode, as printed.
YCBV_METHODS = ("I", "II", "III", "IV", "Ki-Pode")
_YCBV_ROWS = """\
master chef can   -0.78  -1.66   2.32   0.09  4.36
cracker box        4.03   3.75  -0.09   3.71  6.05
sugar box          3.77   5.94   2.62   4.20  6.47
tomato soup can    0.90   2.02   2.52   3.99  5.16
mustard bottle     3.85   4.61   3.02   4.81  5.45
tuna fish can     -3.12  -0.20   2.64   1.23  5.10
pudding box        2.18   2.64   3.13   4.54  4.91
gelatin box        4.65   6.25   3.53   5.73  6.35
potted meat can    1.18   3.28   1.60   3.06  3.11
banana             2.58   0.58   2.27   3.70  4.80
pitcher base       3.34   4.68   2.35   4.88  5.39
bleach cleanser    3.91   4.70   2.29   3.38  4.02
bowl               1.37  -2.77  -1.21  -9.62 -1.50
mug                3.73   2.50   2.75   4.72  4.62
power drill        4.31   5.92   2.43   4.17  6.14
wood block         2.64  -2.09  -0.51   4.49 -1.76
scissors           3.74   0.51   0.66   1.63  5.49
large marker      -7.59  -0.29   1.02  -8.13  3.94
large clamp       -5.64  -6.67  -1.63  -3.54  3.07
extra large clamp -5.20  -2.92   0.19  -5.03  2.25
foam brick        -0.26  -2.28   1.70 -12.0   2.44
All                0.86   1.71   1.74   1.43  4.09"""


def _parse_ycbv() -> dict[str, dict[str, float]]:
    table = {}
    for line in _YCBV_ROWS.splitlines():
        *name, a, b, c, d, e = line.split()
        table[" ".join(name)] = dict(zip(YCBV_METHODS, map(float, (a, b, c, d, e))))
    return table


#: Table 1: object name ("All" for the dataset) -> method -> meanLL.
YCBV_TABLE: dict[str, dict[str, float]] = _parse_ycbv()

#: Table 2 (tab:result_table_tless): meanLL over all T-LESS objects; all but Ki-Pode's from Murphy et al.
TLESS_TABLE: dict[str, float] = {"Deng": 5.3, "Gilitschenski": 6.9, "Prokudin": 8.8, "IPDF": 9.8,
                                 "Ki-Pode": 3.3}

FIGURES: dict[str, Figure] = {
    "ycbv_meanll_kipode": Figure("4.09", "Ki-Pode's meanLL on YCB-V, all objects", "", "Table 1"),
    "ycbv_meanll_prior": Figure("0.86, 1.71, 1.74, 1.43", "meanLL on YCB-V, all objects, of Okorn et al.'s "
                                "methods I-IV", "", "Table 1"),
    "ycbv_clamp_bowl": Figure("3.07, -1.50", "Ki-Pode's meanLL on YCB-V's large clamp and bowl", "",
                              "Table 1"),
    "tless_meanll_kipode": Figure("3.3", "Ki-Pode's meanLL on T-LESS", "", "Table 2"),
    "tless_meanll_ipdf": Figure("9.8", "IPDF's meanLL on T-LESS (from Murphy et al.)", "", "Table 2"),
    "tless": Figure("9.8, 3.3", "meanLL on T-LESS of IPDF and Ki-Pode", "", "Table 2"),
    "uniform": Figure("-2.29", "meanLL of the uniform distribution on SO(3), -log(pi^2)", "",
                      "Table 1 caption"),
    "upper_bounds": Figure("6.1, 8.2, 10.3, 12.4", "theoretical upper bound on the log-likelihood at "
                           "recursions 2-5", "nats", "Fig. 2 caption"),
    "n_keypoints": Figure("16", "keypoints per object (furthest point sampling)", "", "Sec. 4"),
    "sigma": Figure("1", "standard deviation of the target Gaussians", "px", "Sec. 4"),
    "epochs": Figure("10", "training epochs (GeForce GTX 1080 Ti)", "", "Sec. 4"),
    "max_occlusion": Figure("95", "training images: the object at most this much occluded", "%", "Sec. 4"),
    "grid_recursion": Figure("3", "HEALPix recursions of the rotation grid (36864 rotations)", "", "Sec. 4"),
    "translation_grid": Figure("11, 10", "translation grid points per image axis, and the side it covers "
                               "(mm)", "", "Sec. 4"),
    "samples": Figure("4.46", "poses of the normalisation grid (36864 x 121)", "million", "Sec. 4"),
    "time_r3": Figure("100", "time to score all 4.46 M poses on a GeForce GTX 1080 Ti", "ms", "Sec. 4"),
    "time_r4_r5": Figure("0.8, 6.4", "estimated time at recursions 4 and 5", "s", "Sec. 5"),
}


def figure(name: str) -> float:
    """The value of the paper's figure ``name`` (its first number where it holds several).

    Raises:
        KeyError: ``name`` is not in :data:`FIGURES`; the message lists the names that are.
    """
    return _lookup(name).values[0]


def cite(*names: str) -> str:
    """One line per figure: where the paper states it, what it is, and its value as printed."""
    return "\n".join(str(_lookup(n)) for n in names)


def ycbv_row(obj: str) -> str:
    """Table 1's row of ``obj`` (a YCB-V object's name, or "All"), as one line of ``method value`` pairs."""
    if obj not in YCBV_TABLE:
        raise KeyError(f"{obj!r} is not a row of Table 1; the rows: {', '.join(YCBV_TABLE)}")
    return f"Table 1, {obj}: " + ", ".join(f"{m} {v:.2f}" for m, v in YCBV_TABLE[obj].items())


def _lookup(name: str) -> Figure:
    try:
        return FIGURES[name]
    except KeyError:
        raise KeyError(f"no figure {name!r} in kipode.paper; the figures: {', '.join(FIGURES)}") from None
