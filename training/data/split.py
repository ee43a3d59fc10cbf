"""The fixed train / validation / test split by character, written to training/split.json.

    python -m training.data.split --cache /path/to/cache --out training/split.json

Reasoning (also stored in the file): characters of one family never straddle two subsets, so the test
measures generalisation to new bodies, not memory of a body seen in another outfit. A family is the
characters of one source folder that share one rig (the same set of weight-carrying bone names):
Quaternius' eight "Animated Men" outfits of one body, the five Kenney mini characters, Alien and
Alien_Helmet, Snake and Snake_angry, the Pig / Pug / Sheep rig; KayKit's adventurers from two
repositories are merged into one family. Species of one pack with rigs of their own (Cow, Horse) are
families of their own. Families are drawn in a seeded order, separately for humanoid families and
for the others (so segmentation has humanoids in every subset), into test and validation until each
holds 15% of that stratum; families larger than half that share stay in training (holding out 5 or 8
near-copies would make a subset one body), and so do toy rigs with fewer than 5 deform bones
(Khronos SimpleSkin, RiggedSimple: too simple to measure anything). Characters that failed to load
are listed under "excluded" with the reason. Hard-surface characters (robots: rigid plates moved by bones that
geometry cannot reveal) are listed so metrics can be reported for organic and hard-surface
characters apart. Sources beyond the shared folder (training.data.sources) name their own families:
one rig of the generated humans (anny/<rig>), one 0 A.D. body mesh with all its props and variants,
one SuperTuxKart character. Once a split is committed it is frozen: its characters keep their subsets,
new characters of a known family join that family's subset, the test subset takes no new family (so
published test results stay comparable across sessions), generated characters only train, and new
families of artist-painted characters are drawn into validation by the rule above, source by source
(anny, 0ad, stk, minetest, the shared folder) and at most 8 characters per source and stratum (so no
new source dominates validation).
"""

import argparse
import json
from pathlib import Path, PurePosixPath

import numpy as np

from training.data.build import load_index
from training.data.character import load_character
from training.data.seglabels import character_labels

SPLIT_PATH = Path(__file__).resolve().parents[1] / "split.json"
SUBSETS = ("train", "validation", "test")
SEED = 4
HELD_OUT_FRACTION = 0.15
SHARED_SOURCE = "shared"  # the training source of the shared character folder's entries
MIN_HELD_OUT_BONES = 5
# characters of one new source drawn into validation, per stratum (humanoid or not), at most
NEW_VALIDATION_CAP = 8
# folders that hold the same characters, from different repositories
FAMILY_MERGES = {
    "kaykit/adventurers_1.0_Floindil": "kaykit/adventurers",
    "kaykit/adventurers_1.0_Knight_defold": "kaykit/adventurers",
}
# robots and mechs: hard-surface parts moved by bones. A character also counts when half its vertices
# or more are rigid parts.
HARD_SURFACE = (
    "godot_demo_projects/platformer/player_robot.glb",
    "quaternius_fbx/Animated_Robot_Oct_2018/Robot.fbx",
    "cube/redeclipse_drone",
    "cube/snoutx10k",
)


def family_of(relative_path, deform_bone_names):
    """Family key: (source folder after FAMILY_MERGES, sorted weight-carrying bone names)."""
    folder = str(PurePosixPath(relative_path).parent)
    if folder in FAMILY_MERGES:
        return FAMILY_MERGES[folder]
    return folder + ":" + ",".join(sorted(deform_bone_names))


def character_source(entry):
    """The training source of a character, from its character-cache index entry: the entry's "source"
    (every builder of `training.data.sources` sets it: "anny", "0ad", "stk", "minetest", "cube"), else
    "shared" (the shared character folder's entries carry none).

    The one meaning of a character's source in training: the split draws new families into validation
    source by source, an epoch's shares are per source (`training.dataset.stratum_shares`,
    ``--source-weights``), and the checkpoint's ``training_sources`` counts characters per source.
    """
    return str(entry.get("source") or SHARED_SOURCE)


def data_folder(character_id):
    """The top folder of a split id (`anny`, `0ad`, `kaykit`, `quaternius_glb`, `minetest_mobs`, ...): where
    the character's files come from, for the split's table of licences and the dataset report. A pack of the
    shared folder is a folder of its own here; its training source is "shared" (`character_source`)."""
    return PurePosixPath(character_id).parts[0]


def _entry_facts(cache_dir, character_id, entry):
    """(family, humanoid, hard_surface, toy) of one ok index entry; loads the character only when needed."""
    facts = {k: entry.get(k) for k in ("family", "humanoid", "hard_surface")}
    n_deform = entry.get("n_deform")
    if any(value is None for value in facts.values()) or n_deform is None:
        character = load_character(f"{cache_dir}/{entry['cache_file']}")
        if facts["family"] is None:
            deform_names = [character.bone_names[b] for b in character.deform_bones()]
            facts["family"] = family_of(character_id, deform_names)
        if facts["humanoid"] is None:
            facts["humanoid"] = character_labels(character).humanoid
        if facts["hard_surface"] is None:
            rigid_fraction = float(np.mean(character.part_rigid_bone[character.part_ids] >= 0))
            facts["hard_surface"] = character_id in HARD_SURFACE or rigid_fraction >= 0.5
        n_deform = int(character.carries_weight.sum())
    is_toy = n_deform < MIN_HELD_OUT_BONES
    return facts["family"], bool(facts["humanoid"]), bool(facts["hard_surface"]), is_toy


def _draw_held_out(families, humanoid_set, toys, rng, held_out_subsets, cap=None):
    """{family: subset}: families drawn in a seeded order, per stratum (humanoid or not), into the held-out
    subsets until each holds HELD_OUT_FRACTION of the stratum (at most `cap` characters when given); large
    families and toy rigs stay in train."""
    assignment = {}
    for stratum_is_humanoid in (True, False):
        stratum = sorted(
            f for f, members in families.items()
            if (sum(m in humanoid_set for m in members) * 2 > len(members)) == stratum_is_humanoid
        )
        target = HELD_OUT_FRACTION * sum(len(families[f]) for f in stratum)
        if cap is not None:
            target = min(target, cap)
        held = dict.fromkeys(held_out_subsets, 0)
        for family in [stratum[i] for i in rng.permutation(len(stratum))]:
            members = families[family]
            assignment[family] = "train"
            if len(members) <= target / 2 and not toys.intersection(members):
                for name in held_out_subsets:
                    if held[name] + len(members) <= target + 1:
                        assignment[family] = name
                        held[name] += len(members)
                        break
    return assignment


def make_split(cache_dir, seed=SEED, previous=None):
    """The split as a dict (see module docstring), from the cache index.

    `previous`, a split dict (the committed training/split.json), freezes what it already assigns: its
    characters keep their subsets, a new character joins the subset of its family, the test subset takes
    no new family (published results stay comparable), and new families of artist-painted characters are
    drawn into validation by the stratified rule while generated ones go to training. Without `previous`
    every family is drawn into test and validation.
    """
    index = load_index(cache_dir)
    if not index:
        raise ValueError(f"{cache_dir} has no index.json; run python -m training.data.build_all first")
    excluded = {cid: entry.get("reason", "") for cid, entry in index.items() if entry["status"] != "ok"}
    humanoid, hard_surface, toys, generated = [], [], set(), set()
    families = {}
    family_of_id = {}
    for cid, entry in sorted(index.items()):
        if entry["status"] != "ok":
            continue
        family, is_humanoid, is_hard, is_toy = _entry_facts(cache_dir, cid, entry)
        if is_humanoid:
            humanoid.append(cid)
        if is_hard:
            hard_surface.append(cid)
        if is_toy:
            toys.add(cid)
        if entry.get("generated"):
            generated.add(cid)
        families.setdefault(family, []).append(cid)
        family_of_id[cid] = family

    frozen = {}
    if previous is not None:
        for name in SUBSETS:
            for cid in previous.get(name, []):
                if cid in family_of_id:
                    frozen.setdefault(family_of_id[cid], name)
    rng = np.random.default_rng(seed)
    humanoid_set = set(humanoid)
    open_families = {f: m for f, m in families.items() if f not in frozen and not generated.intersection(m)}
    assignment = dict(frozen)
    if previous is None:
        assignment.update(_draw_held_out(open_families, humanoid_set, toys, rng, ("test", "validation")))
    else:  # per source, so one large new source does not make the validation set its own
        source_of_family = {f: character_source(index[m[0]]) for f, m in open_families.items()}
        for source in sorted(set(source_of_family.values())):
            mine = {f: m for f, m in open_families.items() if source_of_family[f] == source}
            assignment.update(_draw_held_out(mine, humanoid_set, toys, rng, ("validation",),
                                             cap=NEW_VALIDATION_CAP))
    subsets = {name: [] for name in SUBSETS}
    for family, members in families.items():
        subsets[assignment.get(family, "train")].extend(members)
    return {
        "seed": seed,
        "paths": "ids: the shared folder's relative paths (relative to --data), or '<source>/<name>' for the "
                 "sources of training.data.sources; index.json of the cache maps each to its file",
        "reasoning": " ".join(__doc__.split("Reasoning (also stored in the file): ")[1].split()),
        "sources": source_table(index),
        "train": sorted(subsets["train"]),
        "validation": sorted(subsets["validation"]),
        "test": sorted(subsets["test"]),
        "families": sorted(sorted(members) for members in families.values()),
        "humanoid": humanoid,
        "hard_surface": hard_surface,
        "generated": sorted(generated),
        "excluded": excluded,
    }


def source_table(index):
    """{data folder (`data_folder`): {"licence", "generated", "count"}} over the ok entries of a cache index.

    Licences come from the entries ("licence", several joined by ', ' when a folder mixes them), or, for
    the shared folder's files, from its MANIFEST.md.
    """
    manifest = manifest_licences()
    table = {}
    for cid, entry in sorted(index.items()):
        if entry["status"] != "ok":
            continue
        row = table.setdefault(data_folder(cid), {"licences": set(), "generated": False, "count": 0})
        licence = entry.get("licence") or manifest.get(cid, "see MANIFEST.md")
        row["licences"].add(licence)
        row["generated"] = row["generated"] or bool(entry.get("generated"))
        row["count"] += 1
    return {
        name: {"licence": ", ".join(sorted(row["licences"])), "generated": row["generated"],
               "count": row["count"]}
        for name, row in table.items()
    }


def manifest_licences(data_dir=None):
    """{relative path: SPDX-like licence} from the shared folder's MANIFEST.md table ({} when absent)."""
    from training.data.build import default_data_dir

    path = Path(data_dir or default_data_dir()) / "MANIFEST.md"
    if not path.is_file():
        return {}
    licences = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        cells = [cell.strip() for cell in line.split("|")]
        if len(cells) > 4 and cells[1].startswith("`") and cells[1].endswith("`"):
            licences[cells[1].strip("`")] = cells[3].split(" ")[0]
    return licences


def write_split(cache_dir, out, seed=SEED, previous=SPLIT_PATH):
    """Make the split (freezing `previous` when that file exists) and write it to `out`; returns it."""
    previous_split = load_split(previous) if previous and Path(previous).is_file() else None
    split = make_split(cache_dir, seed, previous=previous_split)
    with open(out, "w") as handle:
        json.dump(split, handle, indent=1)
        handle.write("\n")
    counts = {name: len(split[name]) for name in SUBSETS}
    print(f"wrote {out}: {counts}, {len(split['excluded'])} excluded, sources "
          + ", ".join(f"{k} {v['count']}" for k, v in split["sources"].items()))
    return split


def load_split(path):
    """training/split.json as a dict with lists under "train", "validation", "test"."""
    with open(path) as handle:
        split = json.load(handle)
    missing = [k for k in ("train", "validation", "test") if k not in split]
    if missing:
        raise ValueError(f"{path} lacks {missing}; regenerate it with python -m training.data.split")
    return split


def cache_files(cache_dir, subset, split_path=SPLIT_PATH):
    """Paths of the cached .npz files of one subset ("train", "validation" or "test"), in split order.

    Characters of the subset missing from the cache (not built, or failed) raise ValueError naming
    them, so a training run never silently trains on fewer characters than the split says.
    """
    if subset not in SUBSETS:
        raise ValueError(f"subset must be one of {SUBSETS}, got {subset!r}")
    index = load_index(cache_dir)
    paths, missing = [], []
    for relative_path in load_split(split_path)[subset]:
        entry = index.get(relative_path, {})
        if entry.get("status") == "ok" and (Path(cache_dir) / entry["cache_file"]).is_file():
            paths.append(Path(cache_dir) / entry["cache_file"])
        else:
            missing.append(relative_path)
    if missing:
        raise ValueError(
            f"{len(missing)} {subset} characters are not in the cache {cache_dir} (first: {missing[0]}); "
            "run python -m training.data.build --data DATA --cache CACHE"
        )
    return paths


def main(argv=None):
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--cache", required=True, help="character cache folder (index.json, .npz)")
    parser.add_argument("--out", required=True, help="where to write split.json")
    parser.add_argument("--seed", type=int, default=SEED)
    parser.add_argument("--previous", default=str(SPLIT_PATH),
                        help="split whose assignments are kept (default: the committed training/split.json); "
                             "'' draws every family afresh")
    args = parser.parse_args(argv)
    write_split(args.cache, args.out, args.seed, previous=args.previous or None)


if __name__ == "__main__":
    main()
