"""The evaluation's plumbing and its baselines on a two-bone tube whose answers are known.

Fast: a 90-vertex tube, one bpy scene per bone-heat call (~0.05 s) and one TetGen child process.
"""

import json

import numpy as np
import pytest

from cagenet_engine import Skeleton
from training import baselines, evaluate
from training.data import augment
from training.data.character import Character, save_character
from training.evaluation import measure, store, tables

RINGS, SEGMENTS = 11, 8


def closed_tube():
    """(V (90,3), F (176,3)): a closed, outward cylinder of radius 0.1 along z in [0, 1]."""
    z = np.linspace(0.0, 1.0, RINGS)
    angle = np.linspace(0.0, 2 * np.pi, SEGMENTS, endpoint=False)
    ring = np.stack([0.1 * np.cos(angle), 0.1 * np.sin(angle)], axis=1)
    V = np.concatenate(
        [
            np.column_stack([np.tile(ring, (RINGS, 1)), np.repeat(z, SEGMENTS)]),
            [[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
        ]
    )
    faces = []
    for r in range(RINGS - 1):
        for s in range(SEGMENTS):
            a, b = r * SEGMENTS + s, r * SEGMENTS + (s + 1) % SEGMENTS
            faces += [[a, b, b + SEGMENTS], [a, b + SEGMENTS, a + SEGMENTS]]
    bottom, top = len(V) - 2, len(V) - 1
    for s in range(SEGMENTS):
        a, b = s, (s + 1) % SEGMENTS
        faces.append([bottom, b, a])
        faces.append([top, (RINGS - 1) * SEGMENTS + a, (RINGS - 1) * SEGMENTS + b])
    return V, np.array(faces, dtype=np.int64)


def two_bones():
    return Skeleton(["lower", "upper"], [[0, 0, 0.05], [0, 0, 0.5]], [[0, 0, 0.5], [0, 0, 0.95]], [-1, 0])


def bend_frames():
    """(2,2,4,4): identity, then the upper bone turned 90 degrees about x at z = 0.5."""
    turn = np.eye(4)
    turn[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    pivot, back = np.eye(4), np.eye(4)
    pivot[2, 3], back[2, 3] = 0.5, -0.5
    frames = np.broadcast_to(np.eye(4), (2, 2, 4, 4)).copy()
    frames[1, 1] = pivot @ turn @ back
    return frames


def tube_weights(V):
    """(n,2) smooth ground truth: the upper bone's share rises from 0 to 1 across z = 0.5."""
    upper = 1.0 / (1.0 + np.exp(-(V[:, 2] - 0.5) / 0.05))
    return np.column_stack([1.0 - upper, upper])


def test_nearest_bone_is_one_hot_on_the_closest_segment():
    V, _ = closed_tube()
    result = baselines.nearest_bone_weights(V, two_bones())
    assert not result.failed
    np.testing.assert_array_equal(result.weights.sum(axis=1), 1.0)
    below, above = V[:, 2] < 0.45, V[:, 2] > 0.55
    assert (result.weights[below, 0] == 1).all() and (result.weights[above, 1] == 1).all()


def test_nearest_bone_honours_the_deform_mask_and_refuses_an_empty_one():
    V, _ = closed_tube()
    result = baselines.nearest_bone_weights(V, two_bones(), deform_mask=[False, True])
    assert (result.weights[:, 1] == 1).all()
    with pytest.raises(ValueError, match="deform_mask"):
        baselines.nearest_bone_weights(V, two_bones(), deform_mask=[False, False])


def test_automatic_weights_succeeds_on_a_closed_tube():
    pytest.importorskip("bpy")
    V, F = closed_tube()
    result = baselines.automatic_weights(V, F, two_bones())
    assert not result.failed and not result.info["warning"]
    np.testing.assert_allclose(result.weights.sum(axis=1), 1.0, atol=1e-6)
    # bone heat gives the ends to their own bone
    assert (result.weights[V[:, 2] < 0.2, 0] > 0.9).all() and (result.weights[V[:, 2] > 0.8, 1] > 0.9).all()


def tube_with_accessory():
    """The tube plus a small closed cube outside it (a buckle): the cube cannot see the bones."""
    V, F = closed_tube()
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float) * 0.02
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    cube_faces = np.array([t for a, b, c, d in quads for t in ([a, b, c], [a, c, d])]) + len(V)
    return np.concatenate([V, corners + [0.5, 0.0, 0.8]]), np.concatenate([F, cube_faces])


def test_automatic_weights_leaves_a_hidden_part_unweighted_without_a_warning():
    pytest.importorskip("bpy")
    V, F = tube_with_accessory()
    result = baselines.automatic_weights(V, F, two_bones())
    assert not result.failed and not result.messages
    unweighted = result.weights.sum(axis=1) == 0
    np.testing.assert_array_equal(unweighted, np.arange(len(V)) >= len(V) - 8)


def test_automatic_weights_reports_bone_heat_failure_on_a_soup_and_merging_recovers_it():
    pytest.importorskip("bpy")
    V, F = tube_with_accessory()
    welded = baselines.automatic_weights(V, F, two_bones())
    soup = augment.triangle_soup(augment.WildMesh.from_arrays(V, F))
    failed = baselines.automatic_weights(soup.vertices, soup.faces, two_bones())
    assert failed.failed and failed.info["warning"]
    assert any(baselines.BONE_HEAT_FAILURE in line for line in failed.messages)
    assert (failed.weights.sum(axis=1) == 0).all()  # FINISHED, but nothing weighted
    merged = baselines.automatic_weights(
        soup.vertices, soup.faces, two_bones(), merge_distance=baselines.BLENDER_MERGE_DISTANCE
    )
    assert not merged.failed and merged.info["welded_vertices"] == len(V)
    np.testing.assert_allclose(merged.weights, welded.weights[soup.source_vertex], atol=1e-6)


def test_bbw_on_a_closed_tube_and_its_failure_on_an_open_one():
    V, F = closed_tube()
    result = baselines.bbw_weights(V, F, two_bones(), timeout=60)
    assert not result.failed, result.messages
    np.testing.assert_allclose(result.weights.sum(axis=1), 1.0, atol=1e-9)
    assert (result.weights[V[:, 2] < 0.2, 0] > 0.8).all() and (result.weights[V[:, 2] > 0.8, 1] > 0.8).all()
    opened = baselines.bbw_weights(V, F[: -2 * SEGMENTS], two_bones(), timeout=60)  # caps removed
    assert opened.failed and opened.messages and (opened.weights == 0).all()


def test_weld_identical_positions_maps_a_soup_back_to_its_mesh():
    V, F = closed_tube()
    soup = augment.triangle_soup(augment.WildMesh.from_arrays(V, F))
    welded_V, welded_F, index = baselines.weld_identical_positions(soup.vertices, soup.faces)
    assert len(welded_V) == len(V) and len(welded_F) == len(F)
    np.testing.assert_array_equal(welded_V[index], soup.vertices)


def test_unweighted_vertices_stay_at_rest_in_the_lbs_distance():
    V, _ = closed_tube()
    target = tube_weights(V)
    frames = bend_frames()
    predicted = target.copy()
    top = V[:, 2] == 1.0
    predicted[top] = 0.0
    distances = measure.deformation_with_rest_for_unweighted(V, predicted, target, frames)
    pivot = np.array([0.0, 0.0, 0.5])
    turned = (frames[1, 1, :3, :3] @ (V[top] - pivot).T).T + pivot
    bent = target[top, 1:2] * turned + target[top, 0:1] * V[top]  # where the ground truth puts them
    expected_max = np.linalg.norm(bent - V[top], axis=1).max()
    assert distances["max_distance"] == pytest.approx(expected_max, rel=1e-9)
    assert distances["per_frame_max"][0] == 0.0


def test_score_of_the_ground_truth_is_perfect_and_of_nothing_is_the_worst():
    V, F = closed_tube()
    mesh = augment.WildMesh.from_arrays(V, F)
    target = tube_weights(V)
    perfect = measure.score_skinning(
        baselines.BaselineResult(target, 0.1, False), mesh, target, bend_frames()
    )
    assert perfect["l1"] == pytest.approx(0.0) and perfect["f1"] == pytest.approx(1.0)
    assert perfect["lbs_max"] == pytest.approx(0.0, abs=1e-12) and perfect["unweighted_fraction"] == 0.0
    empty = baselines.BaselineResult(np.zeros_like(target), 0.1, True, ["failed"])
    worst = measure.score_skinning(empty, mesh, target, bend_frames())
    assert worst["l1"] == pytest.approx(1.0) and worst["f1"] == 0.0 and worst["unweighted_fraction"] == 1.0
    assert worst["failed"] and worst["lbs_max"] > 0.3


@pytest.mark.parametrize("variant", measure.VARIANTS)
def test_variants_keep_the_correspondence(variant, tmp_path):
    character = tube_character()
    mesh = measure.make_variant(character, variant, measure.variant_rng("tube", variant, 0))
    gap = np.linalg.norm(mesh.vertices - character.vertices[mesh.source_vertex], axis=1)
    assert gap.max() < (0.02 if variant == "soup_jitter" else 1e-12)
    if variant != "clean":
        assert len(mesh.vertices) == 3 * len(character.faces)
    if variant == "soup_flipped":
        flipped = ~np.all(
            mesh.vertices[mesh.faces] == character.vertices[character.faces[mesh.source_face]], axis=(1, 2)
        )
        assert 0.3 < flipped.mean() < 0.7


def tube_character():
    V, F = closed_tube()
    skeleton = two_bones()
    frames = bend_frames()
    return Character(
        vertices=V,
        faces=F,
        part_ids=np.zeros(len(V), np.int64),
        part_names=["tube"],
        part_rigid_bone=np.array([-1]),
        weights=tube_weights(V).astype(np.float32),
        unweighted=np.zeros(len(V), bool),
        bone_names=list(skeleton.names),
        heads=skeleton.heads,
        tails=skeleton.tails,
        tails_imported=skeleton.tails,
        tail_derived=np.zeros(2, bool),
        parents=skeleton.parents,
        importer_deform=np.ones(2, bool),
        carries_weight=np.ones(2, bool),
        pose_matrices=frames,
        pose_action=np.zeros(2, np.int64),
        pose_frame=np.array([1.0, 2.0]),
        action_names=["bend"],
        world_to_unit=np.eye(4),
        weld_index=np.arange(len(V)),
        meta={},
    )


def test_the_command_line_measures_every_variant_and_writes_the_tables(tmp_path):
    cache = tmp_path / "cache"
    save_character(tube_character(), cache / "tube.npz")
    (cache / "index.json").write_text(
        json.dumps({"toys/tube.glb": {"status": "ok", "cache_file": "tube.npz"}})
    )
    split = tmp_path / "split.json"
    split.write_text(
        json.dumps(
            {"train": [], "validation": [], "test": ["toys/tube.glb"], "humanoid": [], "hard_surface": []}
        )
    )
    out = tmp_path / "out"
    arguments = [
        "--cache",
        str(cache),
        "--split",
        str(split),
        "--out",
        str(out),
        "--no-seg",
        "--methods",
        "nearest_bone",
    ]
    evaluate.main(arguments)
    rows = [json.loads(line) for line in (out / "skinning.jsonl").read_text().splitlines()]
    assert sorted(r["variant"] for r in rows) == sorted(measure.VARIANTS)
    assert all(r["method"] == "nearest_bone" and not r["failed"] for r in rows)
    tables = (out / "tables.md").read_text()
    assert "| Nearest bone | soup_jitter | 1 | 0 | 0 |" in tables
    stored = store.stored_weights(out, "toys__tube", "soup", ["nearest_bone", "bbw"])  # bbw was not run
    assert list(stored) == ["nearest_bone"] and stored["nearest_bone"].shape == (3 * 176, 2)
    assert store.stored_face_labels(out, "toys__tube") is None  # --no-seg
    evaluate.main(arguments)  # a rerun measures nothing again
    assert len((out / "skinning.jsonl").read_text().splitlines()) == len(measure.VARIANTS)


def test_tables_count_failures_and_compare_wild_with_clean():
    def row(method, variant, l1, failed=False):
        return {
            "character": "a/x.glb",
            "variant": variant,
            "method": method,
            "l1": l1,
            "precision": 0.5,
            "recall": 0.5,
            "f1": 0.5,
            "lbs_mean": 0.01,
            "lbs_max": 0.1,
            "unweighted_fraction": 0.0,
            "seconds": 1.0,
            "failed": failed,
            "n_vertices": 10,
            "n_bones": 2,
            "n_frames": 1,
            "hard_surface": False,
        }

    rows = [
        row("ours", "clean", 0.2),
        row("ours", "soup", 0.22),
        row("bone_heat", "clean", 0.5),
        row("bone_heat", "soup", 1.0, failed=True),
    ]
    text = tables.skinning_tables(rows, {"bbw": "not installed"})
    assert "| Automatic Weights, as given | soup | 1 | 1 | 0 | 1.000 |" in text
    assert "| Cage Skin (ours) | 0.200 | 0.220 (+10.0%; worst +0.020) |" in text
    assert "BBW (libigl + TetGen): not run (not installed)." in text


def test_the_network_runs_through_the_public_api_and_is_skipped_without_a_checkpoint(tmp_path):
    torch = pytest.importorskip("torch")
    from cagenet_engine.pipeline import UntrainedCheckpointWarning
    from training import model

    V, F = closed_tube()
    mesh = augment.WildMesh.from_arrays(V, F)
    options = {"skin_checkpoint": tmp_path / "missing", "skin_options": {}, "bbw_timeout": 1}
    with pytest.raises(measure.MethodUnavailable, match="does not exist"):
        measure.run_skin_method("network", mesh, two_bones(), options)
    heat = measure.run_skin_method("ours", mesh, two_bones(), options)  # bone heat needs no checkpoint
    assert not heat.failed and heat.weights.shape == (len(V), 2)
    torch.manual_seed(0)
    label = {"training": {"untrained": True, "note": "test only: plumbing, not skinning"}}
    model.export_checkpoint(model.SkinNet(k=8), tmp_path / "skin", label)
    options.update(skin_checkpoint=tmp_path / "skin", skin_options={"cage_faces": 500})
    with pytest.warns(UntrainedCheckpointWarning):
        result = measure.run_skin_method("network", mesh, two_bones(), options)
    assert not result.failed and result.weights.shape == (len(V), 2) and result.seconds > 0
    np.testing.assert_allclose(result.weights.sum(axis=1), 1.0, atol=1e-5)


def test_add_on_clean_up_and_the_no_cage_baseline_run_as_methods(tmp_path, monkeypatch):
    pytest.importorskip("torch")
    import cagenet_engine
    from cagenet_engine.pipeline import RIGGING_MAX_INFLUENCES, RIGGING_PRUNE_THRESHOLD
    from training import model

    V, F = closed_tube()
    mesh = augment.WildMesh.from_arrays(V, F)
    bones = two_bones()
    label = {"training": {"untrained": True, "note": "test only: plumbing, not skinning"}}
    model.export_checkpoint(model.SkinNet(k=8), tmp_path / "skin", label)
    options = {
        "skin_checkpoint": tmp_path / "skin",
        "skin_options": {"cage_faces": 500},
        "bbw_timeout": 1,
        "nocage_skin_checkpoint": tmp_path / "missing",
    }
    raw = measure.run_skin_method("ours", mesh, bones, options).weights
    cleaned = measure.run_skin_method("ours_addon", mesh, bones, options).weights
    assert ((cleaned > 0).sum(axis=1) <= RIGGING_MAX_INFLUENCES).all()
    assert cleaned[cleaned > 0].min() >= RIGGING_PRUNE_THRESHOLD
    np.testing.assert_allclose(cleaned.sum(axis=1), 1.0, atol=1e-5)
    assert np.abs(cleaned - raw).max() > 0 or raw[raw > 0].min() >= RIGGING_PRUNE_THRESHOLD
    # The rigid methods post-process the same skin_weights run (kept for the mesh) instead of rerunning it.
    from cagenet_engine import limit_influences, rigid_part_weights

    calls = []
    real = cagenet_engine.skin_weights
    monkeypatch.setattr(cagenet_engine, "skin_weights", lambda *a, **k: calls.append(1) or real(*a, **k))
    rigid = measure.run_skin_method("ours_rigid", mesh, bones, options).weights
    both = measure.run_skin_method("ours_addon_rigid", mesh, bones, options).weights
    assert calls == []
    np.testing.assert_allclose(rigid, rigid_part_weights(V, F, raw, part_ids=mesh.part_ids), atol=1e-6)
    assert ((both > 0).sum(axis=1) <= RIGGING_MAX_INFLUENCES).all()
    np.testing.assert_allclose(both.sum(axis=1), 1.0, atol=1e-5)
    other = augment.WildMesh.from_arrays(V + 0.01, F)
    measure.run_skin_method("ours_rigid", other, bones, options)
    assert calls == [1]  # a new mesh runs skin_weights again
    # the network's methods are their own skin_weights run, post-processed like the add-on's defaults
    with pytest.warns(UserWarning):
        network = measure.run_skin_method("network", other, bones, options).weights
    network_defaults = measure.run_skin_method("network_addon_rigid", other, bones, options).weights
    assert calls == [1, 1]
    expected = limit_influences(
        rigid_part_weights(other.vertices, F, network, part_ids=other.part_ids),
        max_influences=RIGGING_MAX_INFLUENCES, prune_threshold=RIGGING_PRUNE_THRESHOLD,
    )
    np.testing.assert_allclose(network_defaults, expected, atol=1e-6)

    with pytest.raises(measure.MethodUnavailable, match="--no-cage"):
        measure.run_skin_method("nocage", mesh, bones, options)
    nocage_label = {"training": {"untrained": True, "hyper_parameters": {"no_cage": True}}}
    model.export_checkpoint(model.SkinNet(k=8), tmp_path / "nocage_skin", nocage_label)
    options["nocage_skin_checkpoint"] = tmp_path / "nocage_skin"
    result = measure.run_skin_method("nocage", mesh, bones, options)
    assert not result.failed and result.weights.shape == (len(V), 2)
    assert result.info["zero_eigenvalues"] == 1  # one closed tube: one component
    with pytest.raises(ValueError, match="trained with a cage"):
        options["nocage_skin_checkpoint"] = tmp_path / "skin"
        measure.run_skin_method("nocage", mesh, bones, options)


def test_segmentation_tables_keep_the_methods_apart_and_the_targets_read_ours_and_the_armature():
    rows = [
        {"character": "a/x.glb", "variant": v, "method": m, "accuracy": acc, "failed": False}
        for v in measure.SEG_VARIANTS
        for m, acc in (("ours", 0.8), ("armature", 0.95), ("nocage", 0.3))
    ]
    table = tables.segmentation_table(rows)
    assert "| Cage Skin (ours) | soup | 1 | 0 | 80.0 |" in table
    assert "| DiffusionNet without cage | soup | 1 | 0 | 30.0 |" in table
    assert "| x | 80.0 | 80.0 | 80.0 | 95.0 | 95.0 | 95.0 | 30.0 | 30.0 | 30.0 |" in table
    targets = tables.targets_section([], rows)
    assert ("(the network, no armature) | clean 80.0%; soup 80.0%; soup_flipped 80.0% | **missed** |"
            in targets)
    assert "(from the armature) | clean 95.0%; soup 95.0%; soup_flipped 95.0% | met |" in targets


def test_segmentation_goes_on_with_the_other_method_when_one_has_no_checkpoint(tmp_path):
    pytest.importorskip("torch")
    from test_training import synthetic_character  # a rigged humanoid the segment labeller accepts

    from training import model

    cache = tmp_path / "cache"
    save_character(synthetic_character(0), cache / "figure.npz")
    index = {"toys/figure.glb": {"status": "ok", "cache_file": "figure.npz"}}
    (cache / "index.json").write_text(json.dumps(index))
    split = tmp_path / "split.json"
    names = {"train": [], "validation": [], "test": ["toys/figure.glb"], "hard_surface": []}
    split.write_text(json.dumps({**names, "humanoid": ["toys/figure.glb"]}))
    label = {"training": {"untrained": True, "hyper_parameters": {"no_cage": True}}}
    model.export_checkpoint(model.SegNet(k=8), tmp_path / "nocage_seg", label)
    out = tmp_path / "out"
    evaluate.main(
        [
            *("--cache", str(cache), "--split", str(split), "--out", str(out)),
            *("--methods", "nearest_bone", "--variants", "clean"),
            *("--seg-checkpoint", str(tmp_path / "missing")),
            *("--nocage-seg-checkpoint", str(tmp_path / "nocage_seg")),
        ]
    )
    rows = [json.loads(line) for line in (out / "segmentation.jsonl").read_text().splitlines()]
    # ours has no checkpoint and is dropped; the no-cage net, and the armature (which needs none on a
    # humanoid), are still measured on every variant
    expected = [(m, variant) for m in ("armature", "nocage") for variant in sorted(measure.SEG_VARIANTS)]
    assert sorted((r["method"], r["variant"]) for r in rows) == expected


def test_targets_judge_l1_on_every_variant_and_raw_f1_at_85():
    def row(variant, l1, f1):
        return {
            "character": "a/x.glb", "variant": variant, "method": "ours", "l1": l1, "f1": f1,
            "precision": f1, "recall": f1, "lbs_mean": 0.01, "lbs_max": 0.1, "unweighted_fraction": 0.0,
            "seconds": 1.0, "failed": False, "n_vertices": 10, "n_bones": 2, "n_frames": 1,
            "hard_surface": False,
        }

    within = tables.targets_section([row("clean", 0.2, 0.86), row("soup", 0.25, 0.87)], [])
    assert "| L1 <= 0.25 on clean and every wild variant | clean 0.200; soup 0.250 | met |" in within
    assert "| F1 >= 85 (raw weights) | clean 86.0; soup 87.0 | met |" in within
    over = tables.targets_section([row("clean", 0.2, 0.86), row("soup", 0.26, 0.84)], [])
    assert "| L1 <= 0.25 on clean and every wild variant | clean 0.200; soup 0.260 | **missed** |" in over
    assert "| F1 >= 85 (raw weights) | clean 86.0; soup 84.0 | **missed** |" in over


def test_the_target_against_automatic_weights_counts_characters_not_the_mean():
    """Lower mean L1 than Blender but lower on only 1 of 3 characters: missed (the issue asks for more than
    half of them)."""
    def row(character, method, l1):
        return {"character": character, "variant": "clean", "method": method, "l1": l1, "f1": 0.9,
                "precision": 0.9, "recall": 0.9, "lbs_mean": 0.01, "lbs_max": 0.1, "failed": False,
                "unweighted_fraction": 0.0, "seconds": 0.0}

    rows = [row("a", "ours", 0.01), row("b", "ours", 0.31), row("c", "ours", 0.31),
            row("a", "bone_heat_merged", 0.30), row("b", "bone_heat_merged", 0.30),
            row("c", "bone_heat_merged", 0.30)]
    line = next(x for x in tables.targets_section(rows, []).splitlines() if "Automatic Weights" in x)
    assert "ours lower on 1 of 3 (mean 0.210 vs 0.300) | **missed** |" in line
    rows[1]["l1"] = 0.29
    line = next(x for x in tables.targets_section(rows, []).splitlines() if "Automatic Weights" in x)
    assert "ours lower on 2 of 3" in line and line.endswith("| met |")


def test_the_tails_protocol_gives_the_baselines_the_importers_tails_and_cage_skin_its_repair():
    character = tube_character()
    made_up = character.tails.copy()
    made_up[0] = [0.4, 0.0, 0.05]  # the root's tail points across the chain, as glTF importers make them
    character = Character(**{**character.__dict__, "tails_imported": made_up})
    child_tails = character.tails
    for path in ("toys/tube.glb", "0ad/units/tube"):
        baseline, ours, deform = measure.evaluation_skeletons(character, path, "child")
        assert np.array_equal(baseline.tails, child_tails) and np.array_equal(ours.tails, child_tails)
        assert list(deform) == [0, 1]
    baseline, ours, _ = measure.evaluation_skeletons(character, "toys/tube.fbx", "imported")
    assert np.allclose(baseline.tails, made_up)  # Automatic Weights gets what the user's armature has
    assert np.allclose(ours.tails, child_tails)  # Skin repairs made-up tails
    assert list(ours.names) == list(baseline.names)
    # a loader that is not Blender's: its stored tails are a guess, not what a Blender user has
    baseline, ours, _ = measure.evaluation_skeletons(character, "0ad/units/tube", "imported")
    assert np.allclose(baseline.tails, child_tails) and np.allclose(ours.tails, child_tails)
    # tails on the chains are kept as the importer made them, for every method
    on_chain = child_tails.copy()
    on_chain[1] = [0.0, 0.1, 0.9]  # a leaf may point anywhere
    character = Character(**{**character.__dict__, "tails_imported": on_chain})
    baseline, ours, _ = measure.evaluation_skeletons(character, "toys/tube.glb", "imported")
    assert np.allclose(baseline.tails, on_chain) and np.allclose(ours.tails, on_chain)
    with pytest.raises(ValueError, match="tails must be one of"):
        measure.evaluation_skeletons(character, "toys/tube.glb", "artist")


def test_rows_of_two_tails_protocols_never_mix_in_one_folder(tmp_path):
    cache = tmp_path / "cache"
    save_character(tube_character(), cache / "tube.npz")
    index = {"toys/tube.glb": {"status": "ok", "cache_file": "tube.npz"}}
    (cache / "index.json").write_text(json.dumps(index))
    split = tmp_path / "split.json"
    split.write_text(json.dumps({"train": [], "validation": [], "test": ["toys/tube.glb"], "humanoid": []}))
    out = tmp_path / "out"
    arguments = ["--cache", str(cache), "--split", str(split), "--out", str(out), "--no-seg",
                 "--methods", "nearest_bone", "--variants", "clean"]
    evaluate.main([*arguments, "--tails", "imported"])
    rows = [json.loads(line) for line in (out / "skinning.jsonl").read_text().splitlines()]
    assert [r["tails"] for r in rows] == ["imported"]
    assert "Bone tails: what a user's armature has" in (out / "tables.md").read_text()
    with pytest.raises(SystemExit, match="--tails imported"):
        evaluate.main(arguments)  # the default protocol into a folder of the other one
    assert len((out / "skinning.jsonl").read_text().splitlines()) == 1
