"""Datasets in the BOP format: kipode's synthetic writer, a reader of any BOP dataset, and the
paper's crop protocol with training targets and augmentations.

Submodules: :mod:`kipode.data.synthetic` (``write_dataset``), :mod:`kipode.data.bop`
(``BopDataset``, ``BopRecord``), :mod:`kipode.data.crops` (``CropDataset``, ``crop_record``, targets),
:mod:`kipode.data.augment` (photometric and geometric augmentations), :mod:`kipode.data.bop_io`
(BOP file reading and writing with checks). Nothing here imports ``kipode.model`` or above.
"""

from kipode.data.bop import BopDataset, BopRecord
from kipode.data.crops import CropDataset, crop_record, gaussian_heatmaps, one_hot_heatmaps, target_entropy
from kipode.data.synthetic import YCBV_K, write_dataset

__all__ = ["BopDataset", "BopRecord", "CropDataset", "crop_record", "gaussian_heatmaps", "one_hot_heatmaps",
           "target_entropy", "write_dataset", "YCBV_K"]
