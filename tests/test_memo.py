"""The theory cache (common.io.memo): a hit is the computed value exactly, other inputs or code
are a miss, a damaged entry is computed again, and a folder others could write is not used."""

import json
import os
import shutil

import numpy as np
import pytest

from common import ideal, theory
from common.io import memo
from common.scenario import load_scenario, with_overrides
from tests.conftest import SCENARIOS


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "cache"
    monkeypatch.setenv(memo.CACHE_ENV, str(folder))
    return folder


@pytest.fixture
def scenario():
    return load_scenario(SCENARIOS / "paper-field1.toml")


def _counting(monkeypatch, module, name):
    calls = []
    real = getattr(module, name)

    def counted(*args, **kwargs):
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, counted)
    return calls


def _same_run(a, b):
    for k in ("t", "positions", "error"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert (a.time_to_within, a.min_abs_det_R, a.corollary1_holds, a.n_rhs) == \
        (b.time_to_within, b.min_abs_det_R, b.corollary1_holds, b.n_rhs)


def test_a_hit_is_the_computed_value_and_computes_nothing(cache, scenario, monkeypatch):
    bounds, runs = _counting(monkeypatch, theory, "bound_of"), _counting(monkeypatch, ideal, "ideal_run")
    first_bound, (first_run, reason) = memo.bound_of(scenario), memo.ideal_run(scenario, 40.0)
    assert reason is None and len(bounds) == len(runs) == 1
    assert memo.bound_of(scenario) == first_bound == theory.bound_of(scenario)
    again, _ = memo.ideal_run(scenario, 40.0)
    assert len(bounds) == 2 and len(runs) == 1  # (the second bound call is the test's own)
    _same_run(again, first_run)
    _same_run(again, ideal.ideal_run(scenario, 40.0)[0])
    assert sorted(p.suffix for p in cache.iterdir()) == [".json", ".npz"]
    assert all(p.stat().st_mode & 0o077 == 0 for p in [cache, *cache.iterdir()])


@pytest.mark.parametrize("change", [{"gains.k0": 0.5}, {"initial.x1": [1.0, 0.5]}, {"formation.r1": [0.5, 0.0]}])
def test_other_inputs_are_a_miss(cache, scenario, monkeypatch, change):
    memo.bound_of(scenario)
    memo.ideal_run(scenario, 20.0)
    runs = _counting(monkeypatch, ideal, "ideal_run")
    memo.ideal_run(scenario, 20.5)  # another horizon
    other = with_overrides(scenario, change)
    run, _ = memo.ideal_run(other, 20.0)
    assert len(runs) == 2
    _same_run(run, ideal.ideal_run(other, 20.0)[0])
    if "initial.x1" not in change:  # the bound does not depend on where the robots start
        assert memo.bound_of(other) == theory.bound_of(other)


def test_the_bound_commands_options_are_inputs(cache, scenario, monkeypatch):
    """``triseek bound``'s report is kept by its options too."""
    bounds = _counting(monkeypatch, theory, "bound_report")
    options = ({}, {"lam": 0.02}, {"gh": 0.01}, {"disc_radius": 20.0})
    for option in options:
        got = memo.bound_report(scenario, **option)
        assert memo.bound_report(scenario, **option) == got
    assert len(bounds) == len(options) and len(list(cache.iterdir())) == len(options)  # one entry each
    assert got == json.loads(json.dumps(theory.bound_report(scenario, **option)))


def test_an_edit_of_the_theorys_source_is_a_miss(tmp_path):
    folder = tmp_path / "common"
    shutil.copytree(memo.THEORY, folder, ignore=shutil.ignore_patterns("io", "__pycache__", "foxglove_schemas"))
    before = memo.code_digest(folder)
    (folder / "law.py").write_text((folder / "law.py").read_text() + "\n# edited\n")
    memo.code_digest.cache_clear()
    assert memo.code_digest(folder) != before and memo.code_digest(folder) == memo.code_digest(folder)


def test_the_libraries_versions_in_the_key_are_those_installed(tmp_path, monkeypatch):
    from importlib.metadata import version

    assert memo._installed(memo._LIBRARIES) == {lib: version(lib) for lib in memo._LIBRARIES}
    other = tmp_path / "numpy-0.1.dist-info"  # a numpy ahead of the installed one on the path
    other.mkdir()
    before = memo.code_digest()
    monkeypatch.syspath_prepend(str(tmp_path))
    memo.code_digest.cache_clear()
    try:
        assert memo._installed(("numpy",)) == {"numpy": "0.1"} and memo.code_digest() != before
    finally:
        memo.code_digest.cache_clear()


def test_a_damaged_or_foreign_entry_is_computed_again(cache, scenario, monkeypatch):
    good, _ = memo.ideal_run(scenario, 30.0)
    bound = memo.bound_of(scenario)
    npz, js = sorted(cache.glob("*.npz"))[0], sorted(cache.glob("*.json"))[0]
    npz.write_bytes(npz.read_bytes()[:1000])  # torn
    entry = json.loads(js.read_text())
    js.write_text(json.dumps({"key": entry["key"].replace("bound_of", "other"), "value": {"bound_m": 1.0}}))
    runs, bounds = _counting(monkeypatch, ideal, "ideal_run"), _counting(monkeypatch, theory, "bound_of")
    again, _ = memo.ideal_run(scenario, 30.0)
    assert memo.bound_of(scenario) == bound and len(runs) == len(bounds) == 1
    _same_run(again, good)
    assert np.load(npz, allow_pickle=False)["t"].shape == good.t.shape  # written anew


def test_a_refused_ideal_run_is_not_kept(cache, scenario):
    stiff = with_overrides(scenario, {"gains.k1": 9.0, "gains.k2": 9.0})  # k dt = 0.9: valid
    run, reason = memo.ideal_run(stiff, 1000.0)
    assert run is None and "stiff" in reason
    assert not list(cache.glob("*.npz"))


def test_off_keeps_nothing_and_a_folder_others_can_write_is_not_used(tmp_path, scenario, monkeypatch):
    monkeypatch.setenv(memo.CACHE_ENV, "off")
    assert memo.cache_dir() is None
    assert memo.bound_of(scenario) == theory.bound_of(scenario)
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    monkeypatch.setenv(memo.CACHE_ENV, str(shared))
    assert memo.cache_dir() is None
    memo.ideal_run(scenario, 10.0)
    assert not list(shared.iterdir())
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "cache-elsewhere", target_is_directory=True)
    (tmp_path / "cache-elsewhere").mkdir(mode=0o700)
    monkeypatch.setenv(memo.CACHE_ENV, str(link))
    assert memo.cache_dir() is None
