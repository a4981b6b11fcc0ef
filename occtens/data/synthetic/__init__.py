"""The procedural driving world (DESIGN 2.5): Occ3D-nuScenes-layout datasets from a seed.

``generate_dataset(out_dir, SynthConfig(...)) -> SynthSummary`` is the API behind
``occtens synth``. Modules: network (streets, routes), traffic (ego + agents, IDM), world (static
rasters), frames (voxelization, visibility masks), noise (perception copy), generate (layout).
"""

from .config import SynthConfig
from .generate import SynthSummary, frame_token, generate_dataset, generate_scene, npz_bytes, scene_name

__all__ = ["SynthConfig", "SynthSummary", "generate_dataset", "generate_scene", "scene_name", "frame_token", "npz_bytes"]
