"""Profiles load strictly: unknown keys, wrong types and unknown names are refused, naming what."""

import pytest

from mmx_bench import config
from mmx_bench.config import ConfigError, load_profile


@pytest.mark.parametrize("name", ["tiny", "cpu", "paper"])
def test_shipped_profiles_load(name: str) -> None:
    p = load_profile(name)
    assert p.name == name and p.data.train > 0 and p.seeds


def test_paper_profile_has_the_papers_sizes() -> None:
    p = load_profile("paper")
    assert (p.data.train, p.data.test, p.train.samples_per_bin) == (43812, 2384, 10000)


def write(tmp_path, monkeypatch, text: str) -> None:
    monkeypatch.setattr(config, "PROFILES_DIR", tmp_path)
    (tmp_path / "bad.yaml").write_text(text)


def test_unknown_profile(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(config, "PROFILES_DIR", tmp_path)
    (tmp_path / "tiny.yaml").write_text("{}")
    with pytest.raises(ConfigError, match=r"unknown PROFILE 'nope': expected one of \['tiny'\]"):
        load_profile("nope")


@pytest.mark.parametrize(("text", "msg"), [
    ("train: {epochz: 3}", r"bad.yaml.train: unknown key 'epochz'"),
    ("train: {epochs: three}", r"bad.yaml.train.epochs: 'three' is not of type int"),
    ("seeds: [0, x]", r"bad.yaml.seeds: \[0, 'x'\] is not of type"),
    ("data: [1, 2]", r"bad.yaml.data: expected a mapping"),
    ("train: {epochs: [", r"bad.yaml: malformed YAML"),
    ("train: {epochs: true}", r"epochs: True is not of type int"),
])
def test_bad_profiles_name_the_file_and_key(tmp_path, monkeypatch, text: str, msg: str) -> None:
    write(tmp_path, monkeypatch, text)
    with pytest.raises(ConfigError, match=msg):
        load_profile("bad")
