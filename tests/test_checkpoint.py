"""Checkpoints: .npz + .json round trip, no pickle, and refusal of every file that does not match the code."""

import json

import numpy as np
import pytest

from cagenet_engine.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    checkpoint_paths,
    load_checkpoint,
    save_checkpoint,
)
from cagenet_engine.network import load_network
from cagenet_engine.specification import default_architecture, input_metadata, parameter_shapes


def random_checkpoint(kind="seg", seed=0, **input_options):
    rng = np.random.default_rng(seed)
    options = {"n_fixed_bones": 3} if kind == "skin_fixed" else {}
    architecture = default_architecture(kind, **options)
    arrays = {
        name: rng.normal(size=shape).astype(np.float32)
        for name, shape in parameter_shapes(kind, architecture).items()
    }
    metadata = {
        "kind": kind,
        "architecture": architecture,
        "input": input_metadata(kind, **input_options),
        "training": {"note": "random weights for a test; not a trained network"},
        "metrics": {},
    }
    return arrays, metadata


@pytest.fixture
def saved(tmp_path):
    arrays, metadata = random_checkpoint()
    save_checkpoint(tmp_path / "seg", arrays, metadata)
    return tmp_path / "seg", arrays, metadata


def rewrite_json(path, change):
    json_path = checkpoint_paths(path)[1]
    metadata = json.loads(json_path.read_text())
    change(metadata)
    json_path.write_text(json.dumps(metadata))


def rewrite_npz(path, change):
    npz_path = checkpoint_paths(path)[0]
    with np.load(npz_path) as stored:
        arrays = dict(stored)
    change(arrays)
    np.savez(npz_path, **arrays)


def test_round_trip_keeps_arrays_and_metadata(saved):
    path, arrays, metadata = saved
    for name in (path, path.with_suffix(".npz"), path.with_suffix(".json")):
        loaded, loaded_metadata = load_checkpoint(name)
        assert set(loaded) == set(arrays)
        for key, value in arrays.items():
            np.testing.assert_array_equal(loaded[key], value)
            assert loaded[key].dtype == np.float32
        assert loaded_metadata["format_version"] == FORMAT_VERSION
        assert loaded_metadata["training"] == metadata["training"]
        assert loaded_metadata["architecture"]["trunk"]["width"] == 64


def test_every_kind_round_trips(tmp_path):
    for kind, options in (("skin", {}), ("skin_fixed", {"fixed_bone_names": ["a", "b", "c"]})):
        arrays, metadata = random_checkpoint(kind, **options)
        save_checkpoint(tmp_path / kind, arrays, metadata)
        assert load_checkpoint(tmp_path / kind, kind=kind)[1]["kind"] == kind
    assert load_network(tmp_path / "skin_fixed").bone_names == ["a", "b", "c"]


def test_missing_files_are_refused(saved):
    path = saved[0]
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(path.parent / "nothing")
    checkpoint_paths(path)[1].unlink()
    with pytest.raises(CheckpointError, match="json.*does not exist"):
        load_checkpoint(path)


def test_another_format_version_is_refused(saved):
    rewrite_json(saved[0], lambda m: m.update(format_version=FORMAT_VERSION + 1))
    with pytest.raises(CheckpointError, match="format_version 2 is not supported"):
        load_checkpoint(saved[0])


def test_wrong_or_unknown_kind_is_refused(saved):
    with pytest.raises(CheckpointError, match="'skin' network was asked for"):
        load_checkpoint(saved[0], kind="skin")
    rewrite_json(saved[0], lambda m: m.update(kind="pose"))
    with pytest.raises(CheckpointError, match="kind 'pose' is unknown"):
        load_checkpoint(saved[0])


def test_missing_metadata_keys_are_refused(saved):
    rewrite_json(saved[0], lambda m: m.pop("metrics"))
    with pytest.raises(CheckpointError, match="missing keys \\['metrics'\\]"):
        load_checkpoint(saved[0])


def test_missing_and_extra_arrays_are_refused(saved):
    rewrite_npz(saved[0], lambda a: a.pop("trunk.blocks.2.diffusion.diffusion_time"))
    with pytest.raises(CheckpointError, match="missing \\['trunk.blocks.2.diffusion.diffusion_time'\\]"):
        load_checkpoint(saved[0])
    rewrite_npz(saved[0], lambda a: a.update({"trunk.blocks.2.diffusion.diffusion_time": np.ones(64),
                                             "head.layers.0.weight": np.ones((3, 3))}))
    with pytest.raises(CheckpointError, match="extra \\['head.layers.0.weight'\\]"):
        load_checkpoint(saved[0])


def test_wrong_shapes_dtypes_and_values_are_refused(saved):
    path = saved[0]
    rewrite_npz(path, lambda a: a.update({"trunk.last_lin.bias": np.zeros(9, np.float32)}))
    with pytest.raises(CheckpointError, match="trunk.last_lin.bias.*needs \\(8,\\)"):
        load_checkpoint(path)
    rewrite_npz(path, lambda a: a.update({"trunk.last_lin.bias": np.zeros(8, np.int64)}))
    with pytest.raises(CheckpointError, match="dtype int64"):
        load_checkpoint(path)
    rewrite_npz(path, lambda a: a.update({"trunk.last_lin.bias": np.full(8, np.nan)}))
    with pytest.raises(CheckpointError, match="NaN"):
        load_checkpoint(path)


def test_architecture_that_disagrees_with_the_arrays_is_refused(saved):
    rewrite_json(saved[0], lambda m: m["architecture"]["trunk"].update(width=128))
    with pytest.raises(CheckpointError, match="shape"):
        load_checkpoint(saved[0])
    rewrite_json(saved[0], lambda m: m["architecture"].pop("trunk"))
    with pytest.raises(CheckpointError, match="architecture: malformed"):
        load_checkpoint(saved[0])


def test_inputs_the_code_no_longer_builds_are_refused(saved):
    rewrite_json(saved[0], lambda m: m["input"].update(vertex_features=["hks_0"] * 16))
    with pytest.raises(CheckpointError, match="vertex_features"):
        load_checkpoint(saved[0])
    good_names = input_metadata("seg")["vertex_features"]
    rewrite_json(saved[0], lambda m: m["input"].update(vertex_features=good_names, hks_times=[0.1] * 16))
    with pytest.raises(CheckpointError, match="hks_times"):
        load_checkpoint(saved[0])


def test_pickled_and_corrupt_files_are_refused(saved):
    path = saved[0]
    npz_path = checkpoint_paths(path)[0]
    rewrite_npz(path, lambda a: a.update({"trunk.last_lin.bias": np.array([object()] * 8, dtype=object)}))
    with pytest.raises(CheckpointError, match="allow_pickle=False"):
        load_checkpoint(path)
    npz_path.write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(CheckpointError, match="not a readable"):
        load_checkpoint(path)
    checkpoint_paths(path)[1].write_text("{not json")
    with pytest.raises(CheckpointError, match="not readable JSON"):
        load_checkpoint(path)


def test_save_refuses_what_load_would_refuse(tmp_path):
    arrays, metadata = random_checkpoint()
    arrays.pop("trunk.first_lin.bias")
    with pytest.raises(CheckpointError, match="missing"):
        save_checkpoint(tmp_path / "bad", arrays, metadata)
    arrays, metadata = random_checkpoint()
    metadata["training"] = {"value": float("nan")}
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(tmp_path / "bad", arrays, metadata)
    assert not list(tmp_path.iterdir())


def test_checkpoint_error_is_a_value_error():
    assert issubclass(CheckpointError, ValueError)


def test_checkpoint_reader_does_not_import_the_networks():
    """The specification lives in its own module, so reading a checkpoint needs no network code (no cycle)."""
    import subprocess
    import sys

    code = (
        "import sys, cagenet_engine.checkpoint\n"
        "print('cagenet_engine.network' in sys.modules, 'cagenet_engine.specification' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "True"]
