"""The procedural driving world (docs/architecture.md: The synthetic world): Occ3D-nuScenes-layout datasets from a seed.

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
4. ``lidar``: a 32-beam spinning lidar (nuScenes mounting height) swept over the scene, keyframes
   and the sweeps between them; the static world's returns accumulate in the global frame over
   the whole scene, each agent's in its own box frame.
5. ``frames``: per keyframe, the returns that fall into the ego grid become labels (the class of
   the surface hit; every other voxel free), as in Occ3D; ``mask_lidar`` is every labelled
   voxel plus the free space a 2.5-D ray cast from the current frame sees, ``mask_camera`` that
   cast inside six camera frustums. ``style="clean"`` labels the whole world instead (gathered
   from the rasters, agents as boxes), the project's earlier look.
6. ``noise``: the optional perception-noised copy; ``generate``: the layout on disk.

So the labels are sparse where Occ3D's are: empty columns behind buildings and far away,
fragmented facades and crowns (glass and gaps return nothing), scan rings on distant ground,
agents seen from one side. Deterministic: the same config gives byte-identical files.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from occtens.lazy import lazy_exports

if TYPE_CHECKING:
    from occtens.data.synthetic.config import SynthConfig
    from occtens.data.synthetic.generate import SynthSummary, generate_dataset, generate_scene, scene_name, frame_token, npz_bytes

# public name -> its module, imported on first use (importing one module of the package loads no other)
_EXPORTS = {
    "SynthConfig": "occtens.data.synthetic.config",
    "SynthSummary": "occtens.data.synthetic.generate",
    "generate_dataset": "occtens.data.synthetic.generate",
    "generate_scene": "occtens.data.synthetic.generate",
    "scene_name": "occtens.data.synthetic.generate",
    "frame_token": "occtens.data.synthetic.generate",
    "npz_bytes": "occtens.data.synthetic.generate",
}

__all__ = list(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
