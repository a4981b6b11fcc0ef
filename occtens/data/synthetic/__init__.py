"""The procedural driving world (DESIGN 2.5): Occ3D-nuScenes-layout datasets from a seed.

``generate_dataset(out_dir, SynthConfig(...)) -> SynthSummary`` is the API behind
``occtens synth``; the output is read by ``occtens index --source occ3d`` like the real release.

How a scene is made (one new world per scene; val scenes come from another branch of the seed
tree, so they are other maps):

1. ``network``: a street grid with irregular spacing, curved streets, 1-2 lanes per direction,
   medians, parking lanes, verges, sidewalks, traffic lights; lane-following routes with turns
   and lane changes, resampled at 0.5 m.
2. ``traffic``: the ego and the traffic near its route (cars, trucks, buses, trucks with
   trailers, construction vehicles, motorcycles, cyclists) driven by the Intelligent Driver Model
   (queues, red lights, yielding to pedestrians on crosswalks, curve speed limits); pedestrians
   and cyclists on sidewalks; parked vehicles and construction zones.
3. ``world``: the static world as 0.2 m rasters in global coordinates (ground class and height
   with a per-world offset and gentle slopes, buildings as facade shells, trees with trunks and
   crowns, hedges, poles, benches, barriers, cones, parking lots, parks, courtyards).
4. ``frames``: per keyframe, a gather of the rasters at the ego grid's cell centres, the moving
   agents rasterized as boxes, columns filled by height; ``mask_lidar`` / ``mask_camera`` from a
   2.5-D ray cast and six camera frustums.
5. ``noise``: the optional perception-noised copy; ``generate``: the layout on disk.

The labels are the whole world around the ego (ground everywhere except inside buildings, whose
interiors no sensor reaches and are free, as in Occ3D); what the sensors actually see is what the
masks say. Deterministic: the same config gives byte-identical files.
"""

from .config import SynthConfig
from .generate import SynthSummary, frame_token, generate_dataset, generate_scene, npz_bytes, scene_name

__all__ = ["SynthConfig", "SynthSummary", "generate_dataset", "generate_scene", "scene_name", "frame_token", "npz_bytes"]
