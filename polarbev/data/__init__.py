"""nuScenes data for PolarBEV: the devkit-backed dataset, BEV labels, batching, the nuScenes names they use
(:mod:`polarbev.data.nuscenes_names`), and a synthetic nuScenes-format dataset generator
(:mod:`polarbev.data.synthetic`, imported on its own)."""

from polarbev.data.labels import BEVBoxes, footprint_cells, rasterise
from polarbev.data.loader import collate, make_dataloader
from polarbev.data.nuscenes_dataset import NuScenesBEV

__all__ = ["BEVBoxes", "NuScenesBEV", "collate", "footprint_cells", "make_dataloader", "rasterise"]
