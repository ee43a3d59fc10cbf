"""SuperTuxKart's skinned characters (Debian package supertuxkart-data) as training characters.

    python -m training.data.sources.supertuxkart --cache out/characters --limit 5

Interface: `training.data.sources` (fetch, build, index entries). `fetch` runs `apt-get download
supertuxkart-data` when no .deb is at hand and extracts the meshes, kart.xml files and the Debian
copyright file under `downloads/stk`. The package holds 59 skinned SP meshes (`training.data.spm`);
`character_files` keeps the drivers on their karts (each kart's kart.xml `model-file`), the mascots,
people and animals of the track library and the cutscene characters, and leaves out kart accessories
(headlights, carpet, tail, scarf, propeller: separate files the game hangs on the kart) and props
(flags, bomb, chest, parachute, swatters, rope, doors, engines, bubbles), listed in `NOT_CHARACTERS`.

From SP mesh to `training.data.character.Character`:

- geometry in Blender's z-up space (the reader undoes the exporter's y/z swap and winding reversal);
  one part per material (mesh buffers of one material merged), named after its first texture;
- bones: every joint of every armature in file order (a kart has the driver's armature and one for
  the kart body and steering wheel); heads and axes from the joints' world matrices at the file's
  bind frame, because that is the rest pose STK skins against: skinning matrix of frame t =
  world(t) @ world(bind)^-1 (STK replaces the file's inverse rest matrices by the bind frame's);
  tails by `derive_tails` from head + unit y axis x the median parent-child distance;
- weights: the four (joint, half-float weight) pairs of each vertex, rows renormalised;
- vertices with no weight (kart bodies, engines, exhausts modelled without a vertex group): STK
  leaves them where they are (its shader skips skinning for them), so they are given to the root
  bone that moves least over the sampled frames, and flagged in `unweighted`. Training does not read
  `unweighted` (the loss covers every vertex), so this is their ground truth. On the 12 characters
  with such vertices the chosen root never moves for 7 and moves at most 0.074 of the unit box for
  the others; copying the nearest weighted vertex instead (the bpy loader's rule) moves them up to
  1.37 (Puffy's kart pieces would follow an arm). docs/dataset/supertuxkart.md has the table;
- pose frames: for karts, kart.xml's named animation ranges (left, straight, right, start-winning,
  ...) are the actions, each sampled at `FRAMES_PER_ACTION` evenly spaced whole frames; other files
  have one action "animation" over the keyed range, sampled at `MIN_FRAMES` frames.

Licences: per file from the package's DEP-5 copyright file (`read_copyright`, last matching
paragraph wins, as DEP-5 says). A character is built only when its .spm file's licence is CC-BY,
CC-BY-SA, CC0 or public domain (`redistributable`); GPL-only art is kept out (index entry "failed"
with the reason): the weights a model learns from it would arguably be a derived work under the GPL,
which the project does not want to take on for its checkpoints. The .spm holds everything used
(textures are not read), so its licence and copyright are the character's.
"""

import argparse
import json
import re
import shutil
import subprocess
import time
import xml.etree.ElementTree as ElementTree
from pathlib import Path, PurePosixPath

import numpy as np

from training.data.build import summary, unique_names
from training.data.character import (
    derive_tails,
    load_character,
    save_character,
    source_hash,
    unit_box_character,
    y_axis_tails,
)
from training.data.seglabels import character_labels
from training.data.spm import read_spm

SOURCE = "stk"
SOURCE_FOLDER = "stk"
LICENCE = "CC-BY-SA-3.0"  # the main one; each character's own is in its index entry and meta
GENERATED = False
ATTRIBUTION = (
    "SuperTuxKart characters (c) the SuperTuxKart team and their artists, from the Debian package "
    "supertuxkart-data 1.4; each character's artists and licence (CC-BY-SA-3.0, CC-BY-SA-4.0, "
    "CC-BY-3.0, CC0) are in its index entry ('copyright', 'licence'), see docs/dataset/supertuxkart.md"
)
PACKAGE = "supertuxkart-data"
DATA_DIR = PurePosixPath("usr/share/games/supertuxkart/data")
COPYRIGHT_FILE = PurePosixPath("usr/share/doc/supertuxkart-data/copyright")
# Bumped whenever this module's output changes, so stale cache files are rebuilt.
BUILDER_VERSION = 1
FRAMES_PER_ACTION = 4
MIN_FRAMES = 16  # at least this many sampled frames in all (a single-action file gets 16)
MAX_ACTIONS = 16
ACCEPTED_LICENCES = re.compile(r"^(CC-BY(-SA)?(-\d\.\d)?|CC0(-1\.0)?|public-domain)$", re.IGNORECASE)

# Skinned files that are not characters, by path under the data folder (why in the value).
NOT_CHARACTERS = {
    "karts/emule/HeadLight_1.spm": "kart accessory (headlight)",
    "karts/emule/HeadLight_2.spm": "kart accessory (headlight)",
    "karts/gnu/Carpet.spm": "kart accessory (Gnu's flying carpet, hung on the kart)",
    "karts/kiki/kiki_tail.spm": "kart accessory (tail, hung on the kart)",
    "karts/konqi/konqi_scarf.spm": "kart accessory (scarf, hung on the kart)",
    "karts/xue/hc.propeller.spm": "kart accessory (propeller)",
    "library/stklib_butterfly_a/stklib_butterfly_a_main.spm": "16 vertices: two flapping quads",
    "library/stklib_mudpot_a/animated_bubble.spm": "prop (mud bubbles)",
    "library/stklib_prayerFlags_a/stklib_prayerFlags_a_main.spm": "prop (flags)",
    "library/stklib_steamLocomotive_a/stklib_steamengine_a.spm": "prop (steam engine)",
    "models/blue_flag.spm": "prop (flag)",
    "models/red_flag.spm": "prop (flag)",
    "models/bomb.spm": "prop (bomb)",
    "models/chest.spm": "prop (chest)",
    "models/parachute.spm": "prop (parachute)",
    "models/swatter.spm": "prop (swatter)",
    "models/swatter_anim.spm": "prop (swatter)",
    "models/swatter_nolok.spm": "prop (swatter)",
    "tracks/black_forest/stklib_steamengine.spm": "prop (steam engine)",
    "tracks/endcutscene/Rope.spm": "prop (rope)",
    "tracks/gplose/garage_door.spm": "prop (garage door, 12 vertices)",
}


# ---------------------------------------------------------------------------------------------------
# fetch


def fetch(downloads, log=print):
    """Find or `apt-get download` the supertuxkart-data .deb under `downloads` (or downloads/debs),
    extract its .spm files, kart.xml files and copyright file into downloads/stk. Idempotent: a marker
    file names the extracted .deb, and a second call with the same .deb extracts nothing.
    Returns downloads/stk (the folder `build` reads)."""
    downloads = Path(downloads)
    deb = _find_deb(downloads)
    if deb is None:
        target = downloads / "debs"
        target.mkdir(parents=True, exist_ok=True)
        log(f"downloading {PACKAGE} with apt-get into {target} (about 630 MB)")
        result = subprocess.run(["apt-get", "download", PACKAGE], cwd=target, capture_output=True, text=True)
        deb = _find_deb(downloads)
        if result.returncode != 0 or deb is None:
            raise RuntimeError(
                f"apt-get download {PACKAGE} failed ({result.returncode}): {result.stderr.strip()[-400:]}; "
                f"put {PACKAGE}_*.deb into {target} by hand and run again"
            )
    root = downloads / "stk"
    marker = root / ".extracted"
    stamp = f"{deb.name} {deb.stat().st_size}"
    if marker.is_file() and marker.read_text().strip() == stamp:
        log(f"{deb.name}: already extracted in {root}")
        return root
    if root.exists():
        shutil.rmtree(root)
    root.mkdir(parents=True)
    started = time.perf_counter()
    log(f"extracting meshes, kart.xml and copyright from {deb} into {root}")
    members = [f"./{DATA_DIR}/*.spm", f"./{DATA_DIR}/karts/*/kart.xml", f"./{COPYRIGHT_FILE}"]
    unpack = subprocess.Popen(["dpkg-deb", "--fsys-tarfile", str(deb)], stdout=subprocess.PIPE)
    tar = subprocess.run(["tar", "-x", "-C", str(root), "--wildcards", *members], stdin=unpack.stdout,
                         capture_output=True, text=True)
    unpack.stdout.close()
    if unpack.wait() != 0 or tar.returncode != 0:
        raise RuntimeError(f"extracting {deb} failed: {tar.stderr.strip()[-400:]}; is it a complete .deb?")
    marker.write_text(stamp + "\n")
    log(f"extracted in {time.perf_counter() - started:.1f} s")
    return root


def _find_deb(downloads):
    found = sorted(downloads.glob(f"{PACKAGE}_*.deb")) + sorted(downloads.glob(f"debs/{PACKAGE}_*.deb"))
    return found[-1] if found else None


# ---------------------------------------------------------------------------------------------------
# licences


def read_copyright(text):
    """Parse a DEP-5 (machine-readable debian/copyright) text.

    Returns a list of dicts {"files": [glob, ...], "copyright": str, "licence": str, "comment": str},
    one per Files paragraph, in file order. Continuation lines are joined with newlines; a License
    field keeps its first line only (the rest is the licence text).
    """
    paragraphs = []
    for block in re.split(r"\n[ \t]*\n", text.replace("\r\n", "\n")):
        fields, name = {}, None
        for line in block.split("\n"):
            if not line.strip() or line.startswith("#"):
                continue
            if line[0] in " \t":
                if name is None:
                    raise ValueError(f"copyright file: continuation line before any field: {line!r}")
                fields[name].append(line.strip())
                continue
            key, colon, value = line.partition(":")
            if not colon:
                raise ValueError(f"copyright file: line is neither 'Field: value' nor a continuation: "
                                 f"{line!r}")
            name = key.strip().lower()
            fields[name] = [value.strip()] if value.strip() else []
        if "files" not in fields:
            continue
        if "license" not in fields or not fields["license"]:
            raise ValueError(f"copyright file: Files paragraph {fields['files']} has no License")
        paragraphs.append({
            "files": " ".join(fields["files"]).split(),
            "copyright": "\n".join(line for line in fields.get("copyright", []) if line != "."),
            "licence": fields["license"][0],
            "comment": "\n".join(fields.get("comment", [])),
        })
    return paragraphs


def _glob_regex(pattern):
    """DEP-5 glob -> regex: `*` any characters ('/' too), `?` one character, backslash escapes."""
    out, i = [], 0
    while i < len(pattern):
        c = pattern[i]
        if c == "\\" and i + 1 < len(pattern):
            out.append(re.escape(pattern[i + 1]))
            i += 2
            continue
        out.append(".*" if c == "*" else "." if c == "?" else re.escape(c))
        i += 1
    return re.compile("".join(out) + r"\Z", re.DOTALL)


def licence_of(paragraphs, path):
    """The paragraph (dict of `read_copyright`) governing `path` ('data/karts/tux/tux.spm'): the last
    one with a matching Files glob. Raises ValueError when none matches."""
    found = None
    for paragraph in paragraphs:
        if any(_glob_regex(glob).match(path) for glob in paragraph["files"]):
            found = paragraph
    if found is None:
        raise ValueError(f"{path}: no Files paragraph of the copyright file matches it")
    return found


def redistributable(licence):
    """Whether a DEP-5 License expression allows use with attribution only: every 'and' term has an
    'or' alternative that is CC-BY, CC-BY-SA, CC0 or public domain."""
    terms = re.split(r"\s+and\s+", licence.strip(), flags=re.IGNORECASE)
    choices = [re.split(r"\s+or\s+", term, flags=re.IGNORECASE) for term in terms]
    return all(any(ACCEPTED_LICENCES.match(choice.strip()) for choice in term) for term in choices)


# ---------------------------------------------------------------------------------------------------
# which files


def skinned_files(data_dir):
    """Sorted paths (str, relative to data_dir) of every skinned SP mesh (type byte 1) under it."""
    data_dir = Path(data_dir)
    found = []
    for path in data_dir.rglob("*.spm"):
        with path.open("rb") as handle:
            head = handle.read(3)
        if len(head) == 3 and head[:2] == b"SP" and head[2] & 0x07 == 1:
            found.append(path.relative_to(data_dir).as_posix())
    return sorted(found)


def character_files(data_dir):
    """-> (characters, skipped): sorted relative paths of the skinned files that are characters, and
    {path: reason} of the others. In karts/ only each kart.xml's model-file is the character."""
    data_dir = Path(data_dir)
    characters, skipped = [], {}
    for relative in skinned_files(data_dir):
        parts = PurePosixPath(relative).parts
        if relative in NOT_CHARACTERS:
            skipped[relative] = NOT_CHARACTERS[relative]
        elif parts[0] == "karts" and _kart_model(data_dir / "karts" / parts[1]) != parts[-1]:
            skipped[relative] = "kart accessory (not the kart.xml model-file)"
        else:
            characters.append(relative)
    return characters, skipped


def _kart_model(kart_dir):
    kart_xml = Path(kart_dir) / "kart.xml"
    if not kart_xml.is_file():
        return None
    return ElementTree.parse(kart_xml).getroot().get("model-file")


def kart_actions(kart_xml):
    """[(name, first frame, last frame)] from kart.xml's <animations> (each range runs to the frame
    before the next one starts; the last one has last frame None: up to the file's last keyframe)."""
    node = ElementTree.parse(kart_xml).getroot().find("animations")
    if node is None:
        return []
    marks = sorted((int(value), name) for name, value in node.attrib.items() if value.strip().isdigit())
    return [(name, frame, marks[i + 1][0] - 1 if i + 1 < len(marks) else None)
            for i, (frame, name) in enumerate(marks)]


def character_id(relative_path):
    """'karts/tux/tux.spm' -> 'stk/tux/tux' (folder holding the file, file stem)."""
    path = PurePosixPath(relative_path)
    return f"{SOURCE}/{path.parent.name}/{path.stem}"


def family_key(relative_path, kart_names):
    """Family of a character file: its kart folder for karts/; for the library, tracks and models, the
    kart whose first name (tux, gnu, nolok, sara, konqi, kiki, wilber...) the folder or file name holds
    (cutscene and library versions of a driver are the same body), else its own folder. Karts sharing a
    first name (sara_the_racer, sara_the_wizard) share one family."""
    path = PurePosixPath(relative_path)
    if path.parts[0] == "karts":
        return f"{SOURCE}/{path.parts[1].split('_')[0].lower()}"
    text = f"{path.parent.name}/{path.stem}".lower()
    matches = sorted({k.split("_")[0].lower() for k in kart_names if k.split("_")[0].lower() in text})
    return f"{SOURCE}/{max(matches, key=len) if matches else path.parent.name}"


# ---------------------------------------------------------------------------------------------------
# one file -> Character


def load_spm_character(path, *, relative_path=None, actions=None, frames_per_action=FRAMES_PER_ACTION,
                       max_actions=MAX_ACTIONS, meta=None):
    """Read one skinned .spm into a `Character` (see module docstring).

    path : the .spm; relative_path : str stored in meta (default the file name); actions : list of
    (name, first, last or None) frame ranges (default one "animation" range over the keyed frames).
    Raises ValueError (`training.data.spm.SpmError`) for a file that is not a readable skinned mesh.
    """
    started = time.perf_counter()
    spm = read_spm(path)
    if not spm.skinned or not spm.armatures:
        raise ValueError(f"{path}: a static SP mesh (no armature): nothing to learn skinning from")
    notes = []
    # parts: one per material
    positions, triangles, part_ids, joints, raw_weights = [], [], [], [], []
    offset = 0
    materials = sorted({b.material for b in spm.buffers})
    part_of_material = {m: i for i, m in enumerate(materials)}
    for buffer in spm.buffers:
        positions.append(buffer.positions)
        triangles.append(buffer.triangles + offset)
        part_ids.append(np.full(len(buffer.positions), part_of_material[buffer.material], dtype=np.int64))
        joints.append(buffer.joints)
        raw_weights.append(buffer.weights)
        offset += len(buffer.positions)
    vertices = np.concatenate(positions)
    faces = np.concatenate(triangles).astype(np.int64)
    part_ids = np.concatenate(part_ids)
    joints, raw_weights = np.concatenate(joints), np.concatenate(raw_weights)
    part_names = unique_names([f"{m}:{spm.materials[m][0] or 'untextured'}" for m in materials])

    # bones: all joints of all armatures
    bone_names, parents, rest, importer_deform, used_to_bone = [], [], [], [], []
    for armature in spm.armatures:
        first = len(bone_names)
        bone_names += armature.names
        parents += [p + first if p >= 0 else -1 for p in armature.parents]
        rest.append(armature.world_matrices(spm.bind_frame))
        importer_deform += [j < armature.n_used for j in range(len(armature.names))]
        used_to_bone += [first + j for j in range(armature.n_used)]
    if len(set(bone_names)) < len(bone_names):
        notes.append("joint names repeat across armatures: repeats renamed .001, .002")
    bone_names = unique_names(bone_names)
    parents = np.array(parents, dtype=np.int64)
    rest = np.concatenate(rest)
    n_bones = len(bone_names)
    used_to_bone = np.array(used_to_bone, dtype=np.int64)

    weights = np.zeros((len(vertices), n_bones), dtype=np.float64)
    valid = (joints >= 0) & (raw_weights > 0)
    rows = np.nonzero(valid)[0]
    np.add.at(weights, (rows, used_to_bone[joints[valid]]), raw_weights[valid])
    had_weight = weights.sum(axis=1) > 0
    if not had_weight.any():
        raise ValueError(f"{path}: no vertex has a weight: nothing to learn skinning from")

    rest_inverse = _invert_rest(rest, (weights > 0).any(axis=0), path)
    frames, action_index, action_names = _sample_frames(spm, actions, frames_per_action, max_actions)
    skinning = np.stack([_skinning_all(spm, rest_inverse, frame) for frame in frames])
    root_bone = None
    if not had_weight.all():
        root_bone = _stillest_root(parents, skinning)
        weights[~had_weight, root_bone] = 1.0
        notes.append(f"{int((~had_weight).sum())} vertices without weight given to root bone "
                     f"{bone_names[root_bone]!r} (STK leaves them unskinned)")
    weights /= weights.sum(axis=1, keepdims=True)

    heads_world = rest[:, :3, 3].copy()
    tails_world = y_axis_tails(rest, parents, vertices)
    tails_derived, tail_derived = derive_tails(heads_world, tails_world, parents)

    if root_bone is not None:
        still = np.abs(skinning[:, root_bone] - np.eye(4)).max()
        if still > 1e-4:
            notes.append(f"root bone {bone_names[root_bone]!r} moves (max |M - I| {still:.3g}): the "
                         "unweighted vertices follow it here, STK keeps them still")
    meta = {
        **(meta or {}),
        "source": SOURCE,
        "builder_version": BUILDER_VERSION,
        "source_path": relative_path or Path(path).name,
        "sha256": source_hash(path),
        "bind_frame": int(spm.bind_frame),
        "armatures": [{"joints": len(a.names), "used": a.n_used, "keyframes": len(a.frame_numbers),
                       "first_frame": int(a.frame_numbers[0]), "last_frame": int(a.frame_numbers[-1])}
                      for a in spm.armatures],
        "n_unweighted": int((~had_weight).sum()),
        "unweighted_rule": "root bone that moves least over the animation" if root_bone is not None else None,
        "load_seconds": round(time.perf_counter() - started, 3),
        "notes": notes,
    }
    return unit_box_character(
        vertices=vertices,
        faces=faces,
        part_ids=part_ids,
        part_names=part_names,
        part_rigid_bone=np.full(len(part_names), -1, dtype=np.int64),
        weights=weights,
        unweighted=~had_weight,
        bone_names=bone_names,
        heads=heads_world,
        tails=tails_derived,
        tails_imported=tails_world,
        tail_derived=tail_derived,
        parents=parents,
        importer_deform=np.array(importer_deform, dtype=bool),
        pose_matrices=skinning,
        pose_action=action_index,
        pose_frame=frames,
        action_names=action_names,
        meta=meta,
    )


def _skinning_all(spm, rest_inverse, frame):
    """(B,4,4) world(frame) @ rest^-1 for every joint of every armature (Blender space)."""
    return np.concatenate([a.world_matrices(frame) for a in spm.armatures]) @ rest_inverse


def _invert_rest(rest, deform, path):
    """(B,4,4) inverses of the joints' bind-frame world matrices. A joint scaled to nothing at the bind
    frame (tracks/introcutscene2/Nolok_intro's unused 'Bulle') gets the pseudo-inverse: it moves no
    vertex. One that vertices use cannot be inverted, and STK could not either: ValueError."""
    singular = np.abs(np.linalg.det(rest[:, :3, :3])) < 1e-12
    if np.any(singular & deform):
        raise ValueError(f"{path}: joints {np.flatnonzero(singular & deform).tolist()} carry weight but are "
                         "scaled to nothing at the bind frame: their skinning is undefined")
    inverse = np.empty_like(rest)
    inverse[~singular] = np.linalg.inv(rest[~singular])
    inverse[singular] = np.linalg.pinv(rest[singular])
    return inverse


def _sample_frames(spm, actions, frames_per_action, max_actions):
    """-> (frames (K,) float64, action index (K,) int64, action names)."""
    first = min(int(a.frame_numbers[0]) for a in spm.armatures)
    last = max(int(a.frame_numbers[-1]) for a in spm.armatures)
    if not actions:
        actions = [("animation", first, last)]
    ranges = []
    for name, start, end in actions:
        end = last if end is None else min(end, last)
        start = max(start, first)
        if end >= start:
            ranges.append((name, start, end))
    if not ranges:
        ranges = [("animation", first, last)]
    if len(ranges) > max_actions:
        chosen = np.unique(np.linspace(0, len(ranges) - 1, max_actions).round().astype(int))
        ranges = [ranges[i] for i in chosen]
    frames, action_index = [], []
    for number, (_, start, end) in enumerate(ranges):
        count = max(frames_per_action, -(-MIN_FRAMES // len(ranges))) if end > start else 1
        for frame in np.unique(np.linspace(start, end, count).round()):
            frames.append(float(frame))
            action_index.append(number)
    return np.array(frames, dtype=np.float64), np.array(action_index, dtype=np.int64), [r[0] for r in ranges]


def _stillest_root(parents, skinning):
    """Index of the root bone whose skinning matrices (K,B,4,4) stay closest to the identity over the
    sampled frames (ties: the root with the most descendants, then the first)."""
    roots = np.flatnonzero(parents < 0)
    motion = np.abs(skinning[:, roots] - np.eye(4)).max(axis=(0, 2, 3))
    sizes = np.array([_subtree_size(parents, r) for r in roots])
    order = np.lexsort((np.arange(len(roots)), -sizes, np.round(motion, 6)))
    return int(roots[order[0]])


def _subtree_size(parents, bone):
    size, frontier = 0, [bone]
    while frontier:
        size += len(frontier)
        frontier = [b for b in range(len(parents)) if parents[b] in frontier]
    return size


# ---------------------------------------------------------------------------------------------------
# build


def build(root, cache_dir, *, seed=0, limit=None, log=print):
    """Cache every character file of the extracted package under `root` into cache_dir/stk and return
    index entries (see `training.data.sources`). `seed` is unused: nothing here is random. Resumable:
    a file whose cache file (named from its sha256 and BUILDER_VERSION) exists is read back."""
    root, cache_dir = Path(root), Path(cache_dir)
    data_dir = root / DATA_DIR
    copyright_path = root / COPYRIGHT_FILE
    if not data_dir.is_dir() or not copyright_path.is_file():
        raise ValueError(f"{root} does not hold an extracted {PACKAGE} ({DATA_DIR} and {COPYRIGHT_FILE}); "
                         "run fetch(downloads) first")
    paragraphs = read_copyright(copyright_path.read_text(encoding="utf-8"))
    characters, skipped = character_files(data_dir)
    for relative, reason in skipped.items():
        log(f"skipped {relative}: {reason}")
    kart_names = sorted(p.name for p in (data_dir / "karts").iterdir() if (p / "kart.xml").is_file())
    entries = []
    for number, relative in enumerate(characters[:limit], 1):
        paragraph = licence_of(paragraphs, f"data/{relative}")
        entry = {"id": character_id(relative), "source": SOURCE, "generated": GENERATED,
                 "licence": paragraph["licence"], "copyright": paragraph["copyright"],
                 "family": family_key(relative, kart_names), "source_path": relative}
        if not redistributable(paragraph["licence"]):
            reason = (f"licence {paragraph['licence']!r}: not CC-BY/CC-BY-SA/CC0/public domain, kept out "
                      "of what the project trains on and redistributes")
            entries.append({**entry, "status": "failed", "reason": reason, "cache_file": None,
                            "humanoid": False})
            log(f"[{number}] {relative}: excluded ({reason})")
            continue
        sha256 = source_hash(data_dir / relative)
        path = PurePosixPath(relative)
        cache_file = f"{SOURCE_FOLDER}/{path.parent.name}__{path.stem}-{sha256[:16]}-v{BUILDER_VERSION}.npz"
        started = time.perf_counter()
        try:
            if (cache_dir / cache_file).is_file():
                character, state = load_character(cache_dir / cache_file), "cached"
            else:
                kart_xml = data_dir / path.parent / "kart.xml"
                actions = kart_actions(kart_xml) if path.parts[0] == "karts" and kart_xml.is_file() else None
                character = load_spm_character(
                    data_dir / relative, relative_path=relative, actions=actions,
                    meta={"licence": paragraph["licence"], "copyright": paragraph["copyright"],
                          "package": PACKAGE},
                )
                save_character(character, cache_dir / cache_file)
                state = "built"
        except ValueError as error:
            entries.append({**entry, "status": "failed", "reason": str(error), "cache_file": None,
                            "humanoid": False})
            log(f"[{number}] {relative}: failed: {error}")
            continue
        labels = character_labels(character)
        entries.append({**entry, "status": "ok", "cache_file": cache_file, "sha256": sha256,
                        "humanoid": bool(labels.humanoid), "humanoid_reason": labels.reason,
                        **summary(character)})
        log(f"[{number}] {relative}: {state} in {time.perf_counter() - started:.2f} s "
            f"({character.n_vertices} vertices, {character.n_bones} bones, "
            f"{int(character.carries_weight.sum())} deform, {len(character.part_names)} parts, "
            f"{character.n_frames} frames, {int(character.unweighted.sum())} unweighted, "
            f"humanoid={labels.humanoid}: {labels.reason}; {paragraph['licence']})")
    return entries


def render(panels, path, columns=4, elevation=12, azimuth=-65):
    """Write a PNG of characters with matplotlib: panels = [(title, Character, frame index or None)],
    faces coloured by their first corner's dominant bone, the skeleton drawn on rest-pose panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    rows = -(-len(panels) // columns)
    figure = plt.figure(figsize=(3.2 * columns, 3.0 * rows))
    palette = plt.get_cmap("tab20")
    for number, (title, character, frame) in enumerate(panels):
        axes = figure.add_subplot(rows, columns, number + 1, projection="3d", proj_type="ortho")
        vertices = character.vertices if frame is None else character.posed_vertices(frame)
        corners = vertices[character.faces]
        normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        colours = palette(character.weights.argmax(axis=1)[character.faces[:, 0]] % 20)
        colours[:, :3] *= (0.35 + 0.65 * np.clip(normals @ np.array([0.4, -0.7, 0.6]), 0, 1))[:, None]
        axes.add_collection3d(Poly3DCollection(corners, facecolors=colours, edgecolors="none"))
        if frame is None:
            for bone in np.flatnonzero(character.carries_weight):
                axes.plot(*np.stack([character.heads[bone], character.tails[bone]]).T, color="k", lw=0.8)
        low, high = vertices.min(axis=0), vertices.max(axis=0)
        centre, half = (low + high) / 2, float((high - low).max()) / 2
        for setter, c in zip((axes.set_xlim, axes.set_ylim, axes.set_zlim), centre, strict=True):
            setter(c - half, c + half)
        axes.set_box_aspect((1, 1, 1), zoom=1.35)
        axes.view_init(elev=elevation, azim=azimuth)
        axes.set_axis_off()
        axes.set_title(title, fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True, help="character cache folder (characters: <cache>/stk)")
    parser.add_argument("--downloads", default="out/sources", help="where the .deb is or is downloaded to")
    parser.add_argument("--limit", type=int, default=None, help="build at most this many characters")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    def log(message):
        print(message, flush=True)

    started = time.perf_counter()
    root = fetch(args.downloads, log)
    entries = build(root, args.cache, seed=args.seed, limit=args.limit, log=log)
    index_path = Path(args.cache) / SOURCE_FOLDER / "index.json"
    index_path.parent.mkdir(parents=True, exist_ok=True)
    index_path.write_text(json.dumps(entries, indent=1, sort_keys=True))
    n_ok = sum(e["status"] == "ok" for e in entries)
    n_families = len({e["family"] for e in entries if e["status"] == "ok"})
    log(f"{n_ok} of {len(entries)} characters ok, {n_families} families, index {index_path} "
        f"({time.perf_counter() - started:.1f} s)")


if __name__ == "__main__":
    main()
