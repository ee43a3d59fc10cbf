"""Cage Skin engine: CageNet skinning and segmentation for wild meshes, numpy in, numpy out.

Never imports bpy or torch. Heavy submodules load on first use, so `import cagenet_engine` stays cheap.

Public API (stable; see DESIGN.md):
    build_cage(vertices, faces, **options) -> Cage
    CageBinding(mesh_vertices, cage_vertices, cage_faces).to_mesh(cage_values)
    Skeleton(names, heads, tails, parents)
    skin_weights(vertices, faces, skeleton, **options) -> (n, B) float32 (bone heat or the network)
    segment(vertices, faces, **options) -> (n,) int, labels in SEGMENT_LABELS (skeleton=: from it)
    humanoid_labels(bone_names, heads, parents, vertices, weights) -> HumanoidLabels
"""

from importlib import import_module

__version__ = "0.1.0"

# public name -> submodule that defines it
_EXPORTS = {
    "validate_mesh": "mesh",
    "triangulate_polygons": "mesh",
    "merge_parts": "mesh",
    "normalise_unit_box": "mesh",
    "UnitBoxTransform": "mesh",
    "MAX_VERTICES": "mesh",
    "MAX_FACES": "mesh",
    "Cage": "cage",
    "build_cage": "cage",
    "surface_defects": "cage",
    "CageBinding": "mvc",
    "mean_value_coordinates": "mvc",
    "Skeleton": "skeleton",
    "CageOperators": "operators",
    "heat_kernel_signature": "operators",
    "volumetric_bone_distance": "features",
    "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "CheckpointError": "checkpoint",
    "skin_weights": "pipeline",
    "segment": "pipeline",
    "SEGMENT_LABELS": "specification",
    "linear_blend_skinning": "lbs",
    "face_labels": "pipeline",
    "limit_influences": "pipeline",
    "UntrainedCheckpointWarning": "pipeline",
    "trained_cage_faces": "pipeline",
    "bones_outside_mesh": "pipeline",
    "rigid_part_weights": "rigid",
    "bone_heat_weights": "heat",
    "SKIN_METHODS": "pipeline",
    "DEFAULT_SKIN_METHOD": "pipeline",
    "mesh_pieces": "rigid",
    "chain_tails": "skeleton",
    "repair_tails": "skeleton",
    "RIGGING_MAX_INFLUENCES": "pipeline",
    "RIGGING_PRUNE_THRESHOLD": "pipeline",
    "skinning_metrics": "metrics",
    "deformation_distances": "metrics",
    "segmentation_accuracy": "metrics",
    "humanoid_labels": "humanoid",
    "HumanoidLabels": "humanoid",
    "bone_side": "humanoid",
    "name_tokens": "humanoid",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'cagenet_engine' has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
