import json

import numpy as np
import pytest
import torch

from deeprig_lite import characters as ch
from deeprig_lite import dataset as ds


@pytest.fixture(scope="module")
def samples():
    return ch.generate(5, ch.CharacterConfig(size=32, n=2), seed=0)


def test_schema_round_trip(tmp_path, samples):
    path = ds.save(tmp_path / "a.npz", ds.arrays_from_samples(samples), {"generator": "test"})
    arr = ds.load(path)
    assert arr["meta"]["generator"] == "test" and arr["meta"]["schema_version"] == ds.SCHEMA_VERSION
    assert arr["bind"].dtype == np.uint8 and arr["bind"].shape == (5, 32, 32, 4)
    t = ds.to_tensors(arr)
    torch.testing.assert_close(t["bind"], samples["bind"], atol=1.5 / 255, rtol=0)
    torch.testing.assert_close(t["targets"], samples["targets"], atol=1.5 / 255, rtol=0)
    assert torch.equal(t["parts"], samples["parts"]) and torch.equal(t["target_parts"], samples["target_parts"])
    torch.testing.assert_close(t["target_transforms"], samples["target_transforms"])
    assert t["part_names"] == ch.PART_NAMES
    item = ds.StackDataset(path)[1]
    assert item["bind"].shape == (4, 32, 32) and item["targets"].shape == (2, 4, 32, 32)
    assert not list(tmp_path.glob("*.tmp*")), "temporary file left behind"


def _arrays(samples):
    a = ds.arrays_from_samples(samples)
    a["meta"] = np.array(json.dumps({"schema_version": ds.SCHEMA_VERSION}))
    return a


@pytest.mark.parametrize("mutate,msg", [
    (lambda a: a.pop("targets"), "missing key 'targets'"),
    (lambda a: a.__setitem__("bind", a["bind"].astype(np.float32)), "'bind' must be uint8, got float32"),
    (lambda a: a.__setitem__("targets", a["targets"][:, :, :16]), r"'targets' must be \(N=5, n, 32, 32, 4\)"),
    (lambda a: a.__setitem__("targets", a["targets"][:, :0]), "n = 0"),
    (lambda a: a.__setitem__("parts", a["parts"].astype(np.int32)), "'parts' must be int16, got int32"),
    (lambda a: a.pop("joints"), "ground truth is incomplete"),
    (lambda a: a.__setitem__("meta", np.array("{not json")), "not valid JSON"),
    (lambda a: a.__setitem__("meta", np.array('{"schema_version": 99}')), "schema_version 1"),
])
def test_malformed_arrays_say_what_is_wrong(samples, mutate, msg):
    a = _arrays(samples)
    mutate(a)
    with pytest.raises(ValueError, match=msg):
        ds.validate(a, "x.npz")


def test_small_images_and_bad_files(tmp_path):
    a = {"bind": np.zeros((2, 8, 8, 4), np.uint8), "targets": np.zeros((2, 1, 8, 8, 4), np.uint8),
         "meta": np.array(json.dumps({"schema_version": 1}))}
    with pytest.raises(ValueError, match="S = 8 is below the minimum of 16"):
        ds.validate(a)
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"this is not a zip file")
    with pytest.raises(ValueError, match="not a readable .npz"):
        ds.load(bad)
    with pytest.raises(FileNotFoundError, match="no dataset file"):
        ds.load(tmp_path / "missing.npz")


def test_make_dataset_a_is_idempotent_and_atomic(tmp_path, capsys):
    out = tmp_path / "d.npz"
    cfg = ch.CharacterConfig(size=32, n=2)
    ch.make_dataset_a(out, 4, cfg, seed=1, quiet=True)
    mtime = out.stat().st_mtime_ns
    ch.make_dataset_a(out, 4, cfg, seed=1)
    assert out.stat().st_mtime_ns == mtime and "kept" in capsys.readouterr().out
    with pytest.raises(ValueError, match="different parameters"):
        ch.make_dataset_a(out, 5, cfg, seed=1, quiet=True)
    ch.make_dataset_a(out, 5, cfg, seed=1, quiet=True, force=True)
    assert ds.load(out)["bind"].shape[0] == 5


def test_split_indices():
    tr, te = ds.split_indices(100, 0.1, seed=0)
    assert len(te) == 10 and len(tr) == 90 and not set(tr) & set(te)
    assert np.array_equal(te, ds.split_indices(100, 0.1, seed=0)[1])
    with pytest.raises(ValueError):
        ds.split_indices(1)
