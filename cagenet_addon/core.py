"""Skin, Segment and Show Cage on Blender objects, with no UI: the operators and the batch call these.

Skin and Segment run in three steps, so the operators can compute off Blender's main thread:
`prepare_skin` / `prepare_segment` check the input and read the meshes and bones (main thread, bpy);
`.compute(progress)` runs the engine on those arrays (pure numpy: any thread, never bpy); `.write()` puts
the result into the scene (main thread). `skin` and `segment` run the three in a row.

Everything is read and written in the rest pose: every armature that moves the meshes (or that they are
skinned to) is switched to Rest Position for the reading and for the writing and switched back at once, so
the user's pose, action, frame and Pose Position are exactly as they were. Every check runs, and the engine
computes everything, before the first write to the scene, so a failure, or a progress callback that
raises (`Cancelled`), leaves the scene as it was. Problems the user must fix raise `CageSkinError` with a
message that says what is wrong and what to do; engine errors (bad geometry, no trained checkpoint, an
armature in another frame than its mesh) pass through unchanged. Segment does not fail on an armature it
cannot label from (not humanoid, no deform bones, in another frame): the network segments, with a warning.
"""

import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field

import bpy
import numpy as np

from . import scene_io

# Above this many vertices Skin still runs but warns that it will take a while on a laptop.
SLOW_VERTEX_COUNT = 200_000

# One colour per segmentation label, in SEGMENT_LABELS order (head, torso, upper arm, lower arm, hand,
# upper leg, lower leg, foot); distinct hues so neighbouring parts read apart.
SEGMENT_COLOURS = (
    (0.90, 0.30, 0.25),
    (0.25, 0.50, 0.90),
    (0.95, 0.75, 0.20),
    (0.40, 0.80, 0.35),
    (0.75, 0.40, 0.85),
    (0.20, 0.80, 0.80),
    (0.95, 0.55, 0.15),
    (0.55, 0.55, 0.55),
)

# What the status bar and the batch show for the stages the engine reports; the add-on's own stages
# ("reading meshes", ...) are shown as they are named.
ENGINE_STAGE_LABELS = {
    "validate": "checking the mesh",
    "cage": "building the cage",
    "operators": "cage operators",
    "features": "features",
    "network": "network",
    "mapping": "mapping to the mesh",
    "heat": "bone heat",
    "labels": "labelling the parts",
    "postprocess": "post-processing",
}


def stage_label(stage):
    """The words shown for a stage named by the engine's or the add-on's progress callback."""
    return ENGINE_STAGE_LABELS.get(stage, stage)


class CageSkinError(Exception):
    """Input the user must fix; the message says what is wrong and what to do."""


class Cancelled(Exception):
    """Raised from a progress callback to stop a run before it writes anything (the user pressed Esc)."""


@dataclass
class RunReport:
    """What one Skin / Segment / Show Cage run did.

    Attributes
    ----------
    objects : list of str
        Names of the mesh objects processed.
    n_vertices : int
    n_bones : int
        Bones skinned (0 for Segment and Show Cage).
    method : str
        The method the engine ran by: for Skin one of cagenet_engine.SKIN_METHODS, for Segment "armature"
        (labels from the humanoid armature) or "network"; "" for Show Cage.
    seconds : float
        Wall time of the whole run.
    stage_seconds : dict of str -> float
        Time spent in each stage the engine reported, plus the add-on's own reading and writing.
    warnings : list of str
        Things the user should know that did not stop the run.
    """

    objects: list = field(default_factory=list)
    n_vertices: int = 0
    n_bones: int = 0
    method: str = ""
    seconds: float = 0.0
    stage_seconds: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)


class _StageClock:
    """Times the stages named by the engine's progress callback and forwards them to `forward`."""

    def __init__(self, forward):
        self.forward = forward
        self.seconds = {}
        self._stage = None
        self._since = time.perf_counter()

    def __call__(self, stage, fraction):
        now = time.perf_counter()
        if stage != self._stage:
            if self._stage is not None:
                self.seconds[self._stage] = self.seconds.get(self._stage, 0.0) + now - self._since
            self._stage, self._since = stage, now
        if self.forward is not None:
            self.forward(stage, fraction)

    def close(self):
        self("done", 1.0)
        self.seconds.pop("done", None)


@contextmanager
def engine_warnings(report):
    """Collect the engine's warnings (an untrained checkpoint, say) into `report.warnings`."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield
    report.warnings.extend(dict.fromkeys(str(w.message) for w in caught))


def armature_meshes(armature):
    """Mesh objects the armature parents (at any depth) or deforms through an Armature modifier."""
    children = [o for o in armature.children_recursive if o.type == "MESH"]
    deformed = [
        o
        for o in bpy.data.objects
        if o.type == "MESH"
        and o not in children
        and any(m.type == "ARMATURE" and m.object == armature for m in o.modifiers)
    ]
    return children + deformed


def resolve_targets(active, selected, *, need_armature):
    """The armature and the meshes one click works on.

    The armature is the active object, or the one selected armature. The meshes are the selected mesh
    objects, or, when none is selected, the meshes the armature parents or deforms.

    Returns
    -------
    armature : bpy.types.Object or None (only when `need_armature` is False)
    meshes : list of bpy.types.Object, at least one
    """
    if active is not None and active.type == "ARMATURE":
        armature = active
    else:
        armatures = [o for o in selected if o.type == "ARMATURE"]
        if len(armatures) > 1:
            raise CageSkinError(
                f"{len(armatures)} armatures are selected ({', '.join(o.name for o in armatures)}): "
                "make the one to use the active object (click it last)"
            )
        armature = armatures[0] if armatures else None
    if armature is None and need_armature:
        raise CageSkinError(
            "No armature: select the character's mesh objects, then the armature last so it is the "
            "active object, and press Skin again"
        )
    meshes = [o for o in selected if o.type == "MESH" and not o.get(scene_io.CAGE_MARKER)]
    if not meshes and armature is not None:
        meshes = armature_meshes(armature)
    if not meshes:
        where = f" and armature '{armature.name}' parents or deforms no mesh" if armature else ""
        raise CageSkinError(f"No mesh: no mesh object is selected{where}; select the character's meshes")
    return armature, meshes


def check_writable(meshes):
    """Refuse meshes whose weights or materials cannot be written, before anything is computed."""
    linked = [o.name for o in meshes if o.library is not None or o.data.library is not None]
    if linked:
        raise CageSkinError(
            f"{', '.join(linked)}: linked from a library, so they cannot be changed here; make them local "
            "(Object > Relations > Make Local) or edit the library file"
        )
    users = {}
    for obj in meshes:
        users.setdefault(obj.data.name, []).append(obj.name)
    shared = [names for names in users.values() if len(names) > 1]
    if shared:
        listed = "; ".join(" and ".join(names) for names in shared)
        raise CageSkinError(
            f"{listed} share one mesh, so they would get one set of weights for different places; give each "
            "its own copy (Object > Relations > Make Single User > Object & Data) and run again"
        )


def check_meshes(meshes, report):
    """Refuse meshes the engine cannot take, warn about what is ignored; returns the meshes to use."""
    import cagenet_engine  # cheap: the limits live in its light mesh module

    usable = []
    for obj in meshes:
        if len(obj.data.vertices) == 0:
            report.warnings.append(f"'{obj.name}' has no vertices and was skipped")
            continue
        usable.append(obj)
        ignored = [m.name for m in obj.modifiers if m.type != "ARMATURE"]
        if ignored:
            report.warnings.append(
                f"'{obj.name}': modifiers {', '.join(ignored)} are ignored; the weights are computed on "
                "the base mesh, before modifiers"
            )
        if obj.data.shape_keys is not None:
            report.warnings.append(
                f"'{obj.name}' has shape keys: the weights are computed on the Basis shape"
            )
    if not usable:
        raise CageSkinError("No mesh with vertices is selected: select the character's meshes")
    n_vertices = sum(len(o.data.vertices) for o in usable)
    n_faces = sum(len(o.data.polygons) for o in usable)
    if n_vertices > cagenet_engine.MAX_VERTICES or n_faces > cagenet_engine.MAX_FACES:
        raise CageSkinError(
            f"The selection is too large: {n_vertices:,} vertices and {n_faces:,} faces, above the limit "
            f"of {cagenet_engine.MAX_VERTICES:,} vertices / {cagenet_engine.MAX_FACES:,} faces. Skin a "
            "decimated copy and transfer the weights (Data Transfer modifier), or skin fewer parts at once"
        )
    if n_vertices > SLOW_VERTEX_COUNT:
        report.warnings.append(f"{n_vertices:,} vertices: this can take several minutes")
    return usable


def segment_armature(armature, meshes):
    """The armature Segment labels `meshes` from, or None (the network segments them then).

    `armature` (the active or the one selected armature) when given; else the one armature the meshes
    are deformed by (Armature modifiers) or moved by (`posing_armatures`: parents at any depth, bone
    parents, constraint targets). Meshes that name several different armatures, or none, give None.

    Parameters
    ----------
    armature : bpy.types.Object of type ARMATURE or None
    meshes : list of bpy.types.Object of type MESH

    Returns
    -------
    bpy.types.Object of type ARMATURE or None
    """
    if armature is not None:
        return armature
    deforming = [
        m.object for o in meshes for m in o.modifiers if m.type == "ARMATURE" and m.object is not None
    ]
    named = list(dict.fromkeys([*deforming, *posing_armatures(meshes)]))
    return named[0] if len(named) == 1 else None


def posing_armatures(objects):
    """Armatures whose pose moves these objects: their parents at any depth and their constraints' targets.

    Returns
    -------
    list of bpy.types.Object of type ARMATURE, without repeats
    """
    found = {}
    for obj in objects:
        link = obj
        while link is not None:
            candidates = [link.parent, *(getattr(c, "target", None) for c in link.constraints)]
            for candidate in candidates:
                if candidate is not None and candidate.type == "ARMATURE":
                    found[candidate] = None
            link = link.parent
    return list(found)


@contextmanager
def rest_position(armatures):
    """Show `armatures` in their rest position while the block runs, then put Pose Position back.

    Only Pose Position is switched, and back: each bone's pose (matrix_basis), the action and the frame
    are never written, so once the block ends the scene shows exactly what it showed before. Inside it,
    `matrix_world` of objects parented to a bone (or constrained to one) is their rest-pose placement.
    """
    switched = []
    try:
        for data in dict.fromkeys(a.data for a in armatures):
            if data.pose_position == "REST":
                continue
            try:
                data.pose_position = "REST"
            except AttributeError as error:  # linked armature data cannot be changed
                raise CageSkinError(
                    f"Armature '{data.name}' is shown in a pose and cannot be switched to its rest position "
                    f"here ({error}); set its Pose Position to Rest Position in the file it comes from, or "
                    "make it local (Object > Relations > Make Local)"
                ) from None
            switched.append(data)
        if switched:
            bpy.context.view_layer.update()
        yield
    finally:
        for data in switched:
            data.pose_position = "POSE"
        if switched:
            bpy.context.view_layer.update()


def load_engine():
    """Import the engine and what its cage step imports on first use; call it on the main thread.

    The runs' `compute` may then go to a worker thread (`prepare_skin` and `prepare_segment` call this).

    Returns
    -------
    the `cagenet_engine` module
    """
    # pymeshlab is first imported inside the cage's decimation; first imported on a worker thread, it
    # corrupted the heap at interpreter exit in 2 of 8 runs (none of 12 when imported here first).
    import pymeshlab  # noqa: F401

    import cagenet_engine

    cagenet_engine.skin_weights  # noqa: B018  (the first access imports scipy, numba and the pipeline)
    return cagenet_engine


def without_bones(parents, keep):
    """Parent indices of the kept bones: a bone whose parent is left out takes its nearest kept ancestor.

    Parameters
    ----------
    parents : (B,) int64, -1 for a root
    keep : (B,) bool

    Returns
    -------
    (K,) int64 into the K kept bones, -1 for a root
    """
    new_index = np.full(len(parents), -1, dtype=np.int64)
    new_index[keep] = np.arange(int(np.count_nonzero(keep)))
    kept_parents = []
    for bone in np.flatnonzero(keep):
        ancestor = parents[bone]
        while ancestor >= 0 and not keep[ancestor]:
            ancestor = parents[ancestor]
        kept_parents.append(new_index[ancestor] if ancestor >= 0 else -1)
    return np.asarray(kept_parents, dtype=np.int64)


def kept_skeleton(names, heads, tails, parents, keep):
    """cagenet_engine.Skeleton of the bones `keep` (B,) bool marks, parents re-linked by `without_bones`."""
    import cagenet_engine

    kept_names = [n for n, k in zip(names, keep, strict=True) if k]
    return cagenet_engine.Skeleton(kept_names, heads[keep], tails[keep], without_bones(parents, keep))


def repaired_skeleton(names, heads, tails, parents, armature_name, report):
    """cagenet_engine.Skeleton of the bones read, its tails repaired where the importer made them up
    (`cagenet_engine.repair_tails`; glTF files store no tails), with a warning in `report` when they were.
    The armature itself is not changed."""
    import cagenet_engine

    skeleton, repaired = cagenet_engine.repair_tails(cagenet_engine.Skeleton(names, heads, tails, parents))
    if repaired:
        report.warnings.append(
            f"The bone tails of '{armature_name}' do not follow its bone chains (glTF files store no tails, "
            "and Blender's importer makes them up), so bone heat used tails pointing at each bone's child "
            "instead; the armature itself is unchanged"
        )
    return skeleton


def bones_outside_warning(names, deform_only):
    """The one warning naming the bones that lie outside the mesh and got no weight."""
    shown = ", ".join(f"'{name}'" for name in names[:8]) + (
        f" and {len(names) - 8} more" if len(names) > 8 else ""
    )
    silence = (
        "untick Deform on them (Bone Properties > Deform) to skin without this warning"
        if deform_only
        else "untick Deform on them and turn Deform Bones Only back on to skin without this warning"
    )
    return (
        f"{len(names)} bones lie outside the mesh, so Skin gave them no weight: {shown}. IK pole targets, "
        f"controls and helpers usually do; {silence}"
    )


def _check_unchanged(merged, what, armature=None):
    """Refuse to write when an object read at the start was deleted or changed while the engine ran."""
    if armature is not None:
        try:
            armature.name  # noqa: B018  (raises ReferenceError once the object is deleted)
        except ReferenceError:
            raise CageSkinError(
                f"The armature was deleted while {what} ran: nothing was written; run {what} again"
            ) from None
    for obj, (a, b) in zip(merged.objects, merged.vertex_ranges, strict=True):
        try:
            n_vertices = len(obj.data.vertices)
        except ReferenceError:
            n_vertices = None
        if n_vertices != b - a:
            raise CageSkinError(
                f"A mesh changed while {what} ran ({b - a:,} vertices when it started, "
                f"{'deleted' if n_vertices is None else f'{n_vertices:,}'} now): nothing was written; run "
                f"{what} again"
            )


def locked_bones(obj, names, settings):
    """(B,) bool: the bones whose vertex group on `obj` is locked and kept (Keep Locked Groups)."""
    return np.array(
        [
            settings.keep_locked and (g := obj.vertex_groups.get(name)) is not None and g.lock_weight
            for name in names
        ],
        dtype=bool,
    )


def object_weights_to_write(obj, names, weights, settings, fill=None):
    """The vertex groups to write on one object and their weights, honouring locks, mode and normalise.

    Parameters
    ----------
    names : list of B str, bone names
    weights : (n, B) float32, the engine's weights for this object's vertices
    fill : (n, B) float32, optional
        The engine's weights with the locked bones left out of the skeleton. With Normalise, a vertex
        whose weights are all on locked bones takes these for what its locked groups leave free (a
        head locked at 0.25 on "head" gets the other 0.75 from the neck), instead of keeping a sum
        below 1.

    Returns
    -------
    names_to_write : list of str
    weights_to_write : (n, len(names_to_write)) float32
    """
    locked = locked_bones(obj, names, settings)
    new = np.array(weights, dtype=np.float32)
    if settings.write_mode == "ADD" or locked.any():
        existing = scene_io.read_group_weights(obj, names)
        if settings.write_mode == "ADD":
            new += existing
        if settings.normalise:
            free = np.clip(1.0 - existing[:, locked].sum(axis=1), 0.0, 1.0)
            total = new[:, ~locked].sum(axis=1)
            if fill is not None:
                empty = np.flatnonzero((total <= 0) & (free > 0))
                unlocked = np.flatnonzero(~locked)
                new[np.ix_(empty, unlocked)] = np.asarray(fill, np.float32)[np.ix_(empty, unlocked)]
                total = new[:, ~locked].sum(axis=1)
            scale = np.divide(free, total, out=np.zeros_like(total), where=total > 0)
            new[:, ~locked] *= scale[:, None]
    keep = np.flatnonzero(~locked)
    return [names[j] for j in keep], np.ascontiguousarray(new[:, keep])


def _finish(run):
    """Close a run's clock and fill its report (objects, vertices, stage and total seconds); returns it."""
    run.clock.close()
    report = run.report
    report.objects = [o.name for o in run.merged.objects]
    report.n_vertices = len(run.merged.vertices)
    report.stage_seconds = run.clock.seconds
    report.seconds = time.perf_counter() - run.start
    return report


class SkinRun:
    """One Skin run between its three steps; made by `prepare_skin`.

    Attributes
    ----------
    armature : bpy.types.Object
    merged : scene_io.MergedMesh
        The meshes' rest-pose arrays (n vertices) and objects.
    names : list of B str
        The bones that get a vertex group.
    heads, tails : (B, 3) float64, rest pose, world space
    parents : (B,) int64
    weights : (n, B) float32 or None
        Set by `compute`; zero columns for bones that lie outside the mesh.
    report : RunReport
    """

    def __init__(self, armature, bones, meshes, settings, report, progress):
        self.armature, self.settings, self.report = armature, settings, report
        self.start = time.perf_counter()
        self.clock = _StageClock(progress)
        self.clock("reading meshes", 0.0)
        with rest_position([armature, *posing_armatures(meshes)]):
            self.merged = scene_io.merge_objects(meshes)
            self.names, self.heads, self.tails, self.parents = scene_io.armature_skeleton(armature, bones)
        # what the worker thread needs to fill what locked groups leave (bpy is read here, on the main thread)
        self.locked = [locked_bones(obj, self.names, settings) for obj in self.merged.objects]
        self.clock("loading engine", 0.0)
        load_engine()
        self.weights = None
        self.fill = None

    def compute(self, progress=None):
        """Run the engine on the arrays read (pure numpy: safe on a worker thread, touches no bpy data).

        Parameters
        ----------
        progress : callable(stage: str, fraction: float) or None; raising from it (`Cancelled`) stops here
        """
        import cagenet_engine

        self.clock.forward = progress
        self.clock("checking bones", 0.0)
        settings, merged = self.settings, self.merged
        self.fill = None
        skeleton = repaired_skeleton(
            self.names, self.heads, self.tails, self.parents, self.armature.name, self.report
        )
        self.tails = np.array(skeleton.tails)
        # Refuses an armature that is not in the mesh's frame; a few bones outside the mesh are dropped.
        outside = cagenet_engine.bones_outside_mesh(merged.vertices, skeleton)
        keep = ~outside
        if outside.any():
            self.report.warnings.append(
                bones_outside_warning(
                    [n for n, o in zip(self.names, outside, strict=True) if o], settings.deform_only
                )
            )
            skeleton = kept_skeleton(self.names, self.heads, self.tails, self.parents, keep)
        weights, info = self._engine_weights(skeleton, keep)
        self.weights = weights
        self.report.n_bones = skeleton.n_bones
        self.report.method = info["method"]
        # Vertices whose weights all went to locked bones take, for what the locks leave, the weights
        # of a second run without those bones (`object_weights_to_write`'s fill).
        locked = np.logical_or.reduce(self.locked) if self.locked else np.zeros(len(self.names), bool)
        if settings.normalise and (locked & keep).any() and (~locked & keep).any():
            stuck = np.concatenate(
                [weights[a:b][:, ~lock].sum(axis=1) <= 0 for lock, (a, b) in
                 zip(self.locked, merged.vertex_ranges, strict=True)]
            )
            if stuck.any():
                rest = keep & ~locked
                unlocked = kept_skeleton(self.names, self.heads, self.tails, self.parents, rest)
                self.fill, _ = self._engine_weights(unlocked, rest)

    def _engine_weights(self, skeleton, columns):
        """skin_weights of the merged mesh with the run's settings: ((n, len(names)) float32 weights, the
        bones `columns` filled and the others zero, info)."""
        import cagenet_engine

        settings, merged = self.settings, self.merged
        with engine_warnings(self.report):
            weights, info = cagenet_engine.skin_weights(
                merged.vertices,
                merged.faces,
                skeleton,
                part_ids=merged.part_ids,
                cage_faces=settings.cage_faces or None,
                eps=settings.eps,
                max_influences=settings.max_influences or None,
                prune_threshold=settings.prune_threshold,
                rigid_parts=settings.rigid_parts,
                progress=self.clock,
                checkpoint=settings.skin_checkpoint,
                method=settings.method,
                return_info=True,
            )
        weights = np.asarray(weights, dtype=np.float32)
        if weights.shape != (len(merged.vertices), skeleton.n_bones) or not np.isfinite(weights).all():
            raise RuntimeError(
                f"the engine returned weights of shape {weights.shape} (expected "
                f"{(len(merged.vertices), skeleton.n_bones)}) or non-finite values; nothing was written"
            )
        full = np.zeros((len(merged.vertices), len(self.names)), dtype=np.float32)
        full[:, columns] = weights
        return full, info

    def write(self, progress=None):
        """Write vertex groups, Armature modifier and parent on every mesh (main thread), in the rest pose.

        Returns
        -------
        RunReport
        """
        if self.weights is None:
            raise RuntimeError("SkinRun.write before compute: nothing was computed, nothing was written")
        _check_unchanged(self.merged, "Skin", self.armature)
        merged, armature, names = self.merged, self.armature, self.names
        self.clock.forward = progress
        self.clock("writing vertex groups", 0.0)
        with rest_position([armature, *posing_armatures(merged.objects)]):
            plans = [
                (
                    obj,
                    *object_weights_to_write(
                        obj, names, self.weights[a:b], self.settings,
                        fill=None if self.fill is None else self.fill[a:b],
                    ),
                )
                for obj, (a, b) in zip(merged.objects, merged.vertex_ranges, strict=True)
            ]
            for obj, group_names, group_weights in plans:
                scene_io.write_group_weights(obj, group_names, group_weights)
                conflicts = scene_io.conflicting_armature_modifiers(obj, armature, names)
                scene_io.ensure_armature_modifier(obj, armature, replace=conflicts)
                scene_io.parent_keep_transform(obj, armature)
        return _finish(self)


def prepare_skin(armature, meshes, settings, progress=None):
    """Check the input and read meshes and bones in the rest pose (main thread); nothing is written.

    Parameters
    ----------
    armature : bpy.types.Object of type ARMATURE, in any pose: its rest pose is used
    meshes : list of bpy.types.Object of type MESH
    settings : properties.SkinSettings
    progress : callable(stage: str, fraction: float) or None

    Returns
    -------
    SkinRun, ready for `compute`
    """
    report = RunReport()
    bones = scene_io.skinned_bones(armature, settings.deform_only)
    if not bones:
        kind = "deform bones (Bone properties > Deform)" if settings.deform_only else "bones"
        raise CageSkinError(f"Armature '{armature.name}' has no {kind}: enable Deform on the bones to skin")
    check_writable(meshes)
    meshes = check_meshes(meshes, report)
    names = [bone.name for bone in bones]
    for obj in meshes:
        conflicts = scene_io.conflicting_armature_modifiers(obj, armature, names)
        if conflicts:
            others = ", ".join(f"'{m.name}' ({m.object.name})" for m in conflicts)
            report.warnings.append(
                f"'{obj.name}' was also deformed by another armature through {others}, which shares bone "
                f"names with '{armature.name}' and would move it a second time with the new weights: it "
                f"now follows '{armature.name}' only"
            )
    return SkinRun(armature, bones, meshes, settings, report, progress)


def skin(armature, meshes, settings, progress=None):
    """Skin `meshes` to `armature`: vertex groups, Armature modifier and parent on every mesh.

    The rest pose is used whatever the armature shows; its pose, action, frame and Pose Position are left
    as they were. Bones lying outside the mesh (pole targets, say) get no weight and one warning.

    Parameters
    ----------
    armature : bpy.types.Object of type ARMATURE
    meshes : list of bpy.types.Object of type MESH
    settings : properties.SkinSettings
    progress : callable(stage: str, fraction: float) or None; raising from it cancels before any write

    Returns
    -------
    RunReport
    """
    run = prepare_skin(armature, meshes, settings, progress)
    run.compute(progress)
    return run.write(progress)


def armature_not_used(name, reason):
    """The warning of a Segment run that had an armature but segmented by the network, and why."""
    return f"Armature '{name}' not used, so the network segmented the meshes: {reason}"


class SegmentRun:
    """One Segment run between its three steps; made by `prepare_segment` (see SkinRun).

    Attributes
    ----------
    merged : scene_io.MergedMesh
    armature_name : str or None
        The armature whose rest-pose skeleton was read (the labels come from it when it is humanoid and in
        the meshes' frame); None: the network segments.
    bones : tuple (names: list of B str, heads: (B, 3) float64, tails: (B, 3) float64, parents: (B,)
        int64) or None
        That skeleton, world space, as scene_io.armature_skeleton reads it.
    logits : (n, L) float32 or None
        Per-vertex label logits (one-hot from the armature), set by `compute`.
    report : RunReport
    """

    def __init__(self, meshes, settings, report, progress, armature=None, bones=None):
        self.settings, self.report = settings, report
        self.start = time.perf_counter()
        self.clock = _StageClock(progress)
        self.clock("reading meshes", 0.0)
        self.armature_name = None if armature is None else armature.name
        self.bones = None
        with rest_position([*([] if armature is None else [armature]), *posing_armatures(meshes)]):
            self.merged = scene_io.merge_objects(meshes)
            if armature is not None:
                self.bones = scene_io.armature_skeleton(armature, bones)
        self.clock("loading engine", 0.0)
        load_engine()
        self.logits = None

    def compute(self, progress=None):
        """Run the engine on the arrays read (pure numpy: safe on a worker thread, touches no bpy data)."""
        import cagenet_engine

        self.clock.forward = progress
        merged = self.merged
        skeleton = self._skeleton() if self.bones is not None else None
        with engine_warnings(self.report):
            _, info = cagenet_engine.segment(
                merged.vertices,
                merged.faces,
                skeleton=skeleton,
                part_ids=merged.part_ids,
                cage_faces=self.settings.cage_faces or None,
                progress=self.clock,
                checkpoint=self.settings.seg_checkpoint,
                return_info=True,
            )
        self.report.method = info["method"]
        if info.get("armature"):
            self.report.warnings.append(armature_not_used(self.armature_name, info["armature"]))
        logits = np.asarray(info["vertex_logits"], dtype=np.float32)
        n_labels = len(cagenet_engine.SEGMENT_LABELS)
        if logits.shape != (len(merged.vertices), n_labels) or not np.isfinite(logits).all():
            raise RuntimeError(
                f"the engine returned vertex logits of shape {logits.shape} (expected "
                f"{(len(merged.vertices), n_labels)}) or non-finite values; nothing was written"
            )
        self.logits = logits

    def _skeleton(self):
        """The armature's skeleton without the bones outside the mesh (IK pole targets, controls, which
        could join the limb chains), or None with a warning when it is in another frame than the mesh."""
        import cagenet_engine

        self.clock("checking bones", 0.0)
        names, heads, tails, parents = self.bones
        try:
            skeleton = repaired_skeleton(names, heads, tails, parents, self.armature_name, self.report)
            tails = np.array(skeleton.tails)
            outside = cagenet_engine.bones_outside_mesh(self.merged.vertices, skeleton)
        except ValueError as error:
            self.report.warnings.append(armature_not_used(self.armature_name, str(error)))
            return None
        return kept_skeleton(names, heads, tails, parents, ~outside) if outside.any() else skeleton

    def write(self, progress=None):
        """One coloured material per label and the face attribute on every mesh (main thread).

        Returns
        -------
        RunReport
        """
        import cagenet_engine

        if self.logits is None:
            raise RuntimeError("SegmentRun.write before compute: nothing was computed, nothing was written")
        _check_unchanged(self.merged, "Segment")
        merged = self.merged
        self.clock.forward = progress
        self.clock("writing materials", 0.0)
        per_face = [
            scene_io.face_labels(obj, self.logits[a:b])
            for obj, (a, b) in zip(merged.objects, merged.vertex_ranges, strict=True)
        ]
        materials = [
            scene_io.segment_material(label, colour)
            for label, colour in zip(cagenet_engine.SEGMENT_LABELS, SEGMENT_COLOURS, strict=True)
        ]
        for obj, face_label in zip(merged.objects, per_face, strict=True):
            scene_io.assign_face_labels(obj, face_label, materials)
        return _finish(self)


def prepare_segment(meshes, settings, progress=None, armature=None):
    """Check the input and read the meshes (and the armature's skeleton) in the rest pose (main thread).

    Nothing is written. With settings.segment_by "ARMATURE" and an armature, its deform bones (all bones
    without settings.deform_only) are read as Skin reads them, and `compute` labels the meshes from them
    when the skeleton is humanoid; an armature without such bones is reported and the network segments.

    Parameters
    ----------
    meshes : list of bpy.types.Object of type MESH
    settings : properties.SkinSettings
    progress : callable(stage: str, fraction: float) or None
    armature : bpy.types.Object of type ARMATURE or None (`segment_armature` picks it for a click)

    Returns
    -------
    SegmentRun, ready for `compute`
    """
    report = RunReport()
    check_writable(meshes)
    meshes = check_meshes(meshes, report)
    bones = None
    if settings.segment_by != "ARMATURE":
        armature = None
    elif armature is not None:
        bones = scene_io.skinned_bones(armature, settings.deform_only)
        if not bones:
            kind = "deform bones (Bone properties > Deform)" if settings.deform_only else "bones"
            report.warnings.append(armature_not_used(armature.name, f"it has no {kind}"))
            armature = None
    return SegmentRun(meshes, settings, report, progress, armature, bones)


def segment(meshes, settings, progress=None, armature=None):
    """Label every face of `meshes` with a body part: one coloured material per label and a face attribute.

    The labels come from `armature` when settings.segment_by is "ARMATURE" and it is humanoid, else from
    the network (see `prepare_segment`). Meshes and bones are read in the rest pose.

    Returns
    -------
    RunReport
    """
    run = prepare_segment(meshes, settings, progress, armature)
    run.compute(progress)
    return run.write(progress)


def show_cage(scene, meshes, settings):
    """Build the cage of `meshes` (in the rest pose, as Skin reads them) and show it as a wireframe object.

    It is the cage Skin with method "network" runs on (Cage Faces and Cage Offset); "heat" uses none.

    Returns
    -------
    cage_object : bpy.types.Object
    cage : cagenet_engine.Cage
    report : RunReport
    """
    import cagenet_engine

    start = time.perf_counter()
    report = RunReport()
    meshes = check_meshes(meshes, report)
    with rest_position(posing_armatures(meshes)):
        merged = scene_io.merge_objects(meshes)
    # the cage Skin's network builds: the same budget, so what is shown is what the network sees
    cage_faces = settings.cage_faces or cagenet_engine.trained_cage_faces(settings.skin_checkpoint)
    cage = cagenet_engine.build_cage(
        merged.vertices, merged.faces, eps=settings.eps, target_faces=cage_faces, max_faces=2 * cage_faces
    )
    if not cage.encloses:
        report.warnings.append(
            f"the cage does not fully enclose the mesh (lowest winding number {cage.min_winding:.2f})"
        )
    cage_object = scene_io.replace_cage_object(
        scene,
        cage.vertices,
        cage.faces,
        {"eps": float(cage.eps), "encloses": bool(cage.encloses), "min_winding": float(cage.min_winding)},
    )
    report.objects = [o.name for o in merged.objects]
    report.n_vertices = len(merged.vertices)
    report.seconds = time.perf_counter() - start
    return cage_object, cage, report
