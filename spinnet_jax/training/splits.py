"""The published train/validation splits of the training data sets.

3DMatch: the 54 training scenes of the official split (the 8 test scenes are the benchmark) divided
into 48 for training and 6 for validation, as the 3DMatch training package used by FCGF, D3Feat and
SpinNet's `script/cal_overlap.py` (its `scene_list_train.txt` / `scene_list_val.txt`) lists them.
KITTI odometry: sequences 0-5 train, 6-7 validate, 8-10 are the test benchmark (FCGF, SpinNet).
"""

from __future__ import annotations

from spinnet_jax.datasets import kitti, threedmatch

THREEDMATCH_TRAIN_SCENES = (
    "sun3d-brown_bm_1-brown_bm_1",
    "sun3d-brown_cogsci_1-brown_cogsci_1",
    "sun3d-brown_cs_2-brown_cs2",
    "sun3d-brown_cs_3-brown_cs3",
    "sun3d-harvard_c3-hv_c3_1",
    "sun3d-harvard_c5-hv_c5_1",
    "sun3d-harvard_c6-hv_c6_1",
    "sun3d-harvard_c8-hv_c8_3",
    "sun3d-home_bksh-home_bksh_oct_30_2012_scan2_erika",
    "sun3d-hotel_nips2012-nips_4",
    "sun3d-hotel_sf-scan1",
    "sun3d-mit_32_d507-d507_2",
    "sun3d-mit_46_ted_lab1-ted_lab_2",
    "sun3d-mit_76_417-76-417b",
    "sun3d-mit_dorm_next_sj-dorm_next_sj_oct_30_2012_scan1_erika",
    "sun3d-mit_w20_athena-sc_athena_oct_29_2012_scan1_erika",
    "7-scenes-chess",
    "7-scenes-fire",
    "7-scenes-office",
    "7-scenes-pumpkin",
    "7-scenes-stairs",
    "rgbd-scenes-v2-scene_01",
    "rgbd-scenes-v2-scene_02",
    "rgbd-scenes-v2-scene_03",
    "rgbd-scenes-v2-scene_04",
    "rgbd-scenes-v2-scene_05",
    "rgbd-scenes-v2-scene_06",
    "rgbd-scenes-v2-scene_07",
    "rgbd-scenes-v2-scene_08",
    "rgbd-scenes-v2-scene_09",
    "rgbd-scenes-v2-scene_11",
    "rgbd-scenes-v2-scene_12",
    "rgbd-scenes-v2-scene_13",
    "rgbd-scenes-v2-scene_14",
    "bundlefusion-apt0",
    "bundlefusion-apt1",
    "bundlefusion-apt2",
    "bundlefusion-copyroom",
    "bundlefusion-office1",
    "bundlefusion-office2",
    "bundlefusion-office3",
    "analysis-by-synthesis-apt1-kitchen",
    "analysis-by-synthesis-apt1-living",
    "analysis-by-synthesis-apt2-bed",
    "analysis-by-synthesis-apt2-living",
    "analysis-by-synthesis-apt2-luke",
    "analysis-by-synthesis-office2-5a",
    "analysis-by-synthesis-office2-5b",
)

THREEDMATCH_VAL_SCENES = (
    "sun3d-brown_bm_4-brown_bm_4",
    "sun3d-harvard_c11-hv_c11_2",
    "7-scenes-heads",
    "rgbd-scenes-v2-scene_10",
    "bundlefusion-office0",
    "analysis-by-synthesis-apt2-kitchen",
)

# The benchmark scenes and sequences: never trained on.
THREEDMATCH_TEST_SCENES = threedmatch.SCENES
KITTI_TEST_SEQUENCES = kitti.TEST_SEQUENCES

KITTI_TRAIN_SEQUENCES = (0, 1, 2, 3, 4, 5)
KITTI_VAL_SEQUENCES = (6, 7)
