"""RigNet's dataset format -> `Character` (numpy only), so users who have that dataset can train on it.

RigNet (Xu et al. 2020, ModelsResource-RigNetv1) stores each model as `obj/<id>.obj` (the mesh) and
`rig_info/<id>.txt`, whose lines are

    joints <name> <x> <y> <z>             a joint (bone head) position
    root <name>                           the root joint
    hier <parent name> <child name>       one edge of the joint tree
    skin <vertex index> <joint> <weight> [<joint> <weight> ...]   weights of one vertex (0-based)

Each joint is one bone: head at the joint, tail by the child rule of `derive_tails` (the same rule
the bpy loader uses), weights on the joints as given, renormalised. There are no animations (K = 0
frames) and one part. Vertices with no skin line are reported in `unweighted` and copy the nearest
weighted vertex's row.

    python -m training.data.rignet --data /path/to/RigNetv1 --cache /path/to/cache [--ids ids.txt]

writes one .npz per model and an index.json in the same format as `training.data.build`.
"""

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from training.data.character import (
    derive_tails,
    save_character,
    source_hash,
    unit_box_character,
)

RIGNET_LOADER_VERSION = 1


def read_obj(path):
    """Vertices (n,3) float64 and triangles (m,3) int64 of an OBJ file (polygons fan-triangulated;
    `f a/b/c` forms and negative indices accepted)."""
    vertices, faces = [], []
    with open(path) as handle:
        for number, line in enumerate(handle, 1):
            words = line.split()
            if not words:
                continue
            if words[0] == "v":
                vertices.append([float(w) for w in words[1:4]])
            elif words[0] == "f":
                corners = [int(w.split("/")[0]) for w in words[1:]]
                corners = [c - 1 if c > 0 else len(vertices) + c for c in corners]
                if len(corners) < 3:
                    raise ValueError(f"{path}:{number}: a face needs 3 or more corners, got {len(corners)}")
                faces.extend([corners[0], corners[i], corners[i + 1]] for i in range(1, len(corners) - 1))
    vertices = np.array(vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.array(faces, dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError(f"{path}: no vertices or no faces; is it an OBJ mesh?")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"{path}: a face refers to a vertex outside 1..{len(vertices)}")
    return vertices, faces


def read_rig_info(path, n_vertices):
    """-> (joint names list, positions (B,3) float64, parents (B,) int64, weights (n,B) float64 raw)."""
    names, positions, edges, skins, roots = [], [], [], [], []
    with open(path) as handle:
        for number, line in enumerate(handle, 1):
            words = line.split()
            if not words:
                continue
            kind = words[0]
            if kind == "joints" and len(words) == 5:
                names.append(words[1])
                positions.append([float(w) for w in words[2:5]])
            elif kind == "root" and len(words) == 2:
                roots.append(words[1])
            elif kind == "hier" and len(words) == 3:
                edges.append((words[1], words[2]))
            elif kind == "skin" and len(words) >= 4 and len(words) % 2 == 0:
                skins.append((int(words[1]), words[2::2], [float(w) for w in words[3::2]]))
            else:
                raise ValueError(f"{path}:{number}: not a RigNet rig_info line: {line.strip()!r}")
    index = {name: i for i, name in enumerate(names)}
    if len(index) != len(names) or not names:
        raise ValueError(f"{path}: joint names must be present and unique")
    parents = np.full(len(names), -1, dtype=np.int64)
    for parent, child in edges:
        if parent not in index or child not in index:
            raise ValueError(f"{path}: hier line names an unknown joint ({parent} -> {child})")
        parents[index[child]] = index[parent]
    if roots and parents[index[roots[0]]] != -1:
        raise ValueError(f"{path}: root joint {roots[0]} has a parent")
    weights = np.zeros((n_vertices, len(names)), dtype=np.float64)
    for vertex, joints, values in skins:
        if not 0 <= vertex < n_vertices:
            raise ValueError(f"{path}: skin line for vertex {vertex}, the mesh has {n_vertices}")
        for joint, value in zip(joints, values, strict=True):
            if joint not in index:
                raise ValueError(f"{path}: skin line names an unknown joint {joint}")
            weights[vertex, index[joint]] += value
    return names, np.array(positions, dtype=np.float64), parents, weights


def load_rignet(obj_path, rig_info_path, *, source=None):
    """One RigNet model -> `Character` in its unit box (see module docstring)."""
    vertices, faces = read_obj(obj_path)
    names, heads, parents, weights = read_rig_info(rig_info_path, len(vertices))
    weights = np.clip(weights, 0.0, None)
    had_weight = weights.sum(axis=1) > 0
    if not had_weight.any():
        raise ValueError(f"{rig_info_path}: no vertex has a skin weight")
    if not had_weight.all():
        donors = np.flatnonzero(had_weight)
        _, nearest = cKDTree(vertices[donors]).query(vertices[~had_weight])
        weights[~had_weight] = weights[donors[nearest]]
    weights /= weights.sum(axis=1, keepdims=True)
    # joints carry no tails: start from a tiny upward stub, which the child rule replaces
    stub = heads + np.array([0.0, 0.0, 1e-3 * float(np.ptp(vertices, axis=0).max())])
    tails, derived = derive_tails(heads, stub, parents)
    n_bones = len(names)
    return unit_box_character(
        vertices=vertices,
        faces=faces,
        part_ids=np.zeros(len(vertices), dtype=np.int64),
        part_names=[Path(obj_path).stem],
        part_rigid_bone=np.array([-1], dtype=np.int64),
        weights=weights,
        unweighted=~had_weight,
        bone_names=names,
        heads=heads,
        tails=tails,
        tails_imported=stub,
        tail_derived=derived,
        parents=parents,
        importer_deform=np.ones(n_bones, dtype=bool),
        pose_matrices=np.zeros((0, n_bones, 4, 4)),
        pose_action=np.zeros(0, dtype=np.int64),
        pose_frame=np.zeros(0),
        action_names=[],
        meta={
            "source": source or Path(obj_path).name,
            "sha256": source_hash(obj_path) + source_hash(rig_info_path)[:16],
            "loader_version": RIGNET_LOADER_VERSION,
            "importer": "rignet",
            "n_unweighted": int((~had_weight).sum()),
            "flipped_parts": [],
            "notes": [],
        },
    )


def build_rignet_cache(data_dir, cache_dir, model_ids=None, log=print):
    """Convert `data_dir/obj/<id>.obj` + `data_dir/rig_info/<id>.txt` for every id (all obj files by
    default) into `cache_dir`, with an index.json like training.data.build's. Returns the index."""
    data_dir, cache_dir = Path(data_dir), Path(cache_dir)
    if not (data_dir / "obj").is_dir() or not (data_dir / "rig_info").is_dir():
        raise ValueError(f"{data_dir} must hold obj/ and rig_info/ (RigNet's layout)")
    if model_ids is None:
        model_ids = sorted(p.stem for p in (data_dir / "obj").glob("*.obj"))
    cache_dir.mkdir(parents=True, exist_ok=True)
    index = {}
    for model_id in model_ids:
        relative = f"obj/{model_id}.obj"
        try:
            character = load_rignet(data_dir / relative, data_dir / "rig_info" / f"{model_id}.txt",
                                    source=relative)
        except (OSError, ValueError) as error:
            index[relative] = {"status": "failed", "reason": str(error)}
            log(f"{relative}: failed {error}")
            continue
        name = f"rignet_{model_id}-{character.meta['sha256'][:16]}-r{RIGNET_LOADER_VERSION}.npz"
        save_character(character, cache_dir / name)
        index[relative] = {"status": "ok", "cache_file": name, "n_vertices": character.n_vertices,
                           "n_bones": character.n_bones, "n_unweighted": int(character.unweighted.sum())}
    (cache_dir / "index.json").write_text(json.dumps(index, indent=1, sort_keys=True))
    return index


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--data", required=True, help="RigNet dataset folder (with obj/ and rig_info/)")
    parser.add_argument("--cache", required=True, help="output folder for .npz files and index.json")
    parser.add_argument("--ids", help="text file with one model id per line (e.g. RigNet's test_final.txt)")
    args = parser.parse_args(argv)
    ids = Path(args.ids).read_text().split() if args.ids else None
    index = build_rignet_cache(args.data, args.cache, ids)
    n_ok = sum(entry["status"] == "ok" for entry in index.values())
    print(f"{n_ok} of {len(index)} RigNet models written to {args.cache}")


if __name__ == "__main__":
    main()
