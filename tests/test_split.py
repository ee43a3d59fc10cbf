"""The split over many sources: frozen assignments, families kept whole, generated rigs in training."""

import json

import pytest

from training.data.build_all import merge_entries
from training.data.split import data_folder, make_split, source_table


def _entry(family, *, humanoid=False, generated=False, licence="CC0-1.0", n_deform=20):
    return {"status": "ok", "cache_file": "unused.npz", "family": family, "humanoid": humanoid,
            "hard_surface": False, "generated": generated, "licence": licence, "n_deform": n_deform}


@pytest.fixture
def cache(tmp_path):
    entries = [
        {"id": "pack/a.glb", **_entry("pack:a")},
        {"id": "pack/b.glb", **_entry("pack:b")},
        {"id": "pack/b2.glb", **_entry("pack:b")},  # new member of a frozen test family
        {"id": "pack/toy.glb", **_entry("pack:toy", n_deform=2)},
        {"id": "pack/broken.glb", "status": "failed", "reason": "no armature"},
    ]
    entries += [{"id": f"anny/mixamo/{i:04d}", "source": "anny",
                 **_entry("anny/mixamo", humanoid=True, generated=True)} for i in range(30)]
    entries += [{"id": f"0ad/units/u{i}", "source": "0ad",
                 **_entry(f"0ad/body{i // 2}", humanoid=i < 40, licence="CC-BY-SA-3.0")} for i in range(80)]
    merge_entries(tmp_path, entries)
    return tmp_path


def test_frozen_subsets_are_kept_and_new_members_join_their_family(cache):
    previous = {"train": ["pack/a.glb"], "validation": [], "test": ["pack/b.glb"]}
    split = make_split(cache, seed=1, previous=previous)
    assert "pack/a.glb" in split["train"]
    assert {"pack/b.glb", "pack/b2.glb"} <= set(split["test"])
    assert "pack/broken.glb" in split["excluded"]
    # the test subset takes no new family; generated bodies and toy rigs only train
    assert set(split["test"]) == {"pack/b.glb", "pack/b2.glb"}
    assert all(cid in split["train"] for cid in split["generated"])
    assert "pack/toy.glb" in split["train"]
    # some new artist-painted families are held out for validation, whole
    assert any(cid.startswith("0ad/") for cid in split["validation"])
    for family in split["families"]:
        assert len({name for name in ("train", "validation", "test") if set(family) & set(split[name])}) == 1


def test_without_a_previous_split_families_are_drawn_into_test_too(cache):
    split = make_split(cache, seed=1)
    assert any(cid.startswith("0ad/") for cid in split["test"])
    assert not set(split["generated"]) & (set(split["test"]) | set(split["validation"]))


def test_source_table_counts_and_licences(cache):
    index = json.loads((cache / "index.json").read_text())
    table = source_table(index)
    assert table["anny"] == {"licence": "CC0-1.0", "generated": True, "count": 30}
    assert table["0ad"] == {"licence": "CC-BY-SA-3.0", "generated": False, "count": 80}
    assert table["pack"]["count"] == 4  # the failed file is not counted
    assert data_folder("0ad/units/u1") == "0ad" and data_folder("kaykit/x/Knight.glb") == "kaykit"


def test_new_families_are_capped_per_training_source_not_per_folder(tmp_path):
    from training.data.split import NEW_VALIDATION_CAP

    # two new packs of the shared folder (no "source"): one training source, "shared", so the cap of
    # new validation characters holds for both together (per folder each would take up to the cap)
    entries = [{"id": f"pack{p}/c{i}.glb", **_entry(f"pack{p}:c{i}")} for p in "AB" for i in range(40)]
    merge_entries(tmp_path, entries)
    split = make_split(tmp_path, seed=1, previous={"train": [], "validation": [], "test": []})
    assert 1 <= len(split["validation"]) <= NEW_VALIDATION_CAP + 1
    assert not split["test"]


def test_opt_in_sources_are_built_only_when_named(tmp_path, monkeypatch):
    import importlib
    import types

    from training.data import build_all as module

    built = []

    def fake(name):
        short = name.rsplit(".", 1)[-1]
        source = {"zero_ad": "0ad", "supertuxkart": "stk"}.get(short, short)

        def build(root, cache_dir, *, seed, limit, log):
            built.append(source)
            return [{"id": f"{source}/x", "status": "ok", "source": source}]

        return types.SimpleNamespace(SOURCE=source, fetch=lambda downloads, log: tmp_path, build=build)

    monkeypatch.setattr(importlib, "import_module", fake)
    missing = tmp_path / "no_shared_folder"
    for only, expected in ((None, ["stk", "0ad", "anny"]), (["anny_young"], ["anny_young"]),
                           (["anny", "anny_young"], ["anny", "anny_young"]), (["cube"], ["cube"]),
                           (["cube", "stk"], ["cube", "stk"])):
        built.clear()
        module.build_all(tmp_path / "cache", data_dir=missing, downloads=tmp_path / "dl", only=only,
                         log=lambda message: None)
        assert built == expected, only
    assert module.OPT_IN == ("anny_young", "cube") and set(module.OPT_IN) <= set(module.SOURCE_MODULES)
