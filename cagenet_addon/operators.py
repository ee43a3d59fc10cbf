"""The operators behind the panel's buttons. Their ids are stable: studios script them.

`object.cagenet_skin`, `object.cagenet_segment`, `object.cagenet_show_cage` (and `object.cagenet_preview`
in preview.py). Each one checks its input, reports every problem with what to do about it, and returns
CANCELLED with the scene untouched on any failure.

Skin and Segment pressed in the UI (`invoke`) run modal: the meshes are read on the main thread, the
engine (pure numpy) computes on a worker thread while a timer drives the status bar, and the result is
written on the main thread when it is done. Esc cancels: the operator returns at once with the scene as
it was and says so in the status bar; the worker stops at the engine's next stage (its progress callback
raises `core.Cancelled`) and its result is dropped. Called from a script (`execute`), or in background
mode, they run synchronously on the calling thread.
"""

import threading
import traceback
from contextlib import contextmanager

import bpy

from . import core
from .properties import SKIN_METHODS, settings_from_context

# The name of each Skin method in the reports, as the panel shows it.
METHOD_NAMES = {identifier: name for identifier, name, _ in SKIN_METHODS}
# Seconds between two looks at the worker (status bar and progress updates).
TIMER_SECONDS = 0.1
# Events a running Skin or Segment lets through: looking around the viewport is harmless; every other
# event (clicks, keys, undo) waits, so the scene cannot change under the computation.
NAVIGATION_EVENTS = frozenset(
    {
        "MOUSEMOVE",
        "INBETWEEN_MOUSEMOVE",
        "MIDDLEMOUSE",
        "WHEELUPMOUSE",
        "WHEELDOWNMOUSE",
        "TRACKPADPAN",
        "TRACKPADZOOM",
        "MOUSEROTATE",
        "MOUSESMARTZOOM",
        "NDOF_MOTION",
    }
)


@contextmanager
def progress_reporter(context, title):
    """A progress callback for the engine that drives the status bar and the cursor progress.

    In background mode (no window) it does nothing visible.
    """
    window_manager = context.window_manager
    shown = context.window is not None
    workspace = context.workspace if shown else None
    if shown:
        window_manager.progress_begin(0, 100)

    def progress(stage, fraction):
        if shown:
            window_manager.progress_update(int(100 * min(max(fraction, 0.0), 1.0)))
            if workspace is not None:
                workspace.status_text_set(f"{title}: {core.stage_label(stage)} ({fraction:.0%})")

    try:
        yield progress
    finally:
        if shown:
            window_manager.progress_end()
            if workspace is not None:
                workspace.status_text_set(None)


def object_mode_refusal(context, title):
    """The report for a run started outside Object Mode, or None in Object Mode."""
    if context.mode == "OBJECT":
        return None
    return (
        f"{title} works in Object Mode: press Tab (or Ctrl+Tab) to leave "
        f"{context.mode.replace('_', ' ').title()} mode first"
    )


def report_cancelled(report, title):
    report({"INFO"}, f"{title} cancelled: nothing was changed")


def report_failure(report, title, error):
    """Turn an exception of a run into a report: a cancel as such, input problems plainly, the rest loudly."""
    if isinstance(error, core.Cancelled):
        report_cancelled(report, title)
        return
    if isinstance(error, core.CageSkinError | ValueError):
        report({"ERROR"}, f"{title}: {error}")
        return
    # anything else is a bug or an engine failure: say so, with the traceback in the system console
    traceback.print_exception(error)
    report(
        {"ERROR"},
        f"{title} failed, nothing was changed: {type(error).__name__}: {error} "
        "(the system console has the details)",
    )


def report_success(report, run_report, summary):
    for warning in run_report.warnings:
        report({"WARNING"}, warning)
    report({"INFO"}, summary)


def run_reported(operator, context, title, work):
    """Run `work(settings, progress) -> (RunReport, summary)` and turn its outcome into reports.

    Returns
    -------
    {'FINISHED'} or {'CANCELLED'}
    """
    refusal = object_mode_refusal(context, title)
    if refusal is not None:
        operator.report({"ERROR"}, refusal)
        return {"CANCELLED"}
    settings = settings_from_context(context)
    with progress_reporter(context, title) as progress:
        try:
            report, summary = work(settings, progress)
        except Exception as error:
            report_failure(operator.report, title, error)
            return {"CANCELLED"}
    report_success(operator.report, report, summary)
    return {"FINISHED"}


class EngineWorker:
    """The `compute` step of a prepared run on a worker thread, cancellable at the engine's next stage.

    Parameters
    ----------
    compute : callable(progress) -> None
        A prepared run's `compute` (core.SkinRun / core.SegmentRun): pure numpy, touches no bpy data.

    Attributes
    ----------
    stage : str, fraction : float
        The last stage the engine reported and the share of the work done then.
    error : BaseException or None
        What `compute` raised (core.Cancelled after `cancel`), once the thread has ended.
    """

    def __init__(self, compute):
        self._compute = compute
        self._cancel = threading.Event()
        self.stage, self.fraction = "starting", 0.0
        self.error = None
        self._thread = threading.Thread(target=self._work, name="Cage Skin engine", daemon=True)

    def start(self):
        self._thread.start()

    def cancel(self):
        """Ask the worker to stop: the engine's next progress call raises core.Cancelled."""
        self._cancel.set()

    @property
    def done(self):
        """True once the worker thread has ended (finished, failed or cancelled)."""
        return not self._thread.is_alive()

    def join(self, timeout=None):
        self._thread.join(timeout)

    def _progress(self, stage, fraction):
        if self._cancel.is_set():
            raise core.Cancelled(f"cancelled before {stage}")
        self.stage, self.fraction = stage, fraction

    def _work(self):
        try:
            self._compute(self._progress)
        except BaseException as error:  # handed to the main thread, which reports it
            self.error = error


class ModalRun:
    """What a Skin or Segment operator does while it runs modal in the UI, apart from Blender's calls.

    Parameters
    ----------
    title : str
        "Skin" or "Segment", for the status bar and the reports.
    prepared : core.SkinRun or core.SegmentRun
        Read on the main thread, not yet computed.
    summarise : callable(core.RunReport) -> str
        The INFO report of a finished run.
    report : callable(type: set of str, message: str)
        The operator's `report`.
    """

    def __init__(self, title, prepared, summarise, report):
        self.title, self.prepared, self.summarise, self.report = title, prepared, summarise, report
        self.worker = EngineWorker(prepared.compute)
        self._timer = None
        self._showing = False

    def start(self, context):
        """Start the worker and, with a window, a timer and the progress display."""
        self.worker.start()
        if context.window is not None:
            window_manager = context.window_manager
            self._timer = window_manager.event_timer_add(TIMER_SECONDS, window=context.window)
            window_manager.progress_begin(0, 100)
            self._showing = True
        self._show(context)

    def abandon(self, context):
        """Blender ends the run itself (a file is opened, the window closes): stop, write nothing."""
        self.worker.cancel()
        self._stop(context)

    def handle(self, context, event):
        """The modal step for one event.

        Returns
        -------
        {'RUNNING_MODAL'}, {'PASS_THROUGH'}, {'FINISHED'} or {'CANCELLED'}
        """
        if event.type == "ESC" and event.value == "PRESS":
            self.worker.cancel()
            self._stop(context)
            report_cancelled(self.report, self.title)
            return {"CANCELLED"}
        if event.type == "TIMER":
            if not self.worker.done:
                self._show(context)
                return {"RUNNING_MODAL"}
            self._stop(context)
            return self._finish()
        if event.type in NAVIGATION_EVENTS:
            return {"PASS_THROUGH"}
        return {"RUNNING_MODAL"}

    def _finish(self):
        if self.worker.error is not None:
            report_failure(self.report, self.title, self.worker.error)
            return {"CANCELLED"}
        try:
            run_report = self.prepared.write()
        except Exception as error:
            report_failure(self.report, self.title, error)
            return {"CANCELLED"}
        report_success(self.report, run_report, self.summarise(run_report))
        return {"FINISHED"}

    def _show(self, context):
        if not self._showing:
            return
        fraction = min(max(self.worker.fraction, 0.0), 1.0)
        context.window_manager.progress_update(int(100 * fraction))
        if context.workspace is not None:
            context.workspace.status_text_set(
                f"{self.title}: {core.stage_label(self.worker.stage)} ({fraction:.0%}) - Esc to cancel"
            )

    def _stop(self, context):
        window_manager = context.window_manager
        if self._timer is not None:
            window_manager.event_timer_remove(self._timer)
            self._timer = None
        if self._showing:
            self._showing = False
            window_manager.progress_end()
            if context.workspace is not None:
                context.workspace.status_text_set(None)


class EngineOperator:
    """Skin and Segment: `execute` runs synchronously (scripts, background mode), `invoke` runs modal.

    A subclass defines `title`, `prepare(context, settings) -> prepared run` and
    `summarise(prepared, report) -> str`.
    """

    def execute(self, context):
        def work(settings, progress):
            prepared = self.prepare(context, settings, progress)
            prepared.compute(progress)
            report = prepared.write(progress)
            return report, self.summarise(prepared, report)

        return run_reported(self, context, self.title, work)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        refusal = object_mode_refusal(context, self.title)
        if refusal is not None:
            self.report({"ERROR"}, refusal)
            return {"CANCELLED"}
        try:
            prepared = self.prepare(context, settings_from_context(context), None)
        except Exception as error:
            report_failure(self.report, self.title, error)
            return {"CANCELLED"}
        self._run = ModalRun(
            self.title, prepared, lambda report: self.summarise(prepared, report), self.report
        )
        self._run.start(context)
        context.window_manager.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        return self._run.handle(context, event)

    def cancel(self, context):
        self._run.abandon(context)


class CAGENET_OT_skin(EngineOperator, bpy.types.Operator):
    """Skin: vertex groups, Armature modifier and parent for every selected mesh."""

    bl_idname = "object.cagenet_skin"
    bl_label = "Skin"
    bl_description = (
        "Compute skinning weights for the selected meshes from the active armature, all parts together, "
        "by the chosen Method, and add the Armature modifier (Esc cancels)"
    )
    bl_options = {"REGISTER", "UNDO"}
    title = "Skin"

    def prepare(self, context, settings, progress):
        armature, meshes = core.resolve_targets(
            context.active_object, context.selected_objects, need_armature=True
        )
        return core.prepare_skin(armature, meshes, settings, progress)

    def summarise(self, prepared, report):
        return (
            f"Skinned {len(report.objects)} objects ({report.n_vertices:,} vertices) to "
            f"{report.n_bones} bones of '{prepared.armature.name}' by "
            f"{METHOD_NAMES[report.method]} in {report.seconds:.1f} s"
        )


class CAGENET_OT_segment(EngineOperator, bpy.types.Operator):
    """Segment: a body-part label on every face, from the character's armature or by the network.

    The armature is the active or the one selected armature, else the one the meshes are deformed by or
    parented to (`core.segment_armature`). With Segment By Armature (the default) and a humanoid armature
    the labels come from it: bone heat on the mesh, each bone labelled by its place in the skeleton, no
    network. Otherwise (no armature, not humanoid, in another frame than the meshes, or Segment By
    Network) the segmentation network runs on the cage. The meshes and bones are read in world space
    (object transforms applied; posed armatures in their rest pose), with world +Z as up, for the
    skeleton rules and for a network with positions among its inputs alike.
    """

    bl_idname = "object.cagenet_segment"
    bl_label = "Segment"
    bl_description = (
        "Label every face of the selected meshes with a body part: a coloured material per part and a "
        "'cagenet_segment' face attribute (Esc cancels). From the character's armature when it is "
        "humanoid (Segment By Armature), else by the network. Up is world +Z, object transforms applied: "
        "the character should stand along it, as Blender's importers leave it"
    )
    bl_options = {"REGISTER", "UNDO"}
    title = "Segment"

    def prepare(self, context, settings, progress):
        armature, meshes = core.resolve_targets(
            context.active_object, context.selected_objects, need_armature=False
        )
        armature = core.segment_armature(armature, meshes)
        return core.prepare_segment(meshes, settings, progress, armature=armature)

    def summarise(self, prepared, report):
        source = (
            f"from armature '{prepared.armature_name}'" if report.method == "armature" else "by the network"
        )
        return (
            f"Segmented {len(report.objects)} objects ({report.n_vertices:,} vertices) {source} "
            f"in {report.seconds:.1f} s"
        )


class CAGENET_OT_show_cage(bpy.types.Operator):
    """Show Cage: the cage of the selection as a wireframe object."""

    bl_idname = "object.cagenet_show_cage"
    bl_label = "Show Cage"
    bl_description = (
        "Show the cage that Segment by the network, and Skin with Method Network, run on, for the selected "
        "meshes, as a wireframe object"
    )
    bl_options = {"REGISTER", "UNDO"}

    def execute(self, context):
        def work(settings, progress):
            _, meshes = core.resolve_targets(
                context.active_object, context.selected_objects, need_armature=False
            )
            cage_object, cage, report = core.show_cage(context.scene, meshes, settings)
            summary = (
                f"Cage '{cage_object.name}': {len(cage.vertices):,} vertices, {len(cage.faces):,} faces, "
                f"offset {cage.eps:.4f}, {'encloses' if cage.encloses else 'does NOT enclose'} the mesh"
            )
            return report, summary

        return run_reported(self, context, "Show Cage", work)


CLASSES = (CAGENET_OT_skin, CAGENET_OT_segment, CAGENET_OT_show_cage)


def register():
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
