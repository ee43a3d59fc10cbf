"""Minetest (Luanti) "Mobs Redo" animals and monsters: 13 Blitz3D .b3d characters of the shared folder.

Interface: `training.data.sources` (fetch, build, index entries). The files are the shared folder's
own (`minetest_mobs/`, copied byte-for-byte from minetest-mirrors/mobs_animal and mobs_monster), so
nothing is downloaded and a character's id is its path in the shared folder, like every other shared
character (`minetest_mobs/mobs_animal/mobs_cow.b3d`); its family follows `training.data.split.family_of`.
Blender cannot import .b3d, so `training.data.b3d` parses the chunks and this module turns them into
a `Character`:

- bones are the NODE chunks with a BONE chunk, in file order; a bone's parent is its nearest ancestor
  node that is a bone (plain nodes such as the mesh's own node only pass their transform on);
- rotations: Blitz3D (left-handed) rotates by the CONJUGATE of the stored (w,x,y,z) quaternion in
  column-vector maths. Checked on the 13 mobs: with the conjugate every weighted bone's head lies
  near its vertices (median head-to-nearest-own-vertex distance 0.04-0.18 of the mesh size; with the
  quaternion as stored the bunny's is 0.46, pumba's 0.36, the cow's 0.15 with heads up to 0.70 away);
- skinning matrices of frame t: posed_global_b(t) @ rest_global_b^-1, keys interpolated (linear,
  slerp), on the mesh in its node's rest placement;
- weights: raw (vertex id, weight) pairs summed per vertex and bone, negative ones dropped, vertices
  without any copy the nearest weighted vertex, rows renormalised (sums in the files: 0.73 to 5.06);
- Minetest is y up (and left-handed): every point goes through the swap (x,y,z) -> (x,z,y), the
  inverse of what the Blender .b3d exporters do, so the cache is Blender's right-handed z up, not a
  mirror image: a "Left" bone lies on the creature's left, up x forward (the cow faces +y, its Left
  legs are at -x); matrices are conjugated by the same swap. The swap is a reflection, so triangles
  are reversed to stay outward (all 13 mobs then enclose a positive signed volume);
- one action "timeline" (the mods cut the single ANIM timeline into clips by frame range in their
  .lua files), sampled at `FRAMES` evenly spaced whole frames over the keyed range.

Licences per file come from the mods' license.txt (CC0-1.0, MIT or WTFPL), in `FILES` with their authors.
"""

import time
from pathlib import Path, PurePosixPath

import numpy as np

from training.data.b3d import read_b3d
from training.data.build import (
    DATA_ENV,
    default_data_dir,
    failed_entry,
    normalised_weights,
    summary,
    unique_names,
)
from training.data.character import (
    derive_tails,
    load_character,
    save_character,
    source_hash,
    transform_points,
    unit_box_character,
    y_axis_tails,
)
from training.data.seglabels import character_labels
from training.data.split import family_of

SOURCE = "minetest"
SOURCE_FOLDER = "minetest"
PACK = "minetest_mobs"
GENERATED = False
# Bumped whenever this module's output changes, so stale cache files are rebuilt.
BUILDER_VERSION = 1
FRAMES = 16

# path in the shared folder -> (SPDX licence, authors as the mod's license.txt credits the model)
_CONVERTED = "converted to .b3d by sirrobzerrone"
_EDITED = "edited by SirrobZeroone"
FILES = {
    "minetest_mobs/mobs_animal/mobs_bee.b3d": ("MIT", "Krupno Pavel; " + _CONVERTED),
    "minetest_mobs/mobs_animal/mobs_bunny.b3d": ("CC0-1.0", "ExeterDad"),
    "minetest_mobs/mobs_animal/mobs_chicken.b3d": ("CC0-1.0", "JK Murray; " + _CONVERTED),
    "minetest_mobs/mobs_animal/mobs_cow.b3d": ("CC0-1.0", "sirrobzerrone"),
    "minetest_mobs/mobs_animal/mobs_kitten.b3d": ("WTFPL", "Jordach/BFD"),
    "minetest_mobs/mobs_animal/mobs_pumba.b3d": ("MIT", "Krupno Pavel; " + _CONVERTED),
    "minetest_mobs/mobs_animal/mobs_sheep.b3d": ("WTFPL", "Krupnov Pavel; " + _CONVERTED),
    "minetest_mobs/mobs_monster/mobs_dungeon_master.b3d": ("WTFPL", "Pavel_S and PilzAdam"),
    "minetest_mobs/mobs_monster/mobs_mese_monster.b3d": ("CC0-1.0", "SirrobZeroone"),
    "minetest_mobs/mobs_monster/mobs_oerkki.b3d": ("WTFPL", "Pavel_S and PilzAdam"),
    "minetest_mobs/mobs_monster/mobs_sand_monster.b3d": ("WTFPL", "Pavel_S and PilzAdam; " + _EDITED),
    "minetest_mobs/mobs_monster/mobs_stone_monster.b3d": ("WTFPL", "Pavel_S and PilzAdam; " + _EDITED),
    "minetest_mobs/mobs_monster/mobs_tree_monster.b3d": ("WTFPL", "Pavel_S and PilzAdam"),
}
LICENCE = "CC0-1.0 AND MIT AND WTFPL"  # per character: FILES, and the index entry's "licence"
ATTRIBUTION = (
    "Minetest Mobs Redo models (github.com/minetest-mirrors/mobs_animal, mobs_monster): "
    + "; ".join(f"{PurePosixPath(path).name} by {authors} ({licence})"
                for path, (licence, authors) in FILES.items())
    + ". MIT: Copyright (c) 2014 Krupnov Pavel and 2016 TenPlus1."
)

# Blitz3D y up, left-handed -> Blender z up, right-handed: swap y and z (its own inverse).
Y_UP_TO_Z_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


def fetch(downloads, log=print):
    """The shared character folder (nothing to download: the .b3d files are in it). `downloads` is
    unused. Raises FileNotFoundError naming the folder when it lacks minetest_mobs/."""
    root = default_data_dir()
    if not (root / PACK).is_dir():
        raise FileNotFoundError(
            f"{root / PACK} does not exist: point {DATA_ENV} at the shared character folder "
            "that holds minetest_mobs/ (or pass --data to training.data.build_all)"
        )
    log(f"minetest: {len(find_files(root))} .b3d files in {root / PACK}")
    return root


def find_files(root):
    """Sorted paths (str, '/' separated, relative to `root`) of the .b3d files under root/minetest_mobs."""
    return sorted(p.relative_to(root).as_posix() for p in (Path(root) / PACK).rglob("*.b3d"))


def load_b3d_character(path, *, relative_path=None, frames=FRAMES):
    """Read one .b3d file into a `Character` (unit box, Blender z up; see the module docstring).

    Parameters
    ----------
    path : str or Path of a .b3d file with one mesh and at least one bone carrying weight
    relative_path : str stored in meta["source"] (defaults to the file name)
    frames : int, number of frames sampled evenly over the keyed range (one action "timeline")

    Raises `training.data.b3d.B3DFormatError` for malformed files and ValueError when the file holds
    no mesh, several meshes, or no bone with weight.
    """
    started = time.perf_counter()
    path = Path(path)
    scene = read_b3d(path)
    if len(scene.meshes) != 1:
        raise ValueError(f"{path}: {len(scene.meshes)} MESH chunks; this loader reads files with exactly one")
    mesh = scene.meshes[0]
    bones = scene.bones()
    if len(bones) == 0:
        raise ValueError(f"{path}: no NODE has a BONE chunk, so there are no skin weights to learn from")
    _conjugate_rotations(scene)
    rest = scene.global_matrices()
    n_vertices, n_bones = len(mesh.vertices), len(bones)

    raw = np.zeros((n_vertices, n_bones))
    for column, node in enumerate(bones):
        np.add.at(raw[:, column], scene.nodes[node].bone_vertices, scene.nodes[node].bone_weights)
    swap = Y_UP_TO_Z_UP
    world = swap @ rest[mesh.node]
    vertices = transform_points(world, mesh.vertices)
    weights, had_weight, notes = normalised_weights(
        vertices, raw, empty_message=f"{path}: its BONE chunks give no vertex a positive weight")

    parents = np.array([_bone_parent(scene, node, bones) for node in bones], dtype=np.int64)
    bone_rest = swap @ rest[bones]  # (B,4,4) bone frames in z-up space
    heads = bone_rest[:, :3, 3]
    tails_imported = y_axis_tails(bone_rest, parents, vertices)
    tails, tail_derived = derive_tails(heads, tails_imported, parents)

    faces = mesh.triangles[:, ::-1].copy()  # the swap is a reflection: it turns the winding inside out

    sampled, timeline = _sample_frames(scene, frames)
    rest_inverse = np.linalg.inv(rest[bones])
    pose_world = np.array([swap @ scene.global_matrices(t)[bones] @ rest_inverse @ swap for t in sampled])
    pose_world = pose_world.reshape(len(sampled), n_bones, 4, 4)

    names = unique_names([scene.nodes[node].name for node in bones])
    return unit_box_character(
        vertices=vertices,
        faces=faces.astype(np.int64),
        part_ids=np.zeros(n_vertices, dtype=np.int64),
        part_names=[scene.nodes[mesh.node].name],
        part_rigid_bone=np.array([-1], dtype=np.int64),
        weights=weights,
        unweighted=~had_weight,
        bone_names=names,
        heads=heads,
        tails=tails,
        tails_imported=tails_imported,
        tail_derived=tail_derived,
        parents=parents,
        importer_deform=np.ones(n_bones, dtype=bool),
        pose_matrices=pose_world,
        pose_action=np.zeros(len(sampled), dtype=np.int64),
        pose_frame=np.asarray(sampled, dtype=np.float64),
        action_names=[timeline] if len(sampled) else [],
        meta={
            "source": relative_path or path.name,
            "sha256": source_hash(path),
            "importer": "training.data.b3d",
            "builder_version": BUILDER_VERSION,
            "b3d_version": scene.version,
            "animation_frames_fps": list(scene.animation) if scene.animation else None,
            "n_unweighted": int((~had_weight).sum()),
            "flipped_parts": [scene.nodes[mesh.node].name],
            "load_seconds": round(time.perf_counter() - started, 3),
            "notes": notes,
        },
    )


def build(root, cache_dir, *, seed=0, limit=None, log=print):
    """Cache every .b3d under root/minetest_mobs into cache_dir/minetest; index entries (see
    `training.data.sources`). `seed` is unused: nothing here is random. Resumable: a file whose cache
    file (name from its sha256 and BUILDER_VERSION) exists is read back, not rebuilt."""
    root, cache_dir = Path(root), Path(cache_dir)
    entries = []
    for number, relative_path in enumerate(find_files(root)[:limit], 1):
        licence, authors = FILES.get(relative_path, (None, None))
        entry = {"id": relative_path, "source": SOURCE, "generated": GENERATED, "licence": licence,
                 "attribution": authors}
        if licence is None:
            reason = "not in minetest.FILES: its licence has not been checked; add it"
            entries.append(failed_entry(entry, reason))
            log(f"[{number}] {relative_path}: failed (licence unknown)")
            continue
        sha256 = source_hash(root / relative_path)
        folder = PurePosixPath(relative_path).parent.name
        stem = PurePosixPath(relative_path).stem
        cache_file = f"{SOURCE_FOLDER}/{folder}__{stem}-{sha256[:16]}-v{BUILDER_VERSION}.npz"
        try:
            if (cache_dir / cache_file).is_file():
                character, state = load_character(cache_dir / cache_file), "cached"
            else:
                character = load_b3d_character(root / relative_path, relative_path=relative_path)
                state = "built"
                save_character(character, cache_dir / cache_file)
        except ValueError as error:
            entries.append(failed_entry(entry, str(error)))
            log(f"[{number}] {relative_path}: failed: {error}")
            continue
        deform_names = [character.bone_names[b] for b in character.deform_bones()]
        entries.append({
            **entry, "status": "ok", "cache_file": cache_file, "sha256": sha256,
            "family": family_of(relative_path, deform_names),
            "humanoid": bool(character_labels(character).humanoid),
            **summary(character),
        })
        log(f"[{number}] {relative_path}: {state} "
            f"({character.n_vertices} vertices, {character.n_bones} bones)")
    return entries


def _conjugate_rotations(scene):
    """Blitz3D's stored quaternions rotate the other way: conjugate them (rest and keys) in place."""
    conjugate = np.array([1.0, -1.0, -1.0, -1.0])
    for node in scene.nodes:
        node.rotation = node.rotation * conjugate
        frames, values = node.rotation_keys
        node.rotation_keys = (frames, values * conjugate)


def _bone_parent(scene, node, bones):
    """Index into `bones` of the nearest ancestor of `node` that is a bone, -1 when none is."""
    position = {int(b): i for i, b in enumerate(bones)}
    parent = scene.nodes[node].parent
    while parent >= 0 and parent not in position:
        parent = scene.nodes[parent].parent
    return position.get(parent, -1)


def _sample_frames(scene, frames):
    """(sampled whole frames (K,) float64, action name): evenly spread over the keyed frame range."""
    keyed = scene.key_frame_range()
    if keyed is None or frames < 1:
        return np.zeros(0), "timeline"
    first, last = keyed
    return np.unique(np.linspace(first, last, frames).round()), "timeline"
