"""Characters of two Cube-engine games in Debian: Sauerbraten (`cube2-data`) and Red Eclipse
(`redeclipse-data`), as IQM and MD5 files.

Interface: `training.data.sources` (fetch, build, index entries). `fetch` runs `apt-get download` for
both packages (173 MB and 862 MB) and extracts only the model folders named in `CHARACTERS` and the
packages' copyright files into `downloads/cube/<package>/`. Blender cannot import .iqm or .md5mesh,
so `training.data.iqm` and `training.data.md5` parse them and this module turns each into a `Character`:

- the mesh in its bind pose (the files' z-up model space, kept as it is); triangles reversed when
  the mesh's signed volume comes out negative, so that they face outward like every other source's;
- one part per mesh of the file; weights the files' blend weights summed per vertex and joint,
  rows renormalised, a vertex with none copies its nearest weighted vertex;
- every joint is a bone (the files hold no deform flag; bones no vertex weighs on are control or
  attachment joints and carry no weight); heads at the joints' bind positions, imported tails along
  each joint's y axis (how Blender's exporters orient them), tails by the child rule;
- animations: each action is a file of its own (`anims`), sampled at `FRAMES_PER_ACTION` frames evenly
  over its range, at most `MAX_ACTIONS` actions evenly spread over them sorted by action name (a name
  two files share gets .001, Blender's rule); the
  skinning matrices are posed_global(t) @ bind_global^-1. An action file whose joints do not match
  the model's names and count is skipped with a note.

Licences and authors from the packages' debian/copyright files: Sauerbraten's models CC-BY-3.0
(snoutx10k by John 'geartrooper' Siar, Frankie from the Apricot project's Yo Frankie!), Red Eclipse's
actors CC-BY-SA-3.0+ (the Red Eclipse Team).
"""

import shutil
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from training.data.build import failed_entry, normalised_weights, summary, unique_names
from training.data.character import (
    derive_tails,
    load_character,
    save_character,
    signed_volume,
    source_hash,
    unit_box_character,
    y_axis_tails,
)
from training.data.iqm import IQMFormatError, global_matrices, read_iqm
from training.data.md5 import MD5FormatError, MD5Mesh, read_md5anim, read_md5mesh
from training.data.seglabels import character_labels

SOURCE = "cube"
SOURCE_FOLDER = "cube"
GENERATED = False
# Bumped whenever this module's output changes, so stale cache files are rebuilt.
BUILDER_VERSION = 2
MAX_ACTIONS = 8
FRAMES_PER_ACTION = 4

CUBE2, REDECLIPSE = "cube2-data", "redeclipse-data"
PACKAGE_DATA = {CUBE2: "usr/share/games/cube2/packages/models", REDECLIPSE: "usr/share/games/redeclipse/data"}
COPYRIGHT = "usr/share/doc/{package}/copyright"
_CUBE2_CREDIT = "Sauerbraten (cube2-data)"
_RE_CREDIT = "Red Eclipse (redeclipse-data), Red Eclipse Team 2009-2017"


@dataclass(frozen=True)
class CubeCharacter:
    """One character: its package, model file and action files (globs) relative to the package's
    data folder, the family it shares with its near-copies, licence and who to credit."""

    package: str
    model: str
    anims: str
    family: str
    licence: str
    attribution: str


CHARACTERS = {
    "cube/snoutx10k": CubeCharacter(
        CUBE2, "snoutx10k/snoutx10k.iqm", "snoutx10k/*.md5anim.iqm", "cube/snoutx10k", "CC-BY-3.0",
        f"snoutx10k by John 'geartrooper' Siar, {_CUBE2_CREDIT}"),
    "cube/frankie": CubeCharacter(
        CUBE2, "frankie/Frankie.iqm", "frankie/Frankie_*.iqm", "cube/frankie", "CC-BY-3.0",
        f"Frankie, from Yo Frankie! by the Apricot project (Blender Foundation), {_CUBE2_CREDIT}"),
    "cube/redeclipse_player_male": CubeCharacter(
        REDECLIPSE, "actors/player/male/RE_Player_male.iqm", "actors/player/*.iqm",
        "cube/redeclipse_player", "CC-BY-SA-3.0+", f"Red Eclipse player (male), {_RE_CREDIT}"),
    "cube/redeclipse_player_female": CubeCharacter(
        REDECLIPSE, "actors/player/female/RE_Player_female.iqm", "actors/player/*.iqm",
        "cube/redeclipse_player", "CC-BY-SA-3.0+", f"Red Eclipse player (female), {_RE_CREDIT}"),
    "cube/redeclipse_drone": CubeCharacter(
        REDECLIPSE, "actors/drone/mesh.md5mesh", "actors/drone/*.md5anim", "cube/redeclipse_drone",
        "CC-BY-SA-3.0+", f"Red Eclipse drone, {_RE_CREDIT}"),
}
LICENCE = "CC-BY-3.0 AND CC-BY-SA-3.0+"  # per character: CHARACTERS, and the index entry's "licence"
ATTRIBUTION = "; ".join(dict.fromkeys(c.attribution for c in CHARACTERS.values()))


@dataclass
class SkinnedModel(MD5Mesh):
    """What both readers give this module: an `MD5Mesh`'s fields (positions, triangles, vertex_mesh,
    mesh_names, raw weights (n,J), joint names and parents, bind (J,4,4) global joint matrices), read
    from either format, and actions: list of (name, (F,J,4,4) global joint matrices)."""

    actions: list = field(default_factory=list)


def fetch(downloads, log=print):
    """Find or `apt-get download` both packages' .debs under `downloads` (or downloads/debs) and
    extract the characters' folders and copyright files into downloads/cube/<package>/. Idempotent:
    a marker names the extracted .deb. Returns downloads/cube (the folder `build` reads)."""
    downloads = Path(downloads)
    root = downloads / "cube"
    for package in PACKAGE_DATA:
        deb = _find_deb(downloads, package)
        if deb is None:
            target = downloads / "debs"
            target.mkdir(parents=True, exist_ok=True)
            log(f"downloading {package} with apt-get into {target}")
            result = subprocess.run(["apt-get", "download", package], cwd=target, capture_output=True,
                                    text=True)
            deb = _find_deb(downloads, package)
            if result.returncode != 0 or deb is None:
                raise RuntimeError(f"apt-get download {package} failed ({result.returncode}): "
                                   f"{result.stderr.strip()[-400:]}; put {package}_*.deb into {target} "
                                   "by hand and run again")
        _extract(deb, package, root / package, log)
    return root


def _find_deb(downloads, package):
    for folder in (downloads, downloads / "debs"):
        found = sorted(folder.glob(f"{package}_*_all.deb")) if folder.is_dir() else []
        if found:
            return found[-1]
    return None


def _extract(deb, package, folder, log):
    marker = folder / ".extracted"
    stamp = f"{deb.name} {deb.stat().st_size}"
    if marker.is_file() and marker.read_text().strip() == stamp:
        log(f"{deb.name}: already extracted in {folder}")
        return
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    data = PACKAGE_DATA[package]
    folders = {Path(path).parent.as_posix() for c in CHARACTERS.values() if c.package == package
               for path in (c.model, c.anims)}
    # a folder inside another one comes with it (tar reports a pattern nothing is left to match as missing)
    folders = sorted(f for f in folders if not any(f.startswith(other + "/") for other in folders))
    members = [f"./{data}/{folder}/*" for folder in folders]
    members.append(f"./{COPYRIGHT.format(package=package)}")
    started = time.perf_counter()
    log(f"extracting {len(members) - 1} model folders and the copyright file of {deb} into {folder}")
    unpack = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
    tar = subprocess.run(["tar", "-x", "-C", str(folder), "--wildcards", *members],
                         stdin=unpack.stdout, capture_output=True, text=True)
    unpack.stdout.close()
    if unpack.wait() != 0 or tar.returncode != 0:
        raise RuntimeError(f"extracting {deb} failed: {tar.stderr.strip()[-400:]}; is it a complete .deb?")
    marker.write_text(stamp + "\n")
    log(f"extracted in {time.perf_counter() - started:.1f} s")


def read_model(model_path, anim_paths):
    """A `SkinnedModel` from one .iqm or .md5mesh and its action files (.iqm or .md5anim), plus notes
    (list of str) on action files skipped."""
    model_path = Path(model_path)
    notes = []
    if model_path.suffix.lower() == ".md5mesh":
        mesh = read_md5mesh(model_path)
        model = SkinnedModel(mesh.positions, mesh.triangles, mesh.vertex_mesh, mesh.mesh_names, mesh.weights,
                             mesh.joint_names, mesh.joint_parents, mesh.bind, [])
        for path in anim_paths:
            anim = read_md5anim(path)
            if anim.joint_names != mesh.joint_names or len(anim.frames) == 0:
                notes.append(f"{Path(path).name}: its joints are not the model's (or it has no frames), "
                             "skipped")
                continue
            model.actions.append((Path(path).stem, anim.frames))
        return model, notes
    iqm = read_iqm(model_path)
    names = iqm.mesh_names or ["mesh"]
    model = SkinnedModel(iqm.positions, iqm.triangles, np.maximum(iqm.vertex_mesh, 0), names,
                         iqm.skin_weights(), iqm.joint_names, iqm.joint_parents, iqm.bind_matrices(), [])
    for path in anim_paths:
        if Path(path).resolve() == model_path.resolve():
            continue
        anim_file = read_iqm(path)
        same = (anim_file.joint_names in ([], iqm.joint_names)
                and len(anim_file.joint_parents) == len(iqm.joint_parents)
                and (anim_file.joint_parents == iqm.joint_parents).all())
        for animation in anim_file.animations:
            if not same or animation.frames.shape[1] != len(iqm.joint_names) or len(animation.frames) == 0:
                notes.append(f"{Path(path).name}: {animation.name} does not animate the model's joints, "
                             "skipped")
                continue
            model.actions.append((animation.name, global_matrices(animation.frames, iqm.joint_parents)))
    return model, notes


def model_character(model, *, source, sha256, notes=(), max_actions=MAX_ACTIONS,
                    frames_per_action=FRAMES_PER_ACTION, started=None):
    """A `Character` (unit box) from a `SkinnedModel` (see the module docstring)."""
    started = time.perf_counter() if started is None else started
    notes = list(notes)
    weights, had_weight, weight_notes = normalised_weights(
        model.positions, model.weights, empty_message=f"{source}: no vertex carries weight on any joint")
    notes += weight_notes

    faces = np.asarray(model.triangles, dtype=np.int64)
    flipped = bool(signed_volume(model.positions, faces) < 0)
    if flipped:
        faces = faces[:, ::-1].copy()
    parents = np.asarray(model.joint_parents, dtype=np.int64)
    heads = model.bind[:, :3, 3]
    tails_imported = y_axis_tails(model.bind, parents, model.positions)
    tails, tail_derived = derive_tails(heads, tails_imported, parents)

    actions = sorted(model.actions, key=lambda action: action[0])
    if len(actions) > max_actions:
        spread = np.unique(np.linspace(0, len(actions) - 1, max_actions).round().astype(int))
        actions = [actions[i] for i in spread]
    bind_inverse = np.linalg.inv(model.bind)
    poses, pose_action, pose_frame = [], [], []
    for number, (_name, frames) in enumerate(actions):
        for frame in np.unique(np.linspace(0, len(frames) - 1, frames_per_action).round().astype(int)):
            poses.append(frames[frame] @ bind_inverse)
            pose_action.append(number)
            pose_frame.append(float(frame))
    n_bones = len(model.joint_names)
    return unit_box_character(
        vertices=np.asarray(model.positions, dtype=np.float64),
        faces=faces,
        part_ids=np.asarray(model.vertex_mesh, dtype=np.int64),
        part_names=list(model.mesh_names),
        part_rigid_bone=np.full(len(model.mesh_names), -1, dtype=np.int64),
        weights=weights,
        unweighted=~had_weight,
        bone_names=unique_names(model.joint_names),
        heads=heads,
        tails=tails,
        tails_imported=tails_imported,
        tail_derived=tail_derived,
        parents=parents,
        importer_deform=np.ones(n_bones, dtype=bool),
        pose_matrices=np.array(poses).reshape(-1, n_bones, 4, 4),
        pose_action=np.array(pose_action, dtype=np.int64),
        pose_frame=np.array(pose_frame, dtype=np.float64),
        action_names=unique_names([name for name, _ in actions]),
        meta={
            "source": source,
            "sha256": sha256,
            "importer": "training.data.sources.cube",
            "builder_version": BUILDER_VERSION,
            "n_unweighted": int((~had_weight).sum()),
            "flipped_parts": list(model.mesh_names) if flipped else [],
            "load_seconds": round(time.perf_counter() - started, 3),
            "notes": notes,
        },
    )


def load_cube_character(root, character_id):
    """The `Character` of one `CHARACTERS` entry from the folder `fetch` returned."""
    started = time.perf_counter()
    spec = CHARACTERS[character_id]
    data = Path(root) / spec.package / PACKAGE_DATA[spec.package]
    anims = sorted((data / Path(spec.anims).parent).glob(Path(spec.anims).name))
    model, notes = read_model(data / spec.model, anims)
    return model_character(model, source=f"{spec.package}/{spec.model}",
                           sha256=source_hash(data / spec.model), notes=notes, started=started)


def build(root, cache_dir, *, seed=0, limit=None, log=print):
    """Cache every character of `CHARACTERS` into cache_dir/cube; index entries (see
    `training.data.sources`). `seed` is unused: nothing here is random. Resumable: a character whose
    cache file (name from its model's sha256 and BUILDER_VERSION) exists is read back, not rebuilt."""
    root, cache_dir = Path(root), Path(cache_dir)
    entries = []
    for number, character_id in enumerate(list(CHARACTERS)[:limit], 1):
        spec = CHARACTERS[character_id]
        entry = {"id": character_id, "source": SOURCE, "generated": GENERATED, "licence": spec.licence,
                 "attribution": spec.attribution}
        model_path = root / spec.package / PACKAGE_DATA[spec.package] / spec.model
        if not model_path.is_file():
            entries.append(failed_entry(entry, f"{model_path} is missing: run fetch first"))
            log(f"[{number}] {character_id}: failed (model file missing)")
            continue
        sha256 = source_hash(model_path)
        cache_file = f"{SOURCE_FOLDER}/{character_id.split('/', 1)[1]}-{sha256[:16]}-v{BUILDER_VERSION}.npz"
        try:
            if (cache_dir / cache_file).is_file():
                character, state = load_character(cache_dir / cache_file), "cached"
            else:
                character = load_cube_character(root, character_id)
                state = "built"
                save_character(character, cache_dir / cache_file)
        except (ValueError, IQMFormatError, MD5FormatError) as error:
            entries.append(failed_entry(entry, str(error)))
            log(f"[{number}] {character_id}: failed: {error}")
            continue
        entries.append({
            **entry, "status": "ok", "cache_file": cache_file, "sha256": sha256, "family": spec.family,
            "humanoid": bool(character_labels(character).humanoid),
            **summary(character),
        })
        log(f"[{number}] {character_id}: {state} ({character.n_vertices} vertices, "
            f"{character.n_bones} bones, {character.n_frames} frames)")
    return entries
