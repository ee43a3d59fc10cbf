"""Training code: losses, loop pieces, preprocessing, and a few real steps of both scripts on synthetic
characters, ending in an exported checkpoint that the engine's numpy networks reproduce.

The characters are generated (tests/wild_meshes.humanoid: a multi-part figure with eyes inside the head
and open clothes shells) with an 11-bone humanoid skeleton, smooth weights and a second pose frame, and
written to a character cache exactly as `training.data.build` writes real ones. Cages are small (about
300 faces) and the MVC kernel runs on numpy (no numba compilation), so the whole file takes seconds.
"""

import dataclasses
import json
import types
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import wild_meshes  # noqa: E402

from cagenet_engine import normalise_unit_box  # noqa: E402
from training import config, dataset, device, loop, losses, preprocess, train  # noqa: E402
from training.data.character import Character, save_character  # noqa: E402

BONES = (  # name, head, tail, parent (heights for wild_meshes.humanoid's 1.8-unit figure)
    ("hips", (0, 0, 0.9), (0, 0, 1.2), -1),
    ("spine", (0, 0, 1.2), (0, 0, 1.45), 0),
    ("head", (0, 0, 1.45), (0, 0, 1.75), 1),
    ("upper_arm.L", (0.18, 0, 1.38), None, 1),
    ("forearm.L", None, None, 3),
    ("upper_arm.R", (-0.18, 0, 1.38), None, 1),
    ("forearm.R", None, None, 5),
    ("thigh.L", (0.09, 0, 0.9), (0.095, 0, 0.48), 0),
    ("shin.L", (0.095, 0, 0.48), (0.1, 0, 0.06), 7),
    ("thigh.R", (-0.09, 0, 0.9), (-0.095, 0, 0.48), 0),
    ("shin.R", (-0.095, 0, 0.48), (-0.1, 0, 0.06), 9),
)


def synthetic_character(seed: int) -> Character:
    """A rigged multi-part humanoid in unit-box coordinates with smooth weights and two pose frames."""
    V, F = wild_meshes.humanoid(seed)
    rng = np.random.default_rng(seed)  # replays wild_meshes.humanoid's draws to find its arm drop
    rng.uniform(-1.0, 1.0, size=8)
    drop = 0.25 * rng.uniform(0.0, 1.0)
    heads, tails = [], []
    for name, head, tail, _ in BONES:
        side = 1.0 if name.endswith(".L") else -1.0
        if name.startswith("upper_arm"):
            tail = (side * 0.465, 0, 1.38 - drop / 2)
        if name.startswith("forearm"):
            head, tail = (side * 0.465, 0, 1.38 - drop / 2), (side * 0.75, 0, 1.38 - drop)
        heads.append(head)
        tails.append(tail)
    V_unit, transform = normalise_unit_box(V)
    heads = transform.apply(np.array(heads, dtype=np.float64))
    tails = transform.apply(np.array(tails, dtype=np.float64))
    axis = tails - heads
    along = np.einsum("nbd,bd->nb", V_unit[:, None] - heads[None], axis) / (axis**2).sum(axis=1)
    closest = heads[None] + np.clip(along, 0.0, 1.0)[..., None] * axis[None]
    logits = -np.linalg.norm(V_unit[:, None] - closest, axis=2) / 0.02
    weights = np.exp(logits - logits.max(axis=1, keepdims=True))
    weights /= weights.sum(axis=1, keepdims=True)
    weights[weights < 1e-3] = 0.0
    weights /= weights.sum(axis=1, keepdims=True)
    n, n_bones = len(V_unit), len(BONES)
    pose = np.tile(np.eye(4), (2, n_bones, 1, 1))  # frame 1 raises the left arm about its shoulder
    c, s = np.cos(0.5), np.sin(0.5)
    rotation = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    for bone in (3, 4):
        pose[1, bone, :3, :3] = rotation
        pose[1, bone, :3, 3] = heads[3] - rotation @ heads[3]
    return Character(
        vertices=V_unit,
        faces=F,
        part_ids=np.zeros(n, np.int64),
        part_names=["body"],
        part_rigid_bone=np.array([-1]),
        weights=weights.astype(np.float32),
        unweighted=np.zeros(n, bool),
        bone_names=[b[0] for b in BONES],
        heads=heads,
        tails=tails,
        tails_imported=tails.copy(),
        tail_derived=np.zeros(n_bones, bool),
        parents=np.array([b[3] for b in BONES], np.int64),
        importer_deform=np.ones(n_bones, bool),
        carries_weight=(weights > 0).any(axis=0),
        pose_matrices=pose,
        pose_action=np.zeros(2, np.int64),
        pose_frame=np.arange(2.0),
        action_names=["raise"],
        world_to_unit=np.eye(4),
        weld_index=np.arange(n),
        meta={"source": f"synthetic_{seed}", "sha256": f"{seed:064d}"},
    )


def write_cache(folder, seeds=(0, 1, 2)):
    """A character cache (npz + index.json) and a split file: the last seed is the validation character.

    The first character has the split id and the index "source" of a training source ("anny"), the
    others are paths of the shared character folder (no "source").
    """
    folder.mkdir(parents=True, exist_ok=True)
    index = {}
    for seed in seeds:
        name = f"synthetic_{seed}-{seed:016d}-v1.npz"
        save_character(synthetic_character(seed), folder / name)
        split_id = f"anny/synthetic_{seed}" if seed == seeds[0] else f"synthetic/{seed}.glb"
        index[split_id] = {"status": "ok", "cache_file": name}
        if seed == seeds[0]:
            index[split_id]["source"] = "anny"
    (folder / "index.json").write_text(json.dumps(index))
    names = sorted(index)
    split = folder / "split.json"
    sources = {"anny": {"licence": "CC0-1.0"}, "synthetic": {"licence": "CC-BY-4.0"}}
    split.write_text(
        json.dumps({"train": names[:-1], "validation": names[-1:], "test": [], "sources": sources})
    )
    return folder, split


TINY = [
    "--cage-faces",
    "300",
    "--max-cage-faces",
    "400",
    "--k",
    "24",
    "--threads",
    "1",
    "--workers",
    "1",
    "--validate-every",
    "1",
    "--max-rows",
    "600",
    "--validation-rows",
    "4000",
]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    import os

    os.environ.setdefault("CAGENET_MVC_BACKEND", "numpy")  # no numba compilation in a unit test
    root = tmp_path_factory.mktemp("training")
    data_dir, split = write_cache(root / "characters")
    return {"data": data_dir, "split": split, "pre": root / "preprocess"}


def data_arguments(cache):
    """The command-line options that point a training script at the test's cache, split and samples."""
    paths = {"--data-dir": cache["data"], "--split": cache["split"], "--cache-dir": cache["pre"]}
    return [part for flag, path in paths.items() for part in (flag, str(path))]


# ---------------------------------------------------------------------------------------------------
# losses


def test_a_rounding_negative_in_the_target_keeps_the_loss_finite():
    # The NaN training loss of the first enlarged-data run: one anny body's row held -1.7e-19.
    target = torch.tensor([[0.5, 0.5, -1.7e-19], [1.0, 0.0, 0.0]], dtype=torch.float64)
    terms = losses.skinning_loss(torch.zeros(2, 3, dtype=torch.float64), target)
    assert torch.isfinite(terms["loss"]) and torch.isfinite(terms["kl"])


def test_kl_is_zero_at_the_target_and_lp_is_smallest_for_one_hot_rows():
    target = torch.tensor([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]], dtype=torch.float64)
    terms = losses.skinning_loss(target.log(), target, lp_weight=0.0)
    assert abs(float(terms["kl"])) < 1e-12
    one_hot = torch.tensor([[40.0, 0.0, 0.0], [0.0, 0.0, 40.0]], dtype=torch.float64)
    terms = losses.skinning_loss(one_hot, torch.eye(3, dtype=torch.float64)[[0, 2]])
    eps = losses.SPARSITY_EPS  # sum_b (w_b + eps)^p, p = 0.3 (the rows have no mirror partners)
    assert float(terms["lp"]) == pytest.approx((1 + eps) ** 0.3 + 2 * eps**0.3, rel=1e-6)
    uniform = losses.skinning_loss(torch.zeros(2, 3, dtype=torch.float64), target)
    assert float(uniform["lp"]) == pytest.approx(3 * (1 / 3 + losses.SPARSITY_EPS) ** 0.3, rel=1e-9)


def test_symmetry_score_is_zero_for_mirrored_predictions_and_grows_with_asymmetry():
    # rows 0 and 1 are mirror images; bones 0 <-> 1 mirror each other, bone 2 is central
    target = torch.tensor([[0.8, 0.0, 0.2], [0.0, 0.8, 0.2]], dtype=torch.float64)
    mirror_rows, bone_mirror = torch.tensor([1, 0]), torch.tensor([1, 0, 2])
    assert float(losses.symmetry_score(target, target, mirror_rows, bone_mirror)) == 0.0
    lopsided = torch.tensor([[0.8, 0.0, 0.2], [0.0, 0.4, 0.6]], dtype=torch.float64)
    score = float(losses.symmetry_score(lopsided, target, mirror_rows, bone_mirror))
    assert score == pytest.approx(1 - np.exp(-losses.SYMMETRY_SHARPNESS * 0.4), rel=1e-9)
    terms = losses.skinning_loss(lopsided.log(), target, mirror_rows, bone_mirror)
    assert float(terms["p"]) == pytest.approx(0.3 + 0.05 * score)
    no_pairs = losses.symmetry_score(lopsided, target, torch.tensor([-1, -1]), bone_mirror)
    assert float(no_pairs) == 0.0


def test_segmentation_loss_averages_vertex_logits_to_faces():
    vertex_logits = torch.tensor([[5.0, 0.0], [5.0, 0.0], [0.0, 5.0], [0.0, 9.0]])
    faces = torch.tensor([[0, 1, 2], [1, 2, 3]])
    terms = losses.segmentation_loss(vertex_logits, faces, torch.tensor([0, 1]))
    assert float(terms["accuracy"]) == 1.0  # face 0 mean (10/3, 5/3); face 1 mean (5/3, 14/3)
    expected = torch.nn.functional.cross_entropy(vertex_logits[faces].mean(dim=1), torch.tensor([0, 1]))
    assert float(terms["loss"]) == pytest.approx(float(expected))
    with pytest.raises(ValueError, match="face_labels"):
        losses.segmentation_loss(vertex_logits, faces, torch.tensor([0]))


def test_label_smoothing_mixes_the_uniform_target_into_the_face_cross_entropy():
    vertex_logits = torch.tensor([[2.0, 0.0, -1.0], [0.5, 1.0, 0.0], [0.0, 0.0, 3.0], [1.0, -2.0, 0.0]])
    faces, labels = torch.tensor([[0, 1, 2], [1, 2, 3]]), torch.tensor([0, 2])
    plain = losses.segmentation_loss(vertex_logits, faces, labels)
    assert float(losses.segmentation_loss(vertex_logits, faces, labels, 0.0)["loss"]) == float(plain["loss"])
    log_p = torch.log_softmax(vertex_logits[faces].mean(dim=1), dim=1)  # (2 faces, 3 labels)
    nll, uniform = -log_p[torch.arange(2), labels].mean(), -log_p.mean()
    smoothed = losses.segmentation_loss(vertex_logits, faces, labels, label_smoothing=0.1)
    assert float(smoothed["loss"]) == pytest.approx(float(0.9 * nll + 0.1 * uniform), rel=1e-6)
    assert float(smoothed["accuracy"]) == float(plain["accuracy"])
    with pytest.raises(ValueError, match="label_smoothing"):
        losses.segmentation_loss(vertex_logits, faces, labels, label_smoothing=1.0)


# ---------------------------------------------------------------------------------------------------
# loop pieces


def _one_step(weight_decay: float | None):
    """(weight, bias) of a seeded Linear(3, 2) after one step on a fixed loss: make_optimizer's, or
    torch's plain Adam when `weight_decay` is None."""
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 2)
    if weight_decay is None:
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    else:
        optimizer, _ = loop.make_optimizer(model.parameters(), 1e-2, 10, weight_decay=weight_decay)
    (model(torch.tensor([[1.0, -2.0, 0.5]])) ** 2).sum().backward()
    optimizer.step()
    return model.weight.detach().clone(), model.bias.detach().clone()


def test_weight_decay_shrinks_weight_matrices_only_and_zero_is_plain_adam():
    torch.manual_seed(0)
    initial_weight = torch.nn.Linear(3, 2).weight.detach().clone()
    adam_weight, adam_bias = _one_step(None)
    zero_weight, zero_bias = _one_step(0.0)
    assert torch.equal(zero_weight, adam_weight) and torch.equal(zero_bias, adam_bias)  # bit for bit
    decayed_weight, decayed_bias = _one_step(0.5)
    # AdamW: w <- w - lr * wd * w - (Adam's step); biases (1-D) are not decayed
    torch.testing.assert_close(decayed_weight, adam_weight - 1e-2 * 0.5 * initial_weight, rtol=0, atol=1e-7)
    assert not torch.equal(decayed_weight, adam_weight)
    assert torch.equal(decayed_bias, adam_bias)
    with pytest.raises(ValueError, match="weight decay"):
        loop.make_optimizer(torch.nn.Linear(3, 2).parameters(), 1e-2, 10, weight_decay=-1.0)


def test_resume_refuses_a_different_regularisation_and_reads_old_states_as_unregularised(tmp_path):
    model = torch.nn.Linear(3, 2)
    optimizer, scheduler = loop.make_optimizer(model.parameters(), 1e-2, 10)
    old = {"lr": 1e-2, "epochs": 3}  # saved before weight_decay / label_smoothing existed
    loop.save_training_state(tmp_path / "old.pt", model, optimizer, scheduler, 1, old)
    unregularised = dict(old, weight_decay=0.0, label_smoothing=0.0, width=0, train_seed=None)
    assert loop.load_training_state(tmp_path / "old.pt", model, optimizer, scheduler, unregularised)[0] == 1
    for key, value in (("weight_decay", 0.05), ("label_smoothing", 0.1), ("width", 32), ("train_seed", 1)):
        with pytest.raises(ValueError, match=key):
            loop.load_training_state(tmp_path / "old.pt", model, config=dict(unregularised, **{key: value}))
    decayed = dict(unregularised, weight_decay=0.05)
    loop.save_training_state(tmp_path / "new.pt", model, optimizer, scheduler, 2, decayed)
    with pytest.raises(ValueError, match="weight_decay"):
        loop.load_training_state(tmp_path / "new.pt", model, config=unregularised)
    assert loop.load_training_state(tmp_path / "new.pt", model, config=dict(decayed, epochs=9))[0] == 2


def test_config_fills_presets_derived_paths_and_keeps_explicit_values(tmp_path):
    skin = config.parse(["skin"])
    assert (skin.lr, skin.epochs, skin.lp_weight, skin.eps) == (3e-4, 12, 1.0, 0.01)  # the CPU preset
    assert (
        skin.work_dir == config.DEFAULT_WORK_DIR / "skin"
        and skin.cache_dir == config.DEFAULT_WORK_DIR / "cache"
    )
    paper = config.parse(["skin", "--paper", "--lr", "2e-3", "--work-dir", str(tmp_path / "w"), "--resume"])
    assert (paper.lr, paper.epochs, paper.vertices_per_step) == (2e-3, 200, 0)  # explicit lr wins
    assert paper.resume == tmp_path / "w" / "last.pt" and paper.cache_dir == tmp_path / "cache"
    seg = config.parse(["seg", "--no-cage", "--train-eps", "0.02", "0.03", "--train-seed", "3"])
    assert seg.work_dir == config.DEFAULT_WORK_DIR / "seg_nocage" and seg.train_eps == (0.02, 0.03)
    assert (seg.seed, seg.training_seed, seg.faces_per_step) == (0, 3, 2048)
    saved = seg.as_dict()  # what the resume file and the checkpoint metadata hold
    assert saved["task"] == "seg" and saved["train_eps"] == [0.02, 0.03]
    assert json.loads(json.dumps(saved)) == saved
    assert set(saved) - set(skin.as_dict()) == {
        "train_eps",
        "test_eps",
        "weight_decay",
        "label_smoothing",
        "width",
        "faces_per_step",
        "seg_input",
        "xyz_scale_jitter",
        "stylised_variants",
        "stylise_bulk",
        "primitive_variants",
        "hks_dropout",
        "xyz_dropout",
    }
    assert skin.weight_decay == 0.0 and "weight_decay" not in skin.as_dict()  # skinning: plain Adam
    with pytest.raises(ValueError, match="--ship with --no-cage"):
        config.parse(["skin", "--no-cage", "--ship"])
    for option, value in (("--width", "-1"), ("--label-smoothing", "1.0"), ("--weight-decay", "-0.1")):
        with pytest.raises(ValueError, match=option):
            config.parse(["seg", option, value])
    with pytest.raises(SystemExit):  # argparse: a task is required, options are per task
        config.parse(["skin", "--width", "16"])


def test_the_script_wrappers_run_the_shared_entry_point_and_report_bad_data_in_one_line(tmp_path):
    import subprocess
    import sys

    for script in ("train_skin.py", "train_seg.py"):
        run = subprocess.run(
            [
                sys.executable,
                str(config.REPO_ROOT / "training" / script),
                "--data-dir",
                str(tmp_path / "none"),
            ],
            capture_output=True,
            text=True,
        )
        assert run.returncode == 1 and run.stderr.strip().startswith("error: --data-dir"), run.stderr


def test_training_sources_count_characters_by_their_index_source():
    from training.data.split import character_source, data_folder
    from training.export import training_sources

    entries = {  # a builder of training.data.sources sets "source"; the shared folder's entries have none
        "anny/mixamo/0001": {"source": "anny"},
        "0ad/units/b": {"source": "0ad"},
        "stk/k": {"source": "stk"},
        "minetest_mobs/mobs_animal/mobs_bee.b3d": {"source": "minetest"},
        "kaykit/Knight.glb": {},
        "anny.glb": {"source": None},
    }
    sources = {cid: character_source(entry) for cid, entry in entries.items()}
    assert list(sources.values()) == ["anny", "0ad", "stk", "minetest", "shared", "shared"]
    assert data_folder("minetest_mobs/mobs_animal/mobs_bee.b3d") == "minetest_mobs"  # not the source
    assert training_sources(list(entries), sources) == {
        "0ad": 1,
        "anny": 1,
        "minetest": 1,
        "shared": 2,
        "stk": 1,
    }


def test_step_rows_keep_mirror_partners_and_all_rows_when_few():
    rng = np.random.default_rng(0)
    mirror = np.array([5, -1, 3, 2, 4, 0, -1, -1, 9, 8])
    rows = dataset.step_rows(10, mirror, 4, rng)
    for row in rows:
        if mirror[row] >= 0:
            assert mirror[row] in rows
    np.testing.assert_array_equal(dataset.step_rows(10, mirror, 0, rng), np.arange(10))
    np.testing.assert_array_equal(dataset.step_rows(10, mirror, 50, rng), np.arange(10))


def test_loss_log_appends_widens_truncates_and_plots(tmp_path):
    log = loop.LossLog(tmp_path / "log.csv", tmp_path / "curves.png")
    log.append({"epoch": 1, "train_loss": 1.0})  # no validation in epoch 1
    log.append({"epoch": 2, "train_loss": 0.5, "val_l1": 0.25})  # a new column widens the header
    log.append({"epoch": 3, "train_loss": 1 / 3})
    assert log.rows()[2]["train_loss"] == 1 / 3  # floats survive the rewrite exactly
    log.truncate_after(2)
    rows = log.rows()
    assert [row["epoch"] for row in rows] == [1.0, 2.0]
    assert "val_l1" not in rows[0] and rows[1]["val_l1"] == 0.25
    log.plot("test")
    assert (tmp_path / "curves.png").stat().st_size > 1000


def test_mirror_pairs_and_bone_mirror_map():
    points = np.array([[0.2, 0.1, 0.0], [-0.2, 0.1, 0.0], [0.0, 0.3, 0.1], [0.3, 0.0, 0.0]])
    np.testing.assert_array_equal(preprocess.mirror_pairs(points), [1, 0, 2, -1])
    heads = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.2], [-0.1, 0.0, 0.2]])
    tails = np.array([[0.0, 0.0, 0.2], [0.3, 0.0, 0.2], [-0.3, 0.0, 0.2]])
    np.testing.assert_array_equal(preprocess.bone_mirror_map(heads, tails), [0, 2, 1])


def test_bad_options_and_missing_data_are_refused(tmp_path):
    with pytest.raises(ValueError, match="task"):
        preprocess.PreprocessOptions(task="pose")
    with pytest.raises(ValueError, match="eps_values"):
        preprocess.PreprocessOptions(task="skin", eps_values=(0.0,))
    with pytest.raises(ValueError, match="character cache"):
        train.main(["skin", "--data-dir", str(tmp_path / "nowhere"), "--work-dir", str(tmp_path / "w")])


# ---------------------------------------------------------------------------------------------------
# preprocessing and a few real steps


def tiny_skin_options():
    """Skinning preprocessing options small enough for a unit test (300-face cages, k = 24)."""
    return preprocess.PreprocessOptions(
        task="skin",
        eps_values=(0.02,),
        cage_faces=300,
        max_cage_faces=400,
        k=24,
        max_rows=600,
        posed_variants=1,
    )


def test_preprocessing_is_cached_and_carries_the_ground_truth(cache):
    path = sorted(cache["data"].glob("*.npz"))[0]
    options = tiny_skin_options()
    records = preprocess.preprocess_character(path, options, cache["pre"])
    assert [r["variant"].split("+")[0] for r in records] == ["rest", "pose1"]
    again = preprocess.preprocess_character(path, options, cache["pre"])
    assert [r["path"] for r in again] == [r["path"] for r in records]
    with np.load(records[0]["path"]) as sample:
        rows, weights = sample["rows"], sample["weights"]
        assert len(rows) <= 600 and records[0]["rows"] == len(rows)
        np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-5)
        partners = sample["mirror_rows"]
        assert (partners >= 0).mean() > 0.5  # the figure is left-right symmetric
        assert sample["pair_features"].shape[:2] == (records[0]["cage_vertices"], 11)
    mvc = np.load(records[0]["mvc_path"])
    assert mvc.dtype == preprocess.MVC_DTYPE == np.float16  # half the disk of float32 rows
    np.testing.assert_allclose(mvc.sum(axis=1), 1.0, atol=2e-3)  # float16 rounding, summed over a row
    read = dataset.rows_to_tensor(np.load(records[0]["mvc_path"], mmap_mode="r"), np.arange(3), "cpu")
    assert read.dtype == torch.float32 and torch.equal(read, torch.from_numpy(mvc[:3].astype(np.float32)))


def tiny_seg_options():
    """Segmentation preprocessing options for a unit test: the rest mesh alone, 300-face cages, k = 24."""
    return preprocess.PreprocessOptions(
        task="seg", eps_values=(0.02,), cage_faces=300, max_cage_faces=400, k=24, max_rows=600,
        posed_variants=0,
    )


def test_stylised_segmentation_samples_add_to_the_cache_and_leave_the_others_as_they_were(cache):
    path = sorted(cache["data"].glob("*.npz"))[0]
    plain = tiny_seg_options()
    records = preprocess.preprocess_character(path, plain, cache["pre"])
    assert [r["variant"] for r in records] == ["rest"]
    stylised = preprocess.preprocess_character(
        path, dataclasses.replace(plain, stylised_variants=1), cache["pre"]
    )
    assert stylised[0]["path"] == records[0]["path"]  # the rest sample is reused, not rebuilt
    assert len(stylised) == 2 and stylised[1]["variant"].startswith("stylised0(")
    with np.load(stylised[1]["path"]) as sample, np.load(records[0]["path"]) as rest:
        assert not np.allclose(sample["cage_vertices"].max(axis=0), rest["cage_vertices"].max(axis=0))
    with pytest.raises(ValueError, match="segmentation samples only"):
        preprocess.PreprocessOptions(task="skin", stylised_variants=1)


def test_primitive_segmentation_copies_carry_their_own_labels_and_skip_rigs_without_every_part(cache):
    from cagenet_engine.specification import SEGMENT_LABELS
    from training.data.character import load_character

    path = sorted(cache["data"].glob("*.npz"))[0]
    plain = tiny_seg_options()
    records = preprocess.preprocess_character(path, plain, cache["pre"])
    options = dataclasses.replace(plain, primitive_variants=1)
    # the synthetic figure has no hands or feet: no primitive copy, the rest sample as it was
    made = preprocess.preprocess_character(path, options, cache["pre"])
    assert [r["path"] for r in made] == [r["path"] for r in records]
    # with labels for all eight parts (the shins as feet, the right arm's bones as a hand chain's)
    character = load_character(path)
    label = SEGMENT_LABELS.index
    names = ("torso", "torso", "head", "upper_arm", "lower_arm", "upper_arm", "hand", "upper_leg", "foot",
             "upper_leg", "lower_leg")
    bone_labels = np.array([label(n) for n in names])
    variants = preprocess.make_variants(character, options, np.random.default_rng(0), bone_labels=bone_labels)
    assert [v.tag.split("(")[0] for v in variants] == ["rest", "primitives0"]
    copy = variants[1]
    assert copy.face_labels is not None and copy.mesh.source_face.max() < len(copy.face_labels)
    present = set(np.unique(copy.face_labels[copy.mesh.source_face]).tolist())
    assert present == set(bone_labels.tolist())
    again = preprocess.make_variants(character, options, np.random.default_rng(0), bone_labels=bone_labels)
    assert again[1].tag == copy.tag  # the tag (the cache key) names the draws and the mesh's hash
    with pytest.raises(ValueError, match="segmentation samples only"):
        preprocess.PreprocessOptions(task="skin", primitive_variants=1)


def _final_parameters(work_dir):
    state = torch.load(work_dir / "last.pt", weights_only=True)
    return state["model"], state["epoch"]


def test_skin_training_resumes_exactly_exports_and_numpy_reproduces_it(cache, tmp_path):
    from cagenet_engine.network import SkinNet as NumpySkinNet

    base = [
        *data_arguments(cache),
        "--eps",
        "0.02",
        "--posed-variants",
        "1",
        "--vertices-per-step",
        "256",
        *TINY,
    ]
    straight = tmp_path / "straight"
    summary = train.main(["skin", *base, "--work-dir", str(straight), "--epochs", "2"])
    resumed = tmp_path / "resumed"
    train.main(["skin", *base, "--work-dir", str(resumed), "--epochs", "1"])
    train.main(["skin", *base, "--work-dir", str(resumed), "--epochs", "2", "--resume"])
    a, epoch_a = _final_parameters(straight)
    b, epoch_b = _final_parameters(resumed)
    assert epoch_a == epoch_b == 2
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)

    metadata = json.loads((straight / "skin.json").read_text())
    assert metadata["kind"] == "skin"
    assert metadata["training"]["data"]["validation_characters"] == ["synthetic_2-0000000000000002-v1"]
    assert set(metadata["metrics"]["validation"]) == {"l1", "precision", "recall", "f1"}
    assert metadata["metrics"]["numpy_parity"]["max_abs_weight_difference"] < 1e-5
    assert metadata["training"]["hyper_parameters"]["lr"] == 3e-4  # the CPU preset (--paper: 1e-3)
    assert summary["metrics"]["validation"]["l1"] == metadata["metrics"]["validation"]["l1"]
    training = metadata["training"]
    assert training["training_sources"] == {"anny": 1, "shared": 1}  # see write_cache
    assert training["licences"] == {  # the credit: data folder, its licence, training characters
        "anny": {"licence": "CC0-1.0", "characters": 1},
        "synthetic": {"licence": "CC-BY-4.0", "characters": 1},
    }
    assert training["n_train_samples"] == training["data"]["train_samples"] == 4  # 2 x (rest + 1 posed)
    assert training["epochs"] == training["epochs_done"] == 2 and training["train_seconds"] > 0
    rows = loop.LossLog(straight / "log.csv", straight / "curves.png").rows()
    assert [row["epoch"] for row in rows] == [1.0, 2.0] and (straight / "curves.png").is_file()

    # numpy inference of the exported file against the torch model on a fresh input
    from training.model import TorchOperators, load_model

    model, _ = load_model(straight / "skin")
    model.eval()
    record = json.loads(str(np.load(sorted((cache["pre"] / "samples").glob("skin_*.npz"))[0])["record_json"]))
    samples = dataset.CageSampleDataset(
        [[record]],
        seed=0,
        device=torch.device("cpu"),
        k=24,
        cache_dir=cache["pre"],
        operators_to_torch=lambda ops, device: TorchOperators.from_numpy(ops, device=device),
    )
    sample = samples[0]
    with torch.no_grad():
        expected = model(
            sample["operators"], sample["tensors"]["vertex_features"], sample["tensors"]["pair_features"]
        )
    got = NumpySkinNet.from_checkpoint(straight / "skin")(
        sample["cage_operators"], sample["arrays"]["vertex_features"], sample["arrays"]["pair_features"]
    )
    np.testing.assert_allclose(got, expected.double().numpy(), atol=1e-4)


def test_segmentation_training_runs_with_cage_offset_augmentation(cache, tmp_path):
    work = tmp_path / "seg"
    train.main(
        [
            "seg",
            *data_arguments(cache),
            "--work-dir",
            str(work),
            "--train-eps",
            "0.02",
            "0.03",
            "--test-eps",
            "0.02",
            "--posed-variants",
            "0",
            "--faces-per-step",
            "512",
            "--epochs",
            "2",
            "--weight-decay",
            "0.05",
            "--label-smoothing",
            "0.1",
            "--width",
            "16",
            *TINY,
        ]
    )
    metadata = json.loads((work / "seg.json").read_text())
    assert metadata["kind"] == "seg"
    hyper_parameters = metadata["training"]["hyper_parameters"]
    assert (hyper_parameters["weight_decay"], hyper_parameters["label_smoothing"]) == (0.05, 0.1)
    assert metadata["architecture"]["trunk"]["width"] == 16
    validation = metadata["metrics"]["validation"]
    assert list(validation["per_character"]) == metadata["training"]["data"]["validation_characters"]
    assert validation["accuracy"] == pytest.approx(np.mean(list(validation["per_character"].values())))
    assert "val_per_character" not in loop.LossLog(work / "log.csv", work / "curves.png").rows()[-1]
    assert metadata["training"]["data"]["train_samples"] == 4  # 2 characters x 1 mesh x 2 offsets
    assert metadata["training"]["data"]["train_meshes"] == 2
    assert 0.0 <= metadata["metrics"]["validation"]["accuracy"] <= 1.0
    assert metadata["metrics"]["numpy_parity"]["max_abs_logit_difference"] < 1e-4
    assert metadata["metrics"]["numpy_parity"]["face_label_agreement"] == 1.0


def test_steps_with_non_finite_gradients_are_skipped_and_counted(tmp_path):
    model = torch.nn.Linear(3, 1)
    before = [p.detach().clone() for p in model.parameters()]
    optimizer, scheduler = loop.make_optimizer(model.parameters(), 1e-2, 10)
    context = device.setup_distributed("cpu")
    data = [torch.ones(1, 3), torch.full((1, 3), float("nan"))]

    def step_loss(net, sample, rng):
        return {"loss": net(sample).sum()}

    loop.run_epochs(
        model=model,
        optimizer=optimizer,
        scheduler=scheduler,
        dataset=data,
        sampler=device.make_sampler(data, context, seed=0),
        step_loss=step_loss,
        validate=None,
        context=context,
        first_epoch=0,
        epochs=1,
        validate_every=1,
        work_dir=tmp_path,
        config={},
        log=loop.LossLog(tmp_path / "log.csv", tmp_path / "curves.png"),
        title="t",
        best={},
        best_key="l1",
        seed=0,
        clip_grad_norm=1.0,
    )
    rows = loop.LossLog(tmp_path / "log.csv", tmp_path / "curves.png").rows()
    assert rows[0]["skipped_steps"] == 1.0
    after = list(model.parameters())
    assert all(torch.isfinite(p).all() for p in after)
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))  # the finite step ran


def test_shipped_checkpoints_carry_their_training_record_and_load_without_torch():
    import subprocess
    import sys
    from pathlib import Path

    folder = Path(config.REPO_ROOT) / "cagenet_engine" / "checkpoints"
    for task, metric in (("skin", "l1"), ("seg", "accuracy")):
        assert (folder / f"{task}.npz").stat().st_size <= 20 * 2**20
        metadata = json.loads((folder / f"{task}.json").read_text())
        training = metadata["training"]
        assert metadata["kind"] == task and not training.get("untrained")
        assert training["data"]["train_characters"] and training["data"]["validation_characters"]
        assert not set(training["data"]["train_characters"]) & set(training["data"]["validation_characters"])
        assert 0.0 <= metadata["metrics"]["validation"][metric] <= 2.0
        assert training["hyper_parameters"]["cage_faces"] >= 100 and training["epochs_done"] >= 1
    code = (
        "import sys\n"
        "from cagenet_engine.network import SegNet, SkinNet\n"
        f"SkinNet.from_checkpoint({str(folder / 'skin')!r})\n"
        f"SegNet.from_checkpoint({str(folder / 'seg')!r})\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


# ---------------------------------------------------------------------------------------------------
# the no-cage baseline (DiffusionNet on the mesh itself)


def test_mesh_surface_drops_zero_area_faces_and_maps_left_out_vertices_to_the_nearest_used_one():
    from training.baselines import mesh_surface

    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 5], [0.9, 0.1, 0.0], [0, 0, 1], [0.3, 0, 0]], float
    )
    faces = np.array([[0, 1, 2], [0, 2, 5], [0, 1, 6]])  # the last one has zero area
    surface_vertices, surface_faces, surface_index = mesh_surface(vertices, faces)
    assert len(surface_vertices) == 4 and len(surface_faces) == 2
    np.testing.assert_array_equal(surface_vertices[surface_faces], vertices[faces[:2]])
    # (0,0,5) is nearest to (0,0,1), (0.9,0.1,0) to (1,0,0), (0.3,0,0) on the dropped face to (0,0,0)
    np.testing.assert_array_equal(surface_index, [0, 1, 2, 3, 1, 3, 0])
    with pytest.raises(ValueError, match="zero area"):
        mesh_surface(vertices, faces[2:])


def test_no_cage_baseline_trains_on_the_mesh_and_only_the_evaluation_takes_its_checkpoint(cache, tmp_path):
    from cagenet_engine import CheckpointError, skin_weights
    from training import baselines
    from training.data import augment
    from training.data.character import load_character

    base = [*data_arguments(cache), "--posed-variants", "1", "--epochs", "1", "--no-cage", *TINY]
    with pytest.raises(ValueError, match="--ship with --no-cage"):
        train.main(["skin", *base, "--work-dir", str(tmp_path / "refused"), "--ship"])
    work = tmp_path / "skin_nocage"
    train.main(["skin", *base, "--work-dir", str(work), "--vertices-per-step", "256"])
    metadata = json.loads((work / "skin.json").read_text())
    assert metadata["training"]["hyper_parameters"]["no_cage"] is True
    assert metadata["metrics"]["numpy_parity"]["max_abs_weight_difference"] < 1e-5
    samples = sorted((cache["pre"] / "samples").glob("skin_nocage_*.npz"))
    assert len(samples) == 5  # 2 training characters x (rest + 1 posed wild) + 1 validation rest pose
    record = json.loads(str(np.load(samples[0])["record_json"]))
    assert record["mvc_path"] is None and record["surface"] == "mesh"
    assert not list((cache["pre"] / "samples").glob("skin_nocage_*.mvc.npy"))

    character = load_character(sorted(cache["data"].glob("*.npz"))[-1])
    skeleton, _ = character.skeleton(deform_only=True)
    mesh = augment.WildMesh.from_character(character)
    with pytest.raises(CheckpointError, match="without a cage"):
        skin_weights(
            mesh.vertices, mesh.faces, skeleton, checkpoint=work / "skin", cage_faces=300, method="network"
        )
    clean = baselines.diffusionnet_nocage_weights(mesh.vertices, mesh.faces, skeleton, work / "skin")
    assert not clean.failed and clean.weights.shape == (len(mesh.vertices), skeleton.n_bones)
    np.testing.assert_allclose(clean.weights.sum(axis=1), 1.0, atol=1e-6)
    soup = augment.triangle_soup(mesh)
    souped = baselines.diffusionnet_nocage_weights(soup.vertices, soup.faces, skeleton, work / "skin")
    # one zero eigenvalue per triangle of the soup: every one of the k = 24 eigenpairs is zero
    assert not souped.failed and souped.info["zero_eigenvalues"] == 24
    assert clean.info["zero_eigenvalues"] < 24
    with pytest.raises(ValueError, match="--no-cage"):
        baselines.diffusionnet_nocage_weights(mesh.vertices, mesh.faces, skeleton, tmp_path / "missing")

    seg_work = tmp_path / "seg_nocage"
    train.main(["seg", *base, "--work-dir", str(seg_work), "--faces-per-step", "512"])
    seg_metadata = json.loads((seg_work / "seg.json").read_text())
    assert seg_metadata["training"]["data"]["train_samples"] == 4  # no cage offsets: one sample per mesh
    labels = baselines.diffusionnet_nocage_face_labels(mesh.vertices, mesh.faces, seg_work / "seg")
    assert labels.shape == (len(mesh.faces),) and labels.min() >= 0 and labels.max() < 8
    with pytest.raises(ValueError, match="'seg' network trained with a cage|needs a seg"):
        baselines.diffusionnet_nocage_face_labels(mesh.vertices, mesh.faces, work / "skin")


def test_the_gradient_clipping_option_reaches_the_optimisation_loop(cache, tmp_path, monkeypatch):
    seen = {}
    real_run_epochs = loop.run_epochs

    def recording(**options):
        seen["clip_grad_norm"] = options.get("clip_grad_norm")
        return real_run_epochs(**options)

    monkeypatch.setattr(loop, "run_epochs", recording)
    base = [*data_arguments(cache), "--eps", "0.02", "--posed-variants", "1"]
    base += ["--vertices-per-step", "256", "--epochs", "1", *TINY]
    train.main(["skin", *base, "--work-dir", str(tmp_path / "clipped"), "--clip-grad-norm", "0.5"])
    assert seen["clip_grad_norm"] == 0.5


def test_a_soup_keeps_the_voxel_bone_distances_of_its_mesh():
    # what the no-cage baseline still has on a soup: the voxelisation sees the same triangles
    from cagenet_engine import volumetric_bone_distance
    from training.baselines import mesh_surface
    from training.data import augment

    character = synthetic_character(1)
    skeleton, _ = character.skeleton(deform_only=True)
    mesh = augment.WildMesh.from_character(character)
    soup = augment.triangle_soup(mesh)
    distances = {}
    for name, variant in (("mesh", mesh), ("soup", soup)):
        vertices, faces, surface_index = mesh_surface(variant.vertices, variant.faces)
        distances[name] = volumetric_bone_distance(vertices, faces, skeleton, resolution=32)[surface_index]
    assert len(soup.vertices) > len(mesh.vertices)
    by_source = np.zeros((len(character.vertices), skeleton.n_bones), np.float32)
    by_source[mesh.source_vertex] = distances["mesh"]
    # every soup vertex (three or more per mesh vertex) has exactly its source vertex's distances
    np.testing.assert_array_equal(distances["soup"], by_source[soup.source_vertex])


# ---------------------------------------------------------------------------------------------------
# sampling by source, preprocessing what the run draws


def _fake_strata():
    """(sources, generated) of 1,000 fake training characters: 600 generated anny, 300 0ad, 30 stk, 70
    of the shared folder (3 of them generated)."""
    sources = ["anny"] * 600 + ["0ad"] * 300 + ["stk"] * 30 + ["shared"] * 70
    generated = [True] * 600 + [False] * 330 + [True] * 3 + [False] * 67
    return sources, generated


def _drawn_shares(drawn, sources):
    counts = {}
    for index in drawn:
        counts[sources[index]] = counts.get(sources[index], 0) + 1
    return {source: count / len(drawn) for source, count in counts.items()}


def test_epoch_draws_follow_the_source_weights_and_the_generated_cap():
    sources, generated = _fake_strata()
    drawn = dataset.draw_epoch(sources, generated, 1000, seed=5, epoch=1, weights={"anny": 0.3, "0ad": 0.3})
    shares = _drawn_shares(drawn, sources)
    # the unnamed stk and shared split the remaining 0.4 as 30 : 70
    expected = {"anny": 0.3, "0ad": 0.3, "stk": 0.12, "shared": 0.28}
    assert set(shares) == set(expected)
    for source, share in expected.items():
        assert abs(shares[source] - share) <= 1.5 / 1000, (source, shares[source])
    # a quota below a source's size takes distinct characters; 300 anny draws are 300 different ones
    anny = [i for i in drawn if sources[i] == "anny"]
    assert len(set(anny)) == len(anny) == 300
    stk = [i for i in drawn if sources[i] == "stk"]  # 120 draws of 30 characters: each 4 times
    assert sorted(np.bincount(stk)[600 + 300 :].tolist()) == [4] * 30

    capped = dataset.draw_epoch(sources, generated, 2000, seed=5, epoch=1, max_generated_share=0.2)
    synthetic = np.mean([generated[i] for i in capped])
    assert abs(synthetic - 0.2) <= 1.5 / 2000
    # the artist-made strata keep their proportions (0ad : stk : shared's 67 = 300 : 27 : 67)
    artist = _drawn_shares([i for i in capped if not generated[i]], sources)
    assert abs(artist["0ad"] - 300 / 394) < 0.01 and abs(artist["shared"] - 67 / 394) < 0.01

    again = dataset.draw_epoch(sources, generated, 1000, seed=5, epoch=1, weights={"anny": 0.3, "0ad": 0.3})
    other_epoch = dataset.draw_epoch(
        sources, generated, 1000, seed=5, epoch=2, weights={"anny": 0.3, "0ad": 0.3}
    )
    assert np.array_equal(drawn, again) and not np.array_equal(drawn, other_epoch)
    zero = dataset.draw_epoch(sources, generated, 500, seed=1, epoch=1, weights={"anny": 0.0})
    assert not any(sources[i] == "anny" for i in zero)
    few = dataset.draw_epoch(sources, generated, 4, seed=1, epoch=1)  # strata below one draw get none
    assert len(few) == 4 and {sources[i] for i in few} <= {"anny", "0ad"}


def test_source_weights_that_cannot_be_met_are_refused():
    sources, generated = _fake_strata()
    with pytest.raises(ValueError, match="no training character"):
        dataset.stratum_shares(sources, generated, {"minetest": 0.1})
    with pytest.raises(ValueError, match="add up to 0.9, not 1"):
        dataset.stratum_shares(sources, generated, {"anny": 0.3, "0ad": 0.3, "stk": 0.1, "shared": 0.2})
    with pytest.raises(ValueError, match="every character that can be drawn is generated"):
        dataset.stratum_shares(["anny"] * 4, [True] * 4, {}, max_generated_share=0.5)
    assert config.parse_source_weights("anny=0.3, 0ad=0.25") == {"anny": 0.3, "0ad": 0.25}
    for text in ("anny", "anny=x", "=0.3", "anny=0.1,anny=0.2"):
        with pytest.raises(ValueError, match="--source-weights"):
            config.parse_source_weights(text)
    with pytest.raises(SystemExit):  # argparse reports the malformed option
        config.parse(["skin", "--source-weights", "anny:0.3"])
    with pytest.raises(ValueError, match="add up to 1.2 > 1"):
        config.parse(["skin", "--source-weights", "anny=0.6,0ad=0.6"])
    with pytest.raises(ValueError, match="--max-generated-share"):
        config.parse(["seg", "--max-generated-share", "1.5"])


def test_without_sampling_options_an_epoch_is_every_mesh_once_in_the_old_order(tmp_path):
    plain = config.parse(["skin", "--work-dir", str(tmp_path)])
    assert not plain.samples_by_source
    items = list(range(11))
    context = device.DistributedContext(rank=0, world_size=1, local_rank=0, device=torch.device("cpu"))
    sampler = dataset.epoch_sampler(plain, context, items)
    old = device.make_sampler(items, context, plain.training_seed)
    for epoch in (1, 2):
        sampler.set_epoch(epoch)
        old.set_epoch(epoch)
        assert list(sampler) == list(old) and sorted(sampler) == items
    weighted = config.parse(["skin", "--source-weights", "anny=0.3", "--samples-per-epoch", "40"])
    assert weighted.samples_by_source and weighted.as_dict()["source_weights"] == {"anny": 0.3}
    # a resume with other weights would draw other epochs: refused (the saved ones restore the draw)
    model = torch.nn.Linear(2, 2)
    optimizer, scheduler = loop.make_optimizer(model.parameters(), 1e-3, 4)
    loop.save_training_state(tmp_path / "last.pt", model, optimizer, scheduler, 2, weighted.as_dict())
    other = dict(weighted.as_dict(), source_weights={"anny": 0.5})
    with pytest.raises(ValueError, match="source_weights"):
        loop.load_training_state(tmp_path / "last.pt", model, config=other)
    assert loop.load_training_state(tmp_path / "last.pt", model, config=weighted.as_dict())[0] == 2
    # a state saved before the options existed reads as the old, unweighted epoch
    loop.save_training_state(tmp_path / "old.pt", model, optimizer, scheduler, 1, plain.as_dict())
    old_config = {k: v for k, v in plain.as_dict().items() if k not in loop.NEUTRAL_OPTION_VALUES}
    loop.save_training_state(tmp_path / "older.pt", model, optimizer, scheduler, 1, old_config)
    assert loop.load_training_state(tmp_path / "older.pt", model, config=plain.as_dict())[0] == 1


def test_drawn_character_sampler_visits_every_variant_of_the_drawn_characters_and_resumes_the_draw():
    sources, generated = _fake_strata()
    names = [f"c{i}" for i in range(len(sources))]
    groups = [name for name in names[::7] for _ in range(3)]  # three variants of every 7th character

    def draws(epoch):
        return dataset.draw_epoch(sources, generated, 200, 3, epoch, {"anny": 0.5})

    sampler = dataset.DrawnCharacterSampler(groups, names, draws, seed=3)
    for epoch in (1, 2, 3):
        sampler.set_epoch(epoch)
        visited = list(sampler)
        drawn = [names[d] for d in draws(epoch)]
        expected = sorted(i for i, character in enumerate(groups) for d in drawn if d == character)
        assert sorted(visited) == expected and len(sampler) == len(visited)
    fresh = dataset.DrawnCharacterSampler(groups, names, draws, seed=3)  # a resumed run at epoch 3
    fresh.set_epoch(3)
    assert list(fresh) == visited
    ranks = [dataset.DrawnCharacterSampler(groups, names, draws, 3, rank=r, world_size=3) for r in range(3)]
    for rank in ranks:
        rank.set_epoch(3)
    shares = [list(rank) for rank in ranks]
    assert len({len(share) for share in shares}) == 1  # every rank takes the same number of steps
    assert sorted(set(sum(shares, []))) == sorted(set(visited))


def test_a_segmentation_run_draws_its_epochs_from_the_split_s_humanoids():
    sources, generated = _fake_strata()
    names = [f"c{i}-{i:016x}-v1" for i in range(len(sources))]
    split = dataset.Split(
        train=[Path(name + ".npz") for name in names],
        validation=[],
        test=[],
        ids={name: name for name in names},
        sources=dict(zip(names, sources, strict=True)),
        generated=dict(zip(names, generated, strict=True)),
        humanoid=frozenset(names[::2]),
    )
    options = ["--source-weights", "anny=0.5", "--samples-per-epoch", "300", "--epochs", "2"]
    seg_draws = dataset.run_draws(config.parse(["seg", *options]), split)
    skin_draws = dataset.run_draws(config.parse(["skin", *options]), split)
    assert sorted(seg_draws) == sorted(skin_draws) == [1, 2]
    assert all(i % 2 == 0 for draw in seg_draws.values() for i in draw)  # humanoids only
    assert any(i % 2 for i in skin_draws[1])
    assert np.mean([sources[i] == "anny" for i in seg_draws[1]]) == 0.5
    assert dataset.run_draws(config.parse(["seg"]), split) == {}  # no sampling option: the old epoch


def test_the_per_source_limit_keeps_a_seeded_spread_that_grows_by_inclusion():
    sources, _ = _fake_strata()
    small, large = (dataset.per_source_subset(sources, limit, seed=0) for limit in (20, 50))
    counts = {s: int(sum(k for k, src in zip(small, sources, strict=True) if src == s)) for s in set(sources)}
    assert counts == {"anny": 20, "0ad": 20, "stk": 20, "shared": 20}
    assert np.all(large[small]) and large.sum() == 50 * 3 + 30  # stk has only 30
    anny = np.flatnonzero(small[:600])
    assert anny.max() - anny.min() > 300  # spread over the source, not its first 20
    assert not np.array_equal(small, dataset.per_source_subset(sources, 20, seed=1))


def test_character_names_are_unique_for_anny_files_and_unchanged_for_hashed_stems():
    assert preprocess.character_name(Path("x/Knight-84be7073be110bd4-v1.npz")) == "Knight-84be7073be110bd4-v1"
    assert preprocess.character_name(Path("out/0ad/units__a-ff83274a91bddf25-v4.npz")) == (
        "units__a-ff83274a91bddf25-v4"
    )
    assert preprocess.character_name(Path("anny/cmu_mb/0000-s0-v1.npz")) == "cmu_mb__0000-s0-v1"
    assert preprocess.character_name(Path("anny/mixamo/0000-s0-v1.npz")) == "mixamo__0000-s0-v1"


def test_a_weighted_run_preprocesses_only_the_characters_it_draws_and_the_tasks_share_cages(tmp_path):
    import os

    os.environ.setdefault("CAGENET_MVC_BACKEND", "numpy")
    data_dir, split = write_cache(tmp_path / "characters")
    index = json.loads((data_dir / "index.json").read_text())
    index["anny/synthetic_0"].update(source="anny", generated=True)
    (data_dir / "index.json").write_text(json.dumps(index))
    common = [
        "--data-dir", str(data_dir), "--split", str(split), "--cache-dir", str(tmp_path / "pre"),
        "--work-dir", str(tmp_path / "w"), "--preprocess-only", "--epochs", "3", "--posed-variants", "1",
        *TINY,
    ]  # fmt: skip
    loaded = dataset.load_split(config.parse(["skin", *common]))
    assert loaded.sources == {
        "synthetic_0-0000000000000000-v1": "anny",
        "synthetic_1-0000000000000001-v1": "shared",
        "synthetic_2-0000000000000002-v1": "shared",
    }
    assert loaded.generated["synthetic_0-0000000000000000-v1"] is True
    per_source = dataset.load_split(config.parse(["skin", *common, "--limit-per-source", "1"]))
    assert len(per_source.train) == 2  # one of each source (the split's training set has no more)

    skin = train.main(["skin", *common, "--max-generated-share", "0"])  # never draws the anny character
    samples = {Path(p).name.split("_")[0] for p in os.listdir(tmp_path / "pre" / "samples")}
    assert skin["train_samples"] == 2 and samples == {"skin"}  # rest + one posed copy of synthetic_1
    trained = {Path(p).name for p in os.listdir(tmp_path / "pre" / "samples") if "synthetic_0" in p}
    assert not trained  # the undrawn character was not preprocessed
    cached = {part: set(os.listdir(tmp_path / "pre" / part)) for part in ("cages", "operators")}
    assert len(cached["cages"]) == 3  # synthetic_1's two variants, synthetic_2's rest pose (validation)
    seg = train.main(
        ["seg", *common, "--max-generated-share", "0", "--train-eps", "0.01", "--test-eps", "0.01"]
    )
    # the segmentation run's variants are the skinning run's (same seed, same draws of poses and wild
    # changes): at the same offset their cages and operators are read, not rebuilt
    assert seg["train_samples"] == 2 and seg["validation_samples"] == 1
    assert {part: set(os.listdir(tmp_path / "pre" / part)) for part in cached} == cached
    assert len(set(os.listdir(tmp_path / "pre" / "samples"))) == 2 * (3 + 3)  # .npz + .mvc.npy per sample

    # a weighted training run steps through the drawn characters' meshes and records its weights
    trained = [part for part in common if part not in ("--preprocess-only",)]
    work = tmp_path / "w"
    train.main(["skin", *trained, "--epochs", "1", "--max-generated-share", "0", "--samples-per-epoch", "2"])
    metadata = json.loads((work / "skin.json").read_text())
    hyper = metadata["training"]["hyper_parameters"]
    assert hyper["max_generated_share"] == 0.0 and hyper["samples_per_epoch"] == 2
    assert metadata["training"]["data"]["train_characters"] == ["synthetic_1-0000000000000001-v1"]
    assert len(loop.LossLog(work / "log.csv", work / "curves.png").rows()) == 1

    # the draw survives a resume: 1 epoch + resume + 1 epoch is the 2-epoch run, weights and all
    weighted = [*trained, "--source-weights", "anny=0.5", "--samples-per-epoch", "3", "--train-seed", "7"]
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    train.main(["skin", *weighted, "--epochs", "2", "--work-dir", str(straight)])
    train.main(["skin", *weighted, "--epochs", "1", "--work-dir", str(resumed)])
    train.main(["skin", *weighted, "--epochs", "2", "--work-dir", str(resumed), "--resume"])
    (expected, epochs), (got, resumed_epochs) = _final_parameters(straight), _final_parameters(resumed)
    assert epochs == resumed_epochs == 2
    for name, value in expected.items():
        assert torch.equal(value, got[name]), name


# ---------------------------------------------------------------------------------------------------
# lazy preprocessing: an epoch preprocesses the characters it draws first


def _lazy_set(names, draws, calls, fail=()):
    """A LazyCharacterDataset over fake characters `names` whose `preprocess` records what it is asked
    for in `calls` and gives each character two mesh variants at two cage offsets (a character in
    `fail` gives an error); groups as the segmentation task makes them."""
    from training.tasks import seg

    def preprocess(paths, collective):
        calls.append(([Path(p).stem for p in paths], collective))
        records, skipped = [], []
        for path in paths:
            name = Path(path).stem
            if name in fail:
                skipped.append({"character": name, "error": "ValueError: broken"})
                continue
            records += [
                {"character": name, "variant": variant, "eps": eps, "path": f"{name}_{variant}_{eps}"}
                for variant in ("rest", "pose1+wild0")
                for eps in (0.01, 0.02)
            ]
        return records, skipped

    return dataset.LazyCharacterDataset(
        [Path(f"{name}.npz") for name in names],
        draws,
        preprocess,
        seg.training_groups,
        seed=3,
        device=torch.device("cpu"),
        operators_to_torch=None,
        k=8,
        cache_dir=Path("unused"),
    )


def _epoch_records(train_set, sampler, epoch):
    """The records (paths: character, variant, drawn offset) one epoch steps through, in order."""
    train_set.set_epoch(epoch)
    sampler.set_epoch(epoch)
    return [train_set.drawn_record(index)["path"] for index in sampler]


def test_a_lazy_dataset_preprocesses_what_an_epoch_draws_first_and_a_resumed_one_steps_the_same():
    names = [f"c{i}-{i:016x}-v1" for i in range(12)]
    sources = ["anny"] * 6 + ["shared"] * 6

    def draws(epoch):
        return dataset.draw_epoch(sources, [False] * 12, 4, 2, epoch, {"anny": 0.5})

    straight_calls = []
    straight = _lazy_set(names, draws, straight_calls)
    sampler = dataset.DrawnCharacterSampler(straight.group_characters, straight.names, draws, seed=3)
    assert len(straight) == 0 and not straight_calls  # nothing before the first epoch
    steps = {epoch: _epoch_records(straight, sampler, epoch) for epoch in (1, 2, 3)}
    seen = set()
    for epoch, (asked, collective) in zip((1, 2, 3), straight_calls, strict=True):
        drawn = {names[i] for i in draws(epoch)}
        assert set(asked) == drawn - seen and collective  # only the epoch's characters not added yet
        seen |= drawn
        assert len(steps[epoch]) == 2 * len(draws(epoch))  # every variant of every drawn character
    assert len(straight) == 2 * len(seen)

    # a run resumed after epoch 1: its first dataset call is epoch 2, the items are numbered otherwise,
    # and yet it steps through the same samples at the same drawn cage offsets
    resumed_calls = []
    resumed = _lazy_set(names, draws, resumed_calls)
    resumed_sampler = dataset.DrawnCharacterSampler(resumed.group_characters, resumed.names, draws, seed=3)
    for epoch in (2, 3):
        assert _epoch_records(resumed, resumed_sampler, epoch) == steps[epoch]
    assert set(resumed_calls[0][0]) == {names[i] for i in draws(2)}
    assert {path.rsplit("_", 1)[1] for path in steps[2] + steps[3]} == {"0.01", "0.02"}  # both offsets drawn
    # the main rank's record at the end: the epochs the resumed process did not run, read alone
    resumed.prepare(draws(1), collective=False)
    assert resumed_calls[-1][1] is False
    assert sorted(map(str, resumed.records)) == sorted(map(str, straight.records))

    # DDP: every rank builds the same dataset and steps through its own share of the same epoch
    shares = []
    for rank in (0, 1):
        ranked = _lazy_set(names, draws, [])
        ranked_sampler = dataset.DrawnCharacterSampler(
            ranked.group_characters, ranked.names, draws, seed=3, rank=rank, world_size=2
        )
        shares.append(_epoch_records(ranked, ranked_sampler, 2))
    assert len(shares[0]) == len(shares[1]) and sorted(shares[0] + shares[1]) == sorted(steps[2])


def test_a_lazy_epoch_whose_characters_all_fail_is_refused_and_failures_are_kept():
    names = ["a-0000000000000000-v1", "b-0000000000000001-v1"]
    train_set = _lazy_set(names, lambda epoch: np.array([epoch - 1]), [], fail={names[1]})
    train_set.set_epoch(1)
    assert train_set.skipped == [] and len(train_set) == 2
    with pytest.raises(ValueError, match="epoch 2 drew 1 characters and none has a training sample"):
        train_set.set_epoch(2)
    assert train_set.skipped == [{"character": names[1], "error": "ValueError: broken"}]


def test_loaded_samples_stay_within_the_memory_budget_and_read_back_the_same(cache):
    from training.model import TorchOperators

    path = sorted(cache["data"].glob("*.npz"))[0]
    options = tiny_skin_options()
    records = preprocess.preprocess_character(path, options, cache["pre"])
    kwargs = dict(
        seed=0,
        device=torch.device("cpu"),
        k=24,
        cache_dir=cache["pre"],
        operators_to_torch=lambda ops, device: TorchOperators.from_numpy(ops, device=device),
    )
    roomy = dataset.CageSampleDataset([[r] for r in records], **kwargs)
    first = roomy[0]
    size = dataset.loaded_bytes({k: v for k, v in first.items() if k != "mvc"})
    assert size > first["arrays"]["pair_features"].nbytes  # arrays, tensors and operators all counted
    assert roomy[0]["tensors"] is first["tensors"]  # kept: not read again
    tight = dataset.CageSampleDataset([[r] for r in records], **kwargs, memory_budget=size)
    kept = tight[0]
    tight[1]  # over the budget: the least recently used item goes, the last one stays
    assert list(tight._loaded) == [records[1]["path"]]
    again = tight[0]
    assert again["tensors"] is not kept["tensors"]
    for name, value in kept["tensors"].items():
        assert torch.equal(value, again["tensors"][name]), name
    assert torch.equal(kept["operators"].evecs, again["operators"].evecs)


def test_a_lazy_run_preprocesses_each_epoch_s_new_characters_and_resumes_exactly(tmp_path):
    import os

    os.environ.setdefault("CAGENET_MVC_BACKEND", "numpy")
    data_dir, split = write_cache(tmp_path / "characters", seeds=(0, 1, 2, 3, 4))
    pre = tmp_path / "pre"
    common = [
        "--data-dir", str(data_dir), "--split", str(split), "--cache-dir", str(pre),
        "--posed-variants", "0", "--samples-per-epoch", "2", "--train-seed", "2",
        "--vertices-per-step", "128", *TINY,
    ]  # fmt: skip
    run = config.parse(["skin", *common, "--epochs", "2"])
    loaded = dataset.load_split(run)
    names = [preprocess.character_name(path) for path in loaded.train]
    draws = {epoch: {names[i] for i in drawn} for epoch, drawn in dataset.run_draws(run, loaded).items()}
    assert len(names) == 4 and draws[2] - draws[1] and names[0] in draws[1]  # epoch 2 draws a new one

    def preprocessed():
        """Characters with samples in the cache, without the validation character."""
        stems = {p.name.split("_", 1)[1].rsplit("_", 1)[0] for p in (pre / "samples").glob("skin_*.npz")}
        return stems - {"synthetic_4-0000000000000004-v1"}

    resumed, straight = tmp_path / "resumed", tmp_path / "straight"
    # a 2-epoch run stopped by its time budget after epoch 1 (as a session ends) ...
    first = train.main(
        ["skin", *common, "--epochs", "2", "--time-budget-min", "1e-6", "--work-dir", str(resumed)]
    )
    assert first["stopped_by_time"] and first["epochs_done"] == 1
    assert preprocessed() == draws[1]  # ... preprocessed the first epoch's characters only
    rows = loop.LossLog(resumed / "log.csv", resumed / "curves.png").rows()
    assert rows[0]["preprocess_seconds"] > 0
    train.main(["skin", *common, "--epochs", "2", "--work-dir", str(resumed), "--resume"])
    assert preprocessed() == draws[1] | draws[2]  # epoch 2 added its new characters only
    train.main(["skin", *common, "--epochs", "2", "--work-dir", str(straight)])
    (expected, epochs), (got, resumed_epochs) = _final_parameters(straight), _final_parameters(resumed)
    assert epochs == resumed_epochs == 2
    for name, value in expected.items():
        assert torch.equal(value, got[name]), name
    records = [json.loads((work / "skin.json").read_text())["training"] for work in (resumed, straight)]
    for record in records:  # the resumed run's record names the characters of both its sessions' epochs
        assert record["data"]["train_characters"] == sorted(draws[1] | draws[2])
        assert record["n_train_samples"] == len(draws[1] | draws[2])  # one rest-pose sample each
        assert record["training_sources"] == {"anny": 1, "shared": len(draws[1] | draws[2]) - 1}
    assert records[0]["data"] == records[1]["data"]


def test_init_from_starts_a_run_from_a_checkpoints_weights_and_refuses_another_architecture(tmp_path):
    from training import train
    from training.model import SegNet, SkinNet, export_checkpoint
    from training.tasks import TASKS

    torch.manual_seed(5)
    start = SkinNet(k=16)
    export_checkpoint(start, tmp_path / "start", {"training": {"untrained": True}})
    run_config = config.parse(["skin", "--k", "16", "--init-from", str(tmp_path / "start")])
    model = train.initial_model(TASKS["skin"], run_config)
    for name, value in start.state_dict().items():
        torch.testing.assert_close(model.state_dict()[name], value, rtol=0, atol=0, msg=name)
    assert run_config.as_dict()["init_from"] == str(tmp_path / "start")
    fresh = train.initial_model(TASKS["skin"], config.parse(["skin", "--k", "16"]))
    assert any((fresh.state_dict()[n] != v).any() for n, v in start.state_dict().items())
    export_checkpoint(SegNet(k=16), tmp_path / "seg", {"training": {"untrained": True}})  # width 64
    with pytest.raises(ValueError, match="--init-from"):  # a seg checkpoint for a skin run
        train.initial_model(
            TASKS["skin"], config.parse(["skin", "--k", "16", "--init-from", str(tmp_path / "seg")])
        )
    narrow = config.parse(["seg", "--k", "16", "--width", "32", "--init-from", str(tmp_path / "seg")])
    with pytest.raises(ValueError, match="architecture differs"):
        train.initial_model(TASKS["seg"], narrow)


def test_ship_replaces_the_shipped_checkpoint_only_when_validation_improves_on_the_same_samples(
    cache, tmp_path, monkeypatch
):
    from training import export

    shipped = tmp_path / "shipped"
    monkeypatch.setattr(export, "SHIPPED_DIR", shipped)
    base = [*data_arguments(cache), "--eps", "0.02", "--posed-variants", "1", "--epochs", "1", *TINY]
    first = train.main(["skin", *base, "--work-dir", str(tmp_path / "first"), "--ship"])
    assert first["shipped"] is True and "shipped_validation" not in first  # nothing shipped before
    assert (shipped / "skin.npz").read_bytes() == (tmp_path / "first" / "skin.npz").read_bytes()
    # The same run again: its validation equals the shipped net's on the same samples, not better.
    again = train.main(["skin", *base, "--work-dir", str(tmp_path / "again"), "--ship"])
    assert again["shipped"] is False
    assert again["shipped_validation"]["l1"] == pytest.approx(first["metrics"]["validation"]["l1"], abs=1e-6)
    assert (shipped / "skin.npz").read_bytes() == (tmp_path / "first" / "skin.npz").read_bytes()
    # A shipped net made worse by hand (all weights zero: a flat distance prior) is replaced.
    from training.model import SkinNet, export_checkpoint

    worse = SkinNet(k=24)
    for value in worse.state_dict().values():
        value.zero_()
    export_checkpoint(worse, shipped / "skin", {"training": {"untrained": True}})
    third = train.main(["skin", *base, "--work-dir", str(tmp_path / "third"), "--ship"])
    assert third["shipped"] is True
    assert third["shipped_validation"]["l1"] > third["metrics"]["validation"]["l1"]


def test_a_heat_prior_run_keeps_heat_rows_starts_at_bone_heat_and_exports_a_matching_net(cache, tmp_path):
    from cagenet_engine.specification import HEAT_PRIOR_FLOOR
    from training.tasks import skin

    base = [*data_arguments(cache), "--eps", "0.02", "--posed-variants", "1", "--vertices-per-step", "256"]
    work = tmp_path / "heat"
    train.main(["skin", *base, *TINY, "--heat-prior", "--work-dir", str(work), "--epochs", "1"])
    metadata = json.loads((work / "skin.json").read_text())
    head = metadata["architecture"]["head"]
    assert head["heat_prior"] and not head["distance_prior"]
    assert metadata["metrics"]["numpy_parity"]["max_abs_weight_difference"] < 1e-5
    from cagenet_engine.heat import HEAT_VERSION

    heat_files = sorted((cache["pre"] / "samples").glob(f"skin_*.heat{HEAT_VERSION}.npy"))
    assert heat_files  # every skinning sample of the run gained its heat rows beside it
    sample_file = str(heat_files[0]).replace(f".heat{HEAT_VERSION}.npy", ".npz")
    with np.load(sample_file) as sample:
        heat = np.load(heat_files[0])
        assert heat.shape == sample["weights"].shape
        np.testing.assert_allclose(heat.sum(axis=1), 1.0, atol=1e-5)
    # untrained, the net's weights are heat's: the head's last layer is zero and the scale is 1
    from training.model import TorchOperators

    record = json.loads(str(np.load(sample_file)["record_json"]))
    record["heat_path"] = str(heat_files[0])
    samples = dataset.CageSampleDataset(
        [[record]], seed=0, device=torch.device("cpu"), k=24, cache_dir=cache["pre"],
        operators_to_torch=lambda ops, device: TorchOperators.from_numpy(ops, device=device),
    )
    config = types.SimpleNamespace(heat_prior=True, heat_floor=HEAT_PRIOR_FLOOR, k=24)
    untrained = skin.predict(skin.build_model(config), samples[0])
    expected = (heat + HEAT_PRIOR_FLOOR) / (1.0 + heat.shape[1] * HEAT_PRIOR_FLOOR)
    np.testing.assert_allclose(untrained, expected, atol=1e-5)


def test_stored_mvc_rows_are_float16_unless_a_value_is_beyond_its_range():
    rows = np.array([[0.25, 0.75], [1.5, -0.5]])
    assert preprocess.stored_mvc_rows(rows).dtype == np.float16
    np.testing.assert_array_equal(preprocess.stored_mvc_rows(rows), rows)  # exact in float16
    assert preprocess.stored_mvc_rows(np.array([[7e4, -69999.0]])).dtype == np.float32


def test_mvc_float16_converts_a_cache_in_place_and_leaves_what_float16_cannot_hold(tmp_path, monkeypatch):
    import importlib

    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parent.parent / "scripts"))
    mvc_float16 = importlib.import_module("mvc_float16")
    samples = tmp_path / "samples"
    samples.mkdir()
    rows = np.random.default_rng(0).dirichlet(np.ones(50), size=20).astype(np.float32)
    np.save(samples / "seg_a.mvc.npy", rows)
    np.save(samples / "seg_b.mvc.npy", np.full((2, 3), 1e5, np.float32))  # beyond float16's 65504
    (samples / "seg_c.mvc.npy.partial.npy").write_bytes(b"an interrupted run's leftover")
    total = mvc_float16.main([str(tmp_path)])
    assert (total["files"], total["converted"], total["left"]) == (2, 1, 1)
    converted = np.load(samples / "seg_a.mvc.npy")
    assert converted.dtype == np.float16 and total["bytes_after"] < total["bytes_before"]
    np.testing.assert_allclose(converted.astype(np.float32), rows, rtol=1e-3, atol=1e-7)
    assert np.load(samples / "seg_b.mvc.npy").dtype == np.float32
    assert not list(samples.glob("*.partial.npy"))
    assert mvc_float16.main([str(tmp_path)])["converted"] == 0  # a rerun has nothing left to do
    with pytest.raises(SystemExit):
        mvc_float16.main([str(tmp_path / "nowhere")])
