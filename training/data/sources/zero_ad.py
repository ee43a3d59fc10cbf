"""0 A.D. units and animals (Debian package 0ad-data) as artist-rigged training characters. numpy only.

    python -m training.data.sources.zero_ad --cache out/characters --limit 5

What the package holds (`mods/public/public.zip`): meshes as PMD v4 binaries
(`art/meshes/**.dae.cached.pmd`, read by `training.data.pmd`), skeleton definitions
(`art/skeletons/*.xml`), actors (`art/actors/**.xml`) that put heads, helmets, shields, weapons and
capes on prop points of a body mesh, variant files (`art/variants/**.xml`) they include, and
animations (`art/animation/**.dae.cached.psa`).

A PMD holds neither bone names nor parents. Its bones are the bones of one `<standard_skeleton>`
in the depth-first order of its definition; which one is inferred from the bone count, and where
several skeletons have that count (49: horse or hippo; 27: the old horse or the lion...), from the
geometry: the hierarchy whose parent-to-child links are shortest over the mesh's rest bone positions.

A unit is assembled the way the game does it: each `<group>` of an actor (and of every prop actor,
recursively) picks one variant at random weighted by `frequency` (the seed draws it; a group whose
variants have no frequency takes its first), a variant's `file` is applied before its own content,
later groups override the mesh and the prop of an attach point (an empty actor removes it). A rigid
prop gets weight 1 on the bone of its prop point (a nested prop on the bone its parent prop hangs
from; a prop on the model's "root" point, which hangs from no bone, on the skeleton's root bone).
A skinned prop with the body's skeleton (capes, horse armour) keeps its own painted weights; a prop
mesh skinned on bones of its own (a bow and its string, a sling, a shield apron) is rigid at its
rest shape. A body mesh (under skeletal/) on another skeleton, a rider on a horse, is left out:
its rest pose stands upright through the horse, the game poses it.

Characters: id `0ad/<actor path without .xml>` (`@k` appended for the k-th further draw of its
variants), family `0ad/<body mesh>`. Each actor is drawn `DRAWS` times; draws that assemble to the
same (body, props) unit are built once; at most `PER_FAMILY` distinct units per body mesh, first
draws before further ones, in a seeded order. Only actors whose body is a skinned mesh under
`art/meshes/skeletal/` on a creature skeleton are characters (not carts, markers, shoals).

Axes: 0 A.D.'s model space is y-up and left-handed: measured on the files, toes point to -z, bones
named _L sit at +x, and triangles wind outward only once y and z are swapped back. The cache is
Blender's right-handed z-up facing -y: (x, y, z) -> (x, z, y), a reflection (each body's signed
volume is checked; a negative one flips its triangles, with a note).

Pose matrices: up to `ACTIONS` of the unit's animations (walk, run, attack, idle first),
`FRAMES_PER_ACTION` frames each, skinning matrix animated * rest^-1 of each bone, in the unit box.
"""

import argparse
import hashlib
import json
import re
import shutil
import subprocess
import time
import xml.etree.ElementTree as ET
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from training.data.character import (
    Character,
    derive_tails,
    load_character,
    save_character,
    signed_volume,
    transform_points,
    unit_box_matrix,
    weld_positions,
)
from training.data.pmd import NO_BONE, PMDError, read_pmd, read_psa, transform_matrices

SOURCE = "0ad"
LICENCE = "CC-BY-SA-3.0"
GENERATED = False
ATTRIBUTION = (
    "0 A.D. art by Wildfire Games (https://www.wildfiregames.com/), from the Debian package 0ad-data "
    "0.0.26-1; its copyright file (/usr/share/doc/0ad-data/copyright) says 'Files: * / Copyright: "
    "2010 Wildfire Games / License: CC-BY-SA-3.0', and art/LICENSE.txt in public.zip: 'The files in "
    "this directory are Copyright (C) 2009 Wildfire Games. These files are licensed under the "
    "Creative Commons Attribution-Share Alike 3.0 (CC-by-sa) license, available at "
    "http://creativecommons.org/licenses/by-sa/3.0/'. Characters here are assembled, converted and "
    "normalised from those files and are shared under the same licence."
)
SOURCE_FOLDER = "0ad"
# Bumped whenever what `build` writes changes, so stale cache files are rebuilt.
BUILD_VERSION = 4
PER_FAMILY = 16
DRAWS = 4
ACTIONS = 3
FRAMES_PER_ACTION = 4
_ACTION_PREFERENCE = ("walk", "run", "attack", "idle")
_PACKAGE = "0ad-data"
_ZIP_MEMBER = "usr/share/games/0ad/mods/public/public.zip"
_COPYRIGHT_MEMBER = "usr/share/doc/0ad-data/copyright"
_KEEP_FOLDERS = ("art/meshes/", "art/skeletons/", "art/actors/", "art/variants/", "art/animation/")
_KEEP_SUFFIXES = (".pmd", ".psa", ".xml", ".txt")
_MARKER = ".extracted"
# Skeletons of machines, props and vehicles (skeleton file names): a creature's mesh is matched to
# a creature skeleton first; bodies that only a machine skeleton fits (carts, markers) are no characters.
_MACHINE_SKELETONS = frozenset({
    "aspron.xml", "ballista.xml", "bow.xml", "celt_sail.xml", "chariot.xml", "chariot_rein.xml",
    "fishing_net.xml", "flare-marker-armature.xml", "floating_barrels.xml", "gastraphetes.xml",
    "gate.xml", "han_bow.xml", "han_forge_wheel.xml", "han_mangonel.xml", "han_nu.xml", "han_ram.xml",
    "han_shoushe.xml", "hele_lithobolos.xml", "horse_rein.xml", "lian_nu_crossbow.xml",
    "lithobolos_light.xml", "maur_ch.xml", "oxybeles.xml", "pers_ram.xml", "polybolos.xml",
    "ptol_polybolos.xml", "rome_bridge.xml", "rotary_mill_grinder.xml", "rowing_boat.xml",
    "scorpio.xml", "ship_one_row.xml", "ship_row.xml", "ship_sail.xml", "ship_three_row.xml",
    "ship_two_row.xml", "siege_onager.xml", "sling.xml", "target_marker.xml",
    "vehicle_four_wheel.xml", "vehicle_six_wheel.xml", "vehicle_two_wheel.xml",
})
# Flocks and shoals: several animals on one armature, not one character.
_GROUP_SKELETONS = frozenset({"fish_shoal.xml"})
# (x, y, z) left-handed y-up facing -z -> (x, z, y) right-handed z-up facing -y
_AXES = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 1]])


class ZeroADError(ValueError):
    """Bad or missing 0 A.D. data (the message says what is wrong and what to do)."""


# ---------------------------------------------------------------------------------------------- fetch

def fetch(downloads, log=print):
    """Get the 0ad-data package and extract the art it needs. Idempotent.

    downloads : Path; the .deb is looked for there and in `downloads/debs`, else fetched there with
    `apt-get download 0ad-data`. Extracts into `downloads/0ad/public` (art/meshes, skeletons,
    actors, variants, animation, plus the package's copyright file) and returns that folder.
    """
    downloads = Path(downloads)
    public = downloads / "0ad" / "public"
    if (public / _MARKER).is_file():
        log(f"0ad: {public} already extracted")
        return public
    debs = sorted(downloads.glob("0ad-data_*_all.deb")) + sorted(downloads.glob("debs/0ad-data_*_all.deb"))
    if not debs:
        downloads.mkdir(parents=True, exist_ok=True)
        log(f"0ad: apt-get download {_PACKAGE} into {downloads} (1.4 GB)")
        result = subprocess.run(["apt-get", "download", _PACKAGE], cwd=downloads, capture_output=True,
                                text=True)
        debs = sorted(downloads.glob("0ad-data_*_all.deb"))
        if result.returncode != 0 or not debs:
            raise ZeroADError(f"apt-get download {_PACKAGE} failed ({result.stderr.strip()[-300:]}); "
                              f"download 0ad-data_*_all.deb by hand into {downloads}")
    deb = debs[-1]
    unpacked = downloads / "0ad" / "deb"
    zip_path = unpacked / _ZIP_MEMBER
    if not zip_path.is_file():
        log(f"0ad: unpacking {deb.name} into {unpacked} (3.3 GB, a few minutes)")
        unpacked.mkdir(parents=True, exist_ok=True)
        _unpack_deb(deb, unpacked)
    if not zip_path.is_file():
        raise ZeroADError(f"{deb} holds no {_ZIP_MEMBER}; is it the 0ad-data package?")
    with zipfile.ZipFile(zip_path) as archive:
        members = [name for name in archive.namelist()
                   if name.startswith(_KEEP_FOLDERS) and name.endswith(_KEEP_SUFFIXES)]
        members.append("art/LICENSE.txt")
        log(f"0ad: extracting {len(members)} files of public.zip into {public}")
        archive.extractall(public, members)
    shutil.copyfile(unpacked / _COPYRIGHT_MEMBER, public / "copyright")
    (public / _MARKER).write_text(json.dumps({"deb": deb.name, "files": len(members)}))
    shutil.rmtree(unpacked)
    return public


def _unpack_deb(deb, target):
    if shutil.which("dpkg-deb"):
        subprocess.run(["dpkg-deb", "-x", str(deb), str(target)], check=True)
        return
    listing = subprocess.run(["ar", "t", str(deb)], capture_output=True, text=True, check=True).stdout.split()
    data = next((name for name in listing if name.startswith("data.tar")), None)
    if data is None:
        raise ZeroADError(f"{deb} has no data.tar member; is it a Debian package?")
    subprocess.run(f"ar p '{deb}' {data} | tar -x -C '{target}'", shell=True, check=True)


# ---------------------------------------------------------------------------------------- skeletons

@dataclass
class Skeleton:
    """One `<standard_skeleton>`: id, the file it is defined in, bone names (B,) and parents (B,)
    int64 in depth-first order of the definition (the order of a PMD's bones)."""

    id: str
    file: str
    bone_names: list
    parents: np.ndarray


def parse_skeletons(text, file=""):
    """Standard skeletons of one skeleton XML (`text`: str) -> list of `Skeleton`.

    Bone index = depth-first (pre-order) position in the `<standard_skeleton>` element.
    """
    try:
        root = ET.fromstring(text)
    except ET.ParseError as error:
        raise ZeroADError(f"skeleton file {file}: not valid XML ({error})") from None
    skeletons = []
    for element in root.iter("standard_skeleton"):
        names, parents = [], []
        stack = [(bone, -1) for bone in reversed(element.findall("bone"))]
        while stack:
            bone, parent = stack.pop()
            names.append(bone.get("name", f"bone_{len(names)}"))
            parents.append(parent)
            stack.extend((child, len(names) - 1) for child in reversed(bone.findall("bone")))
        skeletons.append(Skeleton(element.get("id", ""), file, names, np.array(parents, dtype=np.int64)))
    return skeletons


def load_skeletons(folder):
    """Every standard skeleton under `folder` (art/skeletons) -> list of `Skeleton`, sorted by file."""
    found = []
    for path in sorted(Path(folder).glob("*.xml")):
        found.extend(parse_skeletons(path.read_text(encoding="utf-8", errors="replace"), path.name))
    return found


def bone_axis(rest, parents):
    """How child bones sit along their parent's rest frame.

    rest : (B,4,4) float64 rest transforms; parents : (B,) int64.
    Returns (alignment, axis, sign): the local axis (0, 1, 2) along which child heads lie from their
    parent's head, its sign, and the mean |cos| between the offsets and that axis (1: every child
    exactly on it). A wrong hierarchy scatters children off any axis.
    """
    child = np.flatnonzero(parents >= 0)
    offsets = rest[child, :3, 3] - rest[parents[child], :3, 3]
    lengths = np.linalg.norm(offsets, axis=1)
    keep = lengths > 1e-6 * max(float(lengths.max(initial=0)), 1e-12)
    if not keep.any():
        return 0.0, 1, 1.0
    directions = offsets[keep] / lengths[keep, None]
    cosines = np.einsum("ij,ijk->ik", directions, rest[parents[child][keep], :3, :3])  # (c,3)
    alignment = np.abs(cosines).mean(axis=0)
    axis = int(np.argmax(alignment))
    return float(alignment[axis]), axis, 1.0 if cosines[:, axis].sum() >= 0 else -1.0


_GENERIC_TOKENS = frozenset({"animal", "armature", "skeleton", "blender", "fauna", "mesh", "new", "skeletal"})


def _name_tokens(text):
    return {t for t in re.split(r"[^a-z]+", text.lower()) if len(t) >= 3} - _GENERIC_TOKENS


def match_skeleton(model, skeletons, name=""):
    """The `Skeleton` of a skinned `Model`: one with its bone count, a creature's before a machine's.

    Among several, in turn: one whose file or id shares a word with the mesh `name` ("animal_boar"
    and boar.xml); one whose children lie clearly best (by more than 0.05) along their parent's rest
    axis (`bone_axis`); one whose parent-to-child links over the rest bone positions are shortest in
    total. None when none fits.
    """
    candidates = [s for s in skeletons if len(s.bone_names) == model.n_bones]
    creatures = [s for s in candidates if s.file not in _MACHINE_SKELETONS]
    candidates = creatures or candidates
    named = [s for s in candidates if _name_tokens(Path(name).name) & _name_tokens(f"{s.file} {s.id}")]
    candidates = named or candidates
    if len(candidates) <= 1:
        return candidates[0] if candidates else None
    rest = model.rest_matrices()
    alignment = np.array([bone_axis(rest, s.parents)[0] for s in candidates])
    candidates = [s for s, a in zip(candidates, alignment, strict=True) if a >= alignment.max() - 0.05]
    lengths = []
    for skeleton in candidates:
        child = np.flatnonzero(skeleton.parents >= 0)
        links = rest[child, :3, 3] - rest[skeleton.parents[child], :3, 3]
        lengths.append(float(np.linalg.norm(links, axis=1).sum()))
    return candidates[int(np.argmin(lengths))]


# ------------------------------------------------------------------------------------------- actors

@dataclass
class Unit:
    """A resolved actor: mesh (path under art/meshes without the .cached.pmd, or None), props
    [(attach point, `Unit`)] sorted by attach point, animations [(name, file)] and the actor path."""

    actor: str
    mesh: str = None
    props: list = field(default_factory=list)
    animations: list = field(default_factory=list)

    def signature(self):
        """JSON-compatible nested list naming the meshes: equal signatures assemble equal units."""
        return [self.mesh, [[point, prop.signature()] for point, prop in self.props]]


class ActorLibrary:
    """Reads actor and variant XML under `art` (art/actors, art/variants) and resolves actors."""

    def __init__(self, art):
        self.art = Path(art)
        self._xml = {}

    def _element(self, path):
        if path not in self._xml:
            if not path.is_file():
                self._xml[path] = None
            else:
                try:
                    self._xml[path] = ET.fromstring(path.read_bytes())
                except ET.ParseError:
                    self._xml[path] = None
        return self._xml[path]

    def actor_element(self, actor):
        """The `<actor>` element of an actor path (relative to art/actors), the highest quality level
        of a `<qualitylevels>` file; None when missing or unreadable."""
        element = self._element(self.art / "actors" / actor)
        if element is not None and element.tag == "qualitylevels":
            levels = element.findall("actor")
            best = levels[-1] if levels else None
            if best is not None and best.get("file"):
                return self.actor_element(best.get("file"))
            element = element.find("inline")
        return element

    def resolve(self, actor, rng, depth=0):
        """`Unit` of `actor` with variants drawn by `rng` (numpy Generator); None when unreadable."""
        element = self.actor_element(actor)
        if element is None or depth > 8:
            return None
        mesh, props, animations = None, {}, []
        for group in element.findall("group"):
            variants = group.findall("variant")
            if not variants:
                continue
            chosen = self._choose(variants, rng)
            for part in self._variant_parts(chosen):
                found = part.find("mesh")
                if found is not None and (found.text or "").strip():
                    mesh = found.text.strip()
                for prop in part.iter("prop"):
                    point, prop_actor = prop.get("attachpoint", ""), prop.get("actor", "")
                    if prop_actor:
                        props[point] = prop_actor
                    else:
                        props.pop(point, None)
                for animation in part.iter("animation"):
                    animations.append((animation.get("name", ""), animation.get("file", "")))
        resolved = []
        for point in sorted(props):
            child = self.resolve(props[point], rng, depth + 1)
            if child is not None:
                resolved.append((point, child))
        return Unit(actor, _mesh_key(mesh) if mesh else None, resolved, animations)

    def _variant_parts(self, variant, depth=0):
        """The variant's file (recursively) then the variant itself."""
        parts = []
        if variant.get("file") and depth < 8:
            included = self._element(self.art / "variants" / variant.get("file"))
            if included is not None:
                parts.extend(self._variant_parts(included, depth + 1))
        parts.append(variant)
        return parts

    def _choose(self, variants, rng):
        frequencies = []
        for variant in variants:
            value = variant.get("frequency")
            if value is None and variant.get("file"):
                included = self._element(self.art / "variants" / variant.get("file"))
                value = included.get("frequency") if included is not None else None
            try:
                frequencies.append(max(float(value), 0.0) if value is not None else 0.0)
            except ValueError:
                frequencies.append(0.0)
        frequencies = np.array(frequencies)
        if frequencies.sum() <= 0:
            return variants[0]
        return variants[int(rng.choice(len(variants), p=frequencies / frequencies.sum()))]


def _mesh_key(mesh):
    return mesh[:-4] if mesh.lower().endswith(".dae") else mesh


# ----------------------------------------------------------------------------------------- assembly

@dataclass
class _Part:
    name: str
    vertices: np.ndarray      # (k,3) game space
    faces: np.ndarray         # (f,3) local indices
    weights: np.ndarray       # (k,B) float64, rows may be zero (unweighted)
    rigid_bone: int


class _Models:
    """PMD and PSA files under `art`, read once."""

    def __init__(self, art):
        self.art = Path(art)
        self._models, self._animations = {}, {}

    def model(self, mesh):
        if mesh not in self._models:
            path = self.art / "meshes" / f"{mesh}.dae.cached.pmd"
            self._models[mesh] = read_pmd(path.read_bytes(), str(path)) if path.is_file() else None
        return self._models[mesh]

    def animation(self, file):
        if file not in self._animations:
            path = self.art / "animation" / f"{_mesh_key(file)}.dae.cached.psa"
            try:
                self._animations[file] = read_psa(path.read_bytes(), str(path)) if path.is_file() else None
            except PMDError:
                self._animations[file] = None
        return self._animations[file]


def _blend_weights(model, n_bones):
    """(n,B) float64 dense weights of a PMD's vertex blends; bone indices past B count as bone 0."""
    weights = np.zeros((len(model.positions), n_bones))
    rows = np.arange(len(model.positions))
    for slot in range(4):
        bones = model.blend_bones[:, slot].astype(np.int64)
        used = bones != NO_BONE
        np.add.at(weights, (rows[used], np.where(bones[used] < n_bones, bones[used], 0)),
                  model.blend_weights[used, slot])
    return weights


def assemble(unit, models, skeleton, notes):
    """Parts of a unit in game space: the skinned body, then its props depth-first.

    unit : `Unit`; models : `_Models`; skeleton : `Skeleton` of the body; notes : list that gets a
    line per prop left out. Returns (list of `_Part`, rest (B,4,4) float64 of the body).
    """
    body = models.model(unit.mesh)
    n_bones = body.n_bones
    rest = body.rest_matrices()
    parts = [_Part(f"body:{unit.mesh}", body.positions.astype(np.float64), body.faces,
                   _blend_weights(body, n_bones), -1)]
    root_bone = int(np.flatnonzero(skeleton.parents < 0)[0])

    def attach(owner, owner_model, world, owner_bone):
        for point, prop in owner.props:
            frame = owner_model.prop_point(point)
            if frame is None:
                notes.append(f"{prop.actor}: {owner.mesh} has no prop point {point!r}, left out")
                continue
            local = transform_matrices(frame.translation, frame.rotation)[0]
            if frame.bone != NO_BONE and frame.bone < n_bones and owner_model.n_bones == n_bones:
                transform, bone = rest[frame.bone] @ local, int(frame.bone)
            else:
                transform, bone = world @ local, owner_bone
            model = models.model(prop.mesh) if prop.mesh else None
            if model is None:
                missing = f"mesh {prop.mesh} is missing" if prop.mesh else "has no mesh"
                notes.append(f"{prop.actor}: {missing}, left out")
                continue
            name = f"{point}:{prop.mesh}"
            if model.n_bones and model.n_bones != n_bones and prop.mesh.startswith("skeletal/"):
                notes.append(f"{prop.actor}: skinned on another creature's skeleton ({model.n_bones} "
                             "bones), left out")
                continue
            if model.n_bones == n_bones:
                vertices = transform_points(transform, model.positions)
                parts.append(_Part(name, vertices, model.faces, _blend_weights(model, n_bones), -1))
            else:  # unskinned, or a prop mesh (bow, sling, shield apron) skinned on its own bones: rigid
                weights = np.zeros((len(model.positions), n_bones))
                weights[:, bone] = 1.0
                parts.append(_Part(name, transform_points(transform, model.positions), model.faces,
                                   weights, bone))
            attach(prop, model, transform, bone)

    attach(unit, body, np.eye(4), root_bone)
    return parts, rest


def _fill_unweighted(vertices, weights, part_ids):
    """Rows with no weight copy the nearest weighted vertex of the same part (else of any part)."""
    from scipy.spatial import cKDTree

    empty = weights.sum(axis=1) <= 0
    for part in np.unique(part_ids[empty]):
        rows = np.flatnonzero(empty & (part_ids == part))
        donors = np.flatnonzero(~empty & (part_ids == part))
        if not len(donors):
            donors = np.flatnonzero(~empty)
        if not len(donors):
            raise ZeroADError("no vertex of the unit has any skin weight")
        _, nearest = cKDTree(vertices[donors]).query(vertices[rows])
        weights[rows] = weights[donors[nearest]]
    return empty


def _pose_frames(unit, models, rest_game, n_bones):
    """Sampled frames: (K,B,4,4) game-space skinning matrices, (K,) action index, (K,) frame, names."""
    by_file = {}
    for name, file in unit.animations:
        if file and file not in by_file:
            by_file[file] = name.lower()

    def rank(item):
        file, name = item
        words = [i for i, word in enumerate(_ACTION_PREFERENCE) if word in name]
        return (words[0] if words else len(_ACTION_PREFERENCE)), file

    matrices, actions, frames, names = [], [], [], []
    inverse_rest = np.linalg.inv(rest_game)
    for file, _ in sorted(by_file.items(), key=rank):
        animation = models.animation(file)
        if animation is None or animation.translations.shape[1] != n_bones or not len(animation.translations):
            continue
        count = len(animation.translations)
        picks = np.unique(np.linspace(0, count - 1, FRAMES_PER_ACTION + 1)[:-1].round().astype(int))
        for frame in picks:
            matrices.append(animation.matrices(int(frame)) @ inverse_rest)
            actions.append(len(names))
            frames.append(float(frame))
        names.append(_mesh_key(file))
        if len(names) == ACTIONS:
            break
    if not matrices:
        return np.zeros((0, n_bones, 4, 4)), np.zeros(0, np.int64), np.zeros(0), []
    return np.stack(matrices), np.array(actions, np.int64), np.array(frames), names


def build_character(unit, models, skeleton, *, relative_path):
    """Assemble `unit` (`Unit` with a skinned body) into a `training.data.character.Character`."""
    started = time.perf_counter()
    notes = []
    parts, rest_game = assemble(unit, models, skeleton, notes)
    n_bones = len(skeleton.bone_names)
    vertices_game = np.vstack([p.vertices for p in parts])
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts])
    faces = np.vstack([p.faces + o for p, o in zip(parts, offsets[:-1], strict=True)]).astype(np.int64)
    part_ids = np.repeat(np.arange(len(parts)), [len(p.vertices) for p in parts]).astype(np.int64)
    weights = np.vstack([p.weights for p in parts])
    unweighted = _fill_unweighted(vertices_game, weights, part_ids)
    weights /= weights.sum(axis=1, keepdims=True)

    world = transform_points(_AXES, vertices_game)
    to_unit = unit_box_matrix(world)
    vertices = transform_points(to_unit, world)
    if signed_volume(vertices, faces[part_ids[faces[:, 0]] == 0]) < 0:
        notes.append("body encloses negative volume after the axis swap: all triangles flipped")
        faces = faces[:, ::-1].copy()

    to_cache = to_unit @ _AXES
    rest = to_cache @ rest_game
    heads = rest[:, :3, 3]
    size = float(np.ptp(vertices, axis=0).max())
    # the PMD stores no tails: the importer's guess is the rest frame's axis children lie along
    _, axis, sign = bone_axis(rest_game, skeleton.parents)
    direction = sign * rest[:, :3, axis] / np.linalg.norm(rest[:, :3, axis], axis=1, keepdims=True)
    tails_imported = heads + 0.05 * size * direction
    tails, derived = derive_tails(heads, tails_imported, skeleton.parents)
    pose_game, pose_action, pose_frame, action_names = _pose_frames(unit, models, rest_game, n_bones)
    inverse = np.linalg.inv(to_cache)
    pose = to_cache @ pose_game @ inverse if len(pose_game) else pose_game

    n_unweighted = int(unweighted.sum())
    if n_unweighted:
        notes.append(f"{n_unweighted} vertices had no weight (copied from the nearest weighted vertex)")
    rigid = np.array([p.rigid_bone for p in parts], dtype=np.int64)
    meta = {
        "source": SOURCE, "source_path": relative_path, "actor": unit.actor, "body_mesh": unit.mesh,
        "skeleton": f"{skeleton.file}:{skeleton.id}", "unit": unit.signature(),
        "build_version": BUILD_VERSION, "licence": LICENCE, "attribution": ATTRIBUTION,
        "n_vertices": int(len(vertices)), "n_bones": n_bones,
        "load_seconds": round(time.perf_counter() - started, 3), "notes": notes,
    }
    return Character(
        vertices=vertices, faces=faces, part_ids=part_ids, part_names=[p.name for p in parts],
        part_rigid_bone=rigid, weights=weights.astype(np.float32), unweighted=unweighted,
        bone_names=list(skeleton.bone_names), heads=heads, tails=tails, tails_imported=tails_imported,
        tail_derived=derived, parents=skeleton.parents.copy(), importer_deform=np.ones(n_bones, bool),
        carries_weight=(weights > 0).any(axis=0), pose_matrices=pose, pose_action=pose_action,
        pose_frame=pose_frame, action_names=action_names, world_to_unit=to_unit @ _AXES,
        weld_index=weld_positions(vertices), meta=meta,
    )


# -------------------------------------------------------------------------------------------- build

def select_units(root, seed, log=print):
    """The units to build, in build order: (list of (id, `Unit`, `Skeleton`), `_Models`).

    Every actor (outside art/actors/props) whose body is a skinned mesh under skeletal/ with a
    creature skeleton; `DRAWS` seeded draws of its variants (id `0ad/<actor>` for the first,
    `0ad/<actor>@<k>` for draw k); equal units once; at most `PER_FAMILY` per body mesh, first
    draws of all actors before second draws, in a seeded order.
    """
    art = Path(root) / "art"
    if not (art / "actors").is_dir():
        raise ZeroADError(f"{root} has no art/actors; pass the folder fetch() returned")
    skeletons = load_skeletons(art / "skeletons")
    library, models = ActorLibrary(art), _Models(art)
    families, skipped = {}, {}
    actors = sorted(p.relative_to(art / "actors").as_posix() for p in (art / "actors").rglob("*.xml"))
    for actor in actors:
        if actor.startswith("props/"):
            continue
        for draw in range(DRAWS):
            rng = np.random.default_rng([seed, draw, zlib.crc32(actor.encode())])
            unit = library.resolve(actor, rng)
            if unit is None or not unit.mesh or not unit.mesh.startswith("skeletal/"):
                break
            body = models.model(unit.mesh)
            if body is None or not body.n_bones:
                break
            skeleton = match_skeleton(body, skeletons, unit.mesh)
            if skeleton is None or skeleton.file in _MACHINE_SKELETONS | _GROUP_SKELETONS:
                skipped[unit.mesh] = skeleton.file if skeleton else f"no skeleton with {body.n_bones} bones"
                break
            identifier = f"{SOURCE}/{actor[:-4]}" + (f"@{draw}" if draw else "")
            families.setdefault(unit.mesh, []).append((draw, identifier, unit, skeleton))
    for mesh, why in sorted(skipped.items()):
        log(f"0ad: body {mesh} skipped ({why}: not one creature)")
    chosen = []
    for mesh in sorted(families):
        members = families[mesh]
        shuffle = np.random.default_rng([seed, zlib.crc32(mesh.encode())]).permutation(len(members))
        seen = set()
        for index in sorted(range(len(members)), key=lambda i: (members[i][0], shuffle[i])):
            _, identifier, unit, skeleton = members[index]
            key = json.dumps(unit.signature())
            if key in seen:
                continue
            seen.add(key)
            chosen.append((identifier, unit, skeleton))
            if len(seen) == PER_FAMILY:
                break
    n_actors = len({identifier.split("@")[0] for m in families.values() for _, identifier, _, _ in m})
    log(f"0ad: {n_actors} actors on {len(families)} skinned bodies -> {len(chosen)} distinct units "
        f"(at most {PER_FAMILY} per body, {DRAWS} draws per actor)")
    return chosen, models


def build(root, cache_dir, *, seed=0, limit=None, log=print):
    """Build the 0 A.D. characters of `root` (what `fetch` returned) into `cache_dir/0ad`.

    Returns index entries (see `training.data.sources`), one per selected unit, in build order.
    """
    from training.data.build import summary
    from training.data.seglabels import character_labels

    cache_dir = Path(cache_dir)
    chosen, models = select_units(root, seed, log)
    if limit is not None:
        chosen = chosen[:limit]
    entries = []
    for number, (identifier, unit, skeleton) in enumerate(chosen, 1):
        stem = identifier[len(SOURCE) + 1:]
        digest = hashlib.sha256(json.dumps([unit.signature(), skeleton.file, seed]).encode()).hexdigest()
        file_stem = stem.replace("/", "__").replace("@", "-draw")
        name = f"{SOURCE_FOLDER}/{file_stem}-{digest[:16]}-v{BUILD_VERSION}.npz"
        entry = {"id": identifier, "family": f"{SOURCE}/{unit.mesh}", "source": SOURCE,
                 "licence": LICENCE, "generated": GENERATED}
        started = time.perf_counter()
        try:
            if (cache_dir / name).is_file():
                character, state = load_character(cache_dir / name), "cached"
            else:
                path = f"art/actors/{unit.actor}"
                character, state = build_character(unit, models, skeleton, relative_path=path), "built"
                save_character(character, cache_dir / name)
            labels = character_labels(character)
            # humanoid: a body on the Biped skeleton; seglabels disagrees where a prop weighted to
            # a hand bone (a long spear, a bow) reaches the floor and turns that arm into a "leg"
            entry.update(status="ok", cache_file=name, humanoid=skeleton.id == "Biped",
                         seglabels_humanoid=bool(labels.humanoid), seglabels_reason=labels.reason,
                         skeleton=skeleton.id, **summary(character))
        except (PMDError, ZeroADError, ValueError, np.linalg.LinAlgError) as error:
            state = "failed"
            entry.update(status="failed", reason=f"{type(error).__name__}: {error}", cache_file=None,
                         humanoid=skeleton.id == "Biped")
        entries.append(entry)
        log(f"[{number}/{len(chosen)}] {entry['id']}: {state} ({time.perf_counter() - started:.2f} s)")
    return entries


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cache", required=True, help="character cache folder (writes <cache>/0ad/)")
    parser.add_argument("--downloads", default="out/sources", help="where the .deb is or goes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="build at most this many units")
    args = parser.parse_args(argv)

    def log(message):
        print(message, flush=True)

    started = time.perf_counter()
    root = fetch(Path(args.downloads), log)
    entries = build(root, Path(args.cache), seed=args.seed, limit=args.limit, log=log)
    index_path = Path(args.cache) / SOURCE_FOLDER / "index.json"
    index_path.parent.mkdir(parents=True, exist_ok=True)
    index_path.write_text(json.dumps(entries, indent=1, sort_keys=True))
    n_ok = sum(e["status"] == "ok" for e in entries)
    n_humanoid = sum(bool(e.get("humanoid")) for e in entries if e["status"] == "ok")
    log(f"0ad: {n_ok} of {len(entries)} units ok ({n_humanoid} humanoid, "
        f"{len({e['family'] for e in entries})} families) in {time.perf_counter() - started:.0f} s; "
        f"index {index_path}")


if __name__ == "__main__":
    main()
