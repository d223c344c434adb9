"""Build the XFeat training and validation caches of DGC-GNN on learned keypoints (issue 17).

The shipped model's SfM pairs, with XFeat keypoints on both sides: each reconstruction of
pipelines/shipped_model/build_data.py is re-triangulated on XFeat keypoints (its poses kept)
and sampled as before. Build the shipped model's caches into the same folder first (their
reconstructions are reused), then this:

    python pipelines/shipped_model/build_data.py outputs/xfeat_model/data
    python pipelines/xfeat_model/build_data.py outputs/xfeat_model/data
"""
import sys
import time
from pathlib import Path

from dgcloc.training.cache import main

SHARED = Path(__file__).resolve().parents[3] / "shared"
T = SHARED / "data" / "train"
OUT = Path(sys.argv[1]) if len(sys.argv) > 1 else Path("outputs/xfeat_model/data")
TRAIN_SETS = ["odm_caliterra", "alicevision_buddha", "odm_boruszyn", "dim_cyprus"]  # permissive
VAL_SET = "vggsfm_british_museum"  # held out: never trained on, evaluation only
t = time.time()
main("sfm", OUT / "val_sfm_xfeat.h5", seed=0, images=[T / VAL_SET / "images"], db_per_query=1,
     min_partners=1, work_dir=OUT / "val_sfm-sfm", detector="xfeat", progress=False)
print("val sfm xfeat", time.time() - t, flush=True)
main("sfm", OUT / "train_sfm_xfeat.h5", seed=0, images=[T / s / "images" for s in TRAIN_SETS],
     db_per_query=5, min_partners=1, work_dir=OUT / "train_sfm-sfm", detector="xfeat",
     progress=False)
print("train sfm xfeat", time.time() - t, flush=True)
