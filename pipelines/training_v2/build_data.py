"""Build the extra training cache of training v2 (docs/model_card.md, "Training v2").

Training v2 adds the share-alike (``odm_copr``, CC BY-SA 4.0) and GPL (``bundler_et``,
``bundler_kermit``) photo sets to the shipped model's four permissive ones. Build the shipped
model's caches first, into the same folder, then this one:

    python pipelines/shipped_model/build_data.py outputs/training_v2/data
    python pipelines/training_v2/build_data.py outputs/training_v2/data

These three sets are validation scenes of the localization benchmark, so a model trained on
them is selected on the remaining one, british_museum (pipelines/training_v2/README.md).
"""
import sys
import time
from pathlib import Path

from dgcloc.training.cache import main

SHARED = Path(__file__).resolve().parents[3] / "shared"
T = SHARED / "data" / "train"
OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("outputs/training_v2/data")
EXTRA_SETS = ["odm_copr", "bundler_et", "bundler_kermit"]  # share-alike, GPL, GPL
t = time.time()
main("sfm", OUT / "train_sfm_extra.h5", seed=0, images=[T / s / "images" for s in EXTRA_SETS],
     db_per_query=5, min_partners=1, work_dir=OUT / "train_sfm_extra-sfm", progress=False)
print("train sfm extra", time.time() - t, flush=True)
