"""Dataset report: docs/DATASET.md (counts per character, which loaded, which failed and why, split,
segmentation status) and one picture per humanoid with its segmentation labels as colours.

    python -m training.data.report --cache /path/to/cache --docs docs

Reads only the cache (index.json and the .npz files) and training/split.json; no bpy.
"""

import argparse
import json
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from training.data.build import load_index
from training.data.character import load_character
from training.data.seglabels import SEGMENT_LABELS, character_labels, face_labels
from training.data.split import data_folder, load_split

# sources built by training.data.sources whose characters are summarised per source, not listed one by one
# (their own pages under docs/dataset/ describe them); the shared folder's files (.b3d included) are listed.
SOURCE_PAGES = {
    "anny": "dataset/anny.md", "anny_young": "dataset/anny.md", "0ad": "dataset/zero_ad.md",
    "stk": "dataset/supertuxkart.md",
}

# one colour per label of SEGMENT_LABELS (head, torso, upper arm, lower arm, hand, upper leg, lower leg, foot)
LABEL_COLOURS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4", "#f032e6", "#808000")


def welded_components(character):
    """Number of connected components of the welded mesh (identical positions merged)."""
    n = int(character.weld_index.max()) + 1
    faces = character.weld_index[character.faces]
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    return int(connected_components(graph, directed=False)[0])


def render_labels(character, labels, path, title):
    """Write a small PNG: front and side views of the triangles coloured by label (painter's order)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    colours = np.array(LABEL_COLOURS)[face_labels(labels.vertex_labels, character.faces)]
    figure, axes = plt.subplots(1, 2, figsize=(5.0, 3.2), dpi=72)
    lateral = _lateral_from_labels(character, labels)
    depth = np.cross([0.0, 0.0, 1.0], lateral)
    triangles = character.vertices[character.faces]  # (m,3,3)
    for axis, direction, name in ((axes[0], lateral, "front"), (axes[1], depth, "side")):
        towards_viewer = np.cross([0.0, 0.0, 1.0], direction)
        order = np.argsort(-(triangles.mean(axis=1) @ towards_viewer))  # far triangles first
        flat = np.stack([triangles @ direction, triangles[:, :, 2]], axis=2)[order]
        axis.add_collection(PolyCollection(flat, facecolors=colours[order], edgecolors="none"))
        axis.set_xlim(flat[:, :, 0].min(), flat[:, :, 0].max())
        axis.set_ylim(flat[:, :, 1].min(), flat[:, :, 1].max())
        axis.set_aspect("equal")
        axis.set_title(name, fontsize=8)
        axis.axis("off")
    handles = [plt.Line2D([], [], marker="s", linestyle="", color=c, markersize=5) for c in LABEL_COLOURS]
    figure.legend(handles, SEGMENT_LABELS, loc="lower center", ncol=4, fontsize=6, frameon=False)
    figure.suptitle(title, fontsize=8)
    figure.subplots_adjust(left=0.02, right=0.98, top=0.86, bottom=0.16, wspace=0.05)
    figure.savefig(path)
    plt.close(figure)


def _lateral_from_labels(character, labels):
    """Unit axis across the body, from the arms' spread (some files face +x, most -y)."""
    arms = np.isin(labels.vertex_labels, (2, 3, 4))
    points = character.vertices[arms] if arms.sum() > 10 else character.vertices
    spread = points[:, :2] - points[:, :2].mean(axis=0)
    _, _, right_vectors = np.linalg.svd(spread, full_matrices=False)
    return np.array([right_vectors[0, 0], right_vectors[0, 1], 0.0])


def build_report(cache_dir, docs_dir, split_path):
    """Write docs_dir/DATASET.md and docs_dir/dataset/*.png. Returns the number of pictures."""
    cache_dir, docs_dir = Path(cache_dir), Path(docs_dir)
    index = load_index(cache_dir)
    if not index:
        raise ValueError(f"{cache_dir} has no index.json; run python -m training.data.build first")
    verify_path = cache_dir / "verify.json"
    verified = json.loads(verify_path.read_text()) if verify_path.is_file() else {}
    split = load_split(split_path)
    subset_of = {path: name for name in ("train", "validation", "test") for path in split[name]}
    hard_surface = {cid for cid in split.get("hard_surface", []) if data_folder(cid) not in SOURCE_PAGES}
    pictures = docs_dir / "dataset"
    pictures.mkdir(parents=True, exist_ok=True)
    rows, failed, humanoids, notes, written = [], [], [], [], set()
    totals = {"vertices": 0, "welded": 0, "faces": 0, "frames": 0, "unweighted": 0, "bones": 0, "deform": 0,
              "multi_component": 0, "rigid_parts": 0, "animated": 0}
    world_sizes = []
    shared = {cid: entry for cid, entry in index.items() if data_folder(cid) not in SOURCE_PAGES}
    for relative_path, entry in sorted(shared.items()):
        if entry["status"] != "ok":
            failed.append((relative_path, entry.get("reason", "")))
            continue
        character = load_character(cache_dir / entry["cache_file"])
        labels = character_labels(character)
        components = welded_components(character)
        n_welded = int(character.weld_index.max()) + 1
        totals["vertices"] += character.n_vertices
        totals["welded"] += n_welded
        totals["faces"] += len(character.faces)
        totals["frames"] += character.n_frames
        totals["unweighted"] += int(character.unweighted.sum())
        totals["bones"] += character.n_bones
        totals["deform"] += int(character.carries_weight.sum())
        totals["multi_component"] += components > 1
        totals["rigid_parts"] += int((character.part_rigid_bone >= 0).sum())
        totals["animated"] += character.n_frames > 0
        world_sizes.append((character.meta["world_longest_side"], relative_path))
        notes += [f"`{relative_path}`: {note}" for note in character.meta["notes"]]
        kind = "hard-surface" if relative_path in hard_surface else "organic"
        segmentation = f"skipped: {labels.reason}"
        if labels.humanoid:
            picture = pictures / (Path(relative_path).stem.replace(" ", "_") + ".png")
            if picture.name in written:
                picture = pictures / (relative_path.replace("/", "__").rsplit(".", 1)[0] + ".png")
            written.add(picture.name)
            render_labels(character, labels, picture, relative_path)
            segmentation = f"[humanoid](dataset/{picture.name})"
            if labels.split_chains:
                segmentation += " (limbs split by length)"
            humanoids.append(relative_path)
        check = verified.get(relative_path, {})
        lbs_error = f"{check['max_error']:.0e}" if "max_error" in check else "-"
        rows.append(
            f"| `{relative_path}` | {subset_of.get(relative_path, '-')} | {kind} | {character.n_vertices} | "
            f"{n_welded} | {len(character.faces)} | {character.n_bones} | "
            f"{int(character.carries_weight.sum())} | {len(character.part_names)} "
            f"({int((character.part_rigid_bone >= 0).sum())} rigid) | {components} | "
            f"{len(character.action_names)} / {character.n_frames} | {lbs_error} | "
            f"{int(character.unweighted.sum())} | {segmentation} |"
        )
    checked = [v["max_error"] for v in verified.values() if "max_error" in v]
    world_sizes.sort()
    lines = [
        "# Dataset report",
        "",
        "Generated by `python -m training.data.report --cache CACHE --docs docs` from the character",
        "cache that `python -m training.data.build_all --cache CACHE` writes (every source: the shared",
        "folder through Blender's importers, `training/data/loader.py`, and the sources of",
        "`training/data/sources/`; schema: `training/data/character.py`) and the check",
        "`python -m training.data.verify --data DATA --cache CACHE`. Do not edit by hand.",
        "",
        "## Sources",
        "",
        "Every training source, with its licence (`training/split.json` under \"sources\" has the",
        "same counts). Ids begin with the source's name: the shared folder's relative paths,",
        "`anny/...`, `0ad/...`, `stk/...`. Vertices, bones and parts: min / median / max per source.",
        "",
        "| source | characters | in train / validation / test | generated | licence | vertices | bones "
        "| parts | humanoids | page |",
        "|---|---|---|---|---|---|---|---|---|---|",
        *source_rows(index, split),
        "",
        "## Licences and attribution",
        "",
        *attribution_lines(),
        "",
        "## Summary of the shared folder",
        "",
        f"- Character files: {len(shared)}; loaded: {len(rows)}; failed: {len(failed)}.",
        f"- Imported vertices in all: {totals['vertices']} ({totals['welded']} after welding identical "
        "positions: glTF and FBX imports split vertices at UV and normal seams); "
        f"triangles: {totals['faces']}.",
        f"- Multi-component after welding ('wild' already): {totals['multi_component']} of {len(rows)}; "
        f"rigid parts parented to bones: {totals['rigid_parts']}.",
        f"- Bones: {totals['bones']}, of which {totals['deform']} carry weight (the deform set; importers "
        "mark every bone as deform, IK and control bones included).",
        f"- Animated characters: {totals['animated']}; sampled frames: {totals['frames']} (up to 16 actions "
        "x 8 frames each).",
        f"- Vertices with no weight in the file: {totals['unweighted']} (their ground truth copies the "
        "nearest weighted vertex of the same part).",
        f"- Imported size (longest side, file units) from {world_sizes[0][0]:.3g} (`{world_sizes[0][1]}`) "
        f"to {world_sizes[-1][0]:.3g} (`{world_sizes[-1][1]}`); every character is stored in its unit box.",
        f"- Humanoids with segmentation labels: {len(humanoids)} (pictures in `docs/dataset/`).",
        f"- Split (by character, `training/split.json`): train {len(split['train'])}, "
        f"validation {len(split['validation'])}, test {len(split['test'])}.",
        f"- Hard-surface characters (report their metrics apart): {len(hard_surface)}: "
        + ", ".join(f"`{p}`" for p in sorted(hard_surface)) + ".",
    ]
    if checked:
        lines.append(
            f"- LBS check: on {len(checked)} animated characters (first, middle and last sampled frame), "
            "numpy LBS with the stored matrices matches Blender's evaluated deformation to "
            f"{max(checked):.1e} of the unit box at worst (weighted vertices)."
        )
    lines += [
        "",
        "Columns: verts = imported vertices (seams split, as users have them); welded = after merging",
        "identical positions; bones = all armature bones / deform = bones that carry weight; parts =",
        "mesh objects (rigid = parented to a bone, one-hot ground truth); comps = connected components",
        "after welding; actions / frames = sampled actions and frames; LBS err = largest vertex distance",
        "between numpy LBS and Blender's deformation (unit box); unw. = vertices with no weight in the file.",
        "",
        "## Failed",
        "",
        *([f"- `{path}`: {reason}" for path, reason in failed] or ["None."]),
        "",
        "## Loader notes",
        "",
        "- The bpy 5.0 FBX importer crashes on files holding a light (`CyclesLightSettings` lost",
        "  `cast_shadow`); the loader gives the settings class that property back before importing.",
        *([f"- {note}" for note in notes] or []),
        "",
        "## Characters",
        "",
        "| file | split | kind | verts | welded | tris | bones | deform | parts | comps | actions / frames "
        "| LBS err | unw. | segmentation |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        *rows,
        "",
        "## Segmentation labels",
        "",
        "Colours: " + ", ".join(f"{n} {c}" for n, c in zip(SEGMENT_LABELS, LABEL_COLOURS, strict=True)) + ".",
        "Rules: `training/data/seglabels.py` (module docstring). Rigid props (weapons, shields) take the",
        "label of the bone that holds them, as their skin weights do. Non-humanoids are skipped for",
        "segmentation with the reason shown in the table.",
        "",
    ]
    (docs_dir / "DATASET.md").write_text("\n".join(lines))
    return len(humanoids)


def source_rows(index, split):
    """One markdown row per source: counts per subset, licence and size ranges from the index entries."""
    subset_of = {cid: name for name in ("train", "validation", "test") for cid in split[name]}
    table = split.get("sources", {})
    humanoid = set(split.get("humanoid", []))
    by_source = {}
    for cid, entry in sorted(index.items()):
        if entry["status"] == "ok":
            by_source.setdefault(data_folder(cid), []).append((cid, entry))
    rows = []
    for name, members in sorted(by_source.items(), key=lambda item: -len(item[1])):
        counts = [sum(subset_of.get(cid) == subset for cid, _ in members)
                  for subset in ("train", "validation", "test")]

        def spread(key, members=members):
            values = np.array([entry[key] for _, entry in members if key in entry])
            return f"{values.min()} / {int(np.median(values))} / {values.max()}" if len(values) else "-"

        info = table.get(name, {})
        page = f"[{SOURCE_PAGES[name]}]({SOURCE_PAGES[name]})" if name in SOURCE_PAGES else "below"
        rows.append(
            f"| `{name}` | {len(members)} | {' / '.join(map(str, counts))} | "
            f"{'yes' if info.get('generated') else 'no'} | {info.get('licence', '-')} | "
            f"{spread('n_vertices')} | {spread('n_bones')} | {spread('n_parts')} | "
            f"{sum(cid in humanoid for cid, _ in members)} | {page} |"
        )
    return rows


def attribution_lines():
    """Markdown bullets: each source module's licence and whom to credit, then the shared folder's CC-BY
    files (from its MANIFEST.md). Whatever the project redistributes that is made from them (pictures,
    checkpoints trained on them) carries these credits."""
    import importlib

    from training.data.build_all import SOURCE_MODULES
    from training.data.split import manifest_licences

    lines = []
    for name in SOURCE_MODULES:
        source = importlib.import_module(f"training.data.sources.{name}")
        credit = source.ATTRIBUTION or "no attribution required"
        lines.append(f"- `{source.SOURCE}` ({source.LICENCE}): {credit}")
    by_licence = manifest_licences()
    credited = sorted(path for path, licence in by_licence.items() if licence.startswith("CC-BY"))
    if credited:
        lines.append("- Shared folder files under CC-BY (credits in `../shared/data/characters/MANIFEST.md` "
                     "and the README): " + ", ".join(f"`{p}`" for p in credited))
    return lines


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cache", required=True, help="character cache folder (index.json, .npz)")
    parser.add_argument("--docs", default="docs", help="docs folder to write DATASET.md and dataset/ into")
    parser.add_argument("--split", default=str(Path(__file__).resolve().parents[1] / "split.json"))
    args = parser.parse_args(argv)
    n_pictures = build_report(args.cache, args.docs, args.split)
    print(f"wrote {args.docs}/DATASET.md and {n_pictures} pictures")


if __name__ == "__main__":
    main()
