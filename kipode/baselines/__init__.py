"""Other methods on kipode's data, grid and metric: :mod:`kipode.baselines.ipdf` (IPDF)."""

__all__ = ["ipdf"]
