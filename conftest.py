"""pytest's configuration shared by the unit tests and the notebooks (nbval).

The lesson on real data reads the LM-O slice in place (``kipode.data.bop.lmo_root``: ``$KIPODE_BOP_ROOT``
or ``../shared/bop/lmo``); where neither exists it is not collected, as the real-data unit tests skip.
"""

from kipode.data.bop import LMO_DOWNLOAD, lmo_root

collect_ignore = []
if lmo_root() is None:
    collect_ignore.append("notebooks/08_real_data.ipynb")
    print(f"kipode: notebooks/08_real_data.ipynb is skipped: no LM-O dataset here; download {LMO_DOWNLOAD}")
