"""Build the caches of training v3 (pipelines/training_v3/README.md): the shipped model's data
plus skull01, the permissive set the shipped run did not have.

Usage: python pipelines/training_v3/build_data.py [OUT_DIR]   (default outputs/training_v3/data)
"""
import sys
import time
from pathlib import Path

from dgcloc.layout import shared_folder
from dgcloc.training.cache import main

T = shared_folder() / "data" / "train"
OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("outputs/training_v3/data")
# Permissive licences only (docs/model_card.md lists each). sfm_viking (Apache-2.0) is also
# permissive, but it is a validation scene of the localization benchmark, so it is not trained on.
TRAIN_SETS = ["odm_caliterra", "alicevision_buddha", "odm_boruszyn", "dim_cyprus", "skull01"]
VAL_SET = "vggsfm_british_museum"  # held out: never trained on
t = time.time()
main("sfm", OUT / "val_sfm.h5", seed=0, images=[T / VAL_SET / "images"], db_per_query=1,
     min_partners=1, work_dir=OUT / "val_sfm-sfm", progress=False)
print("val sfm", round(time.time() - t), "s", flush=True)
main("sfm", OUT / "train_sfm.h5", seed=0, images=[T / s / "images" for s in TRAIN_SETS],
     db_per_query=5, min_partners=1, work_dir=OUT / "train_sfm-sfm", progress=False)
print("train sfm", round(time.time() - t), "s", flush=True)
for k in range(2):  # textures: the photos of the training sets
    main("synthetic", OUT / f"train_syn{k}.h5", n=200, seed=k,
         textures=[T / s / "images" for s in TRAIN_SETS], progress=False)
    print("train syn", k, round(time.time() - t), "s", flush=True)
