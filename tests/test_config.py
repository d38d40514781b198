"""Profiles load strictly: unknown keys, wrong types and unknown names are refused, naming what."""

import dataclasses

import pytest

from mmx_bench import config
from mmx_bench.config import ConfigError, load_profile


@pytest.mark.parametrize("name", ["tiny", "cpu", "paper"])
def test_shipped_profiles_load(name: str) -> None:
    p = load_profile(name)
    assert p.name == name and p.data.train > 0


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
    ("seeds: [0, 1]", r"bad.yaml: unknown key 'seeds'"),  # seeds come from SEEDS, not the profile
    ("data: [1, 2]", r"bad.yaml.data: expected a mapping"),
    ("train: {epochs: [", r"bad.yaml: malformed YAML"),
    ("train: {epochs: true}", r"epochs: True is not of type int"),
])
def test_bad_profiles_name_the_file_and_key(tmp_path, monkeypatch, text: str, msg: str) -> None:
    write(tmp_path, monkeypatch, text)
    with pytest.raises(ConfigError, match=msg):
        load_profile("bad")


def test_ablation_stages_extend_the_regular_ones_and_change_only_their_keys() -> None:
    s11, noreg = config.load_stage("s11"), config.load_stage("s11_noreg")
    assert (noreg.alpha, noreg.beta) == (0.0, 0.0) and (noreg.network, noreg.lr) == (s11.network, s11.lr)
    assert config.load_stage("s11_nosparsity").beta == s11.beta
    assert config.load_stage("s11_noentropy").alpha == s11.alpha
    s21 = config.load_stage("s21_noreg_case4")
    assert (s21.network, s21.cases, s21.alpha, s21.lr) == ("s21", [4], 0.0, config.load_stage("s21_case4").lr)
    e2e = config.load_stage("mmen_e2e")
    assert e2e.network == "mmen" and e2e.gate_relaxation == "soft" and not e2e.frozen and not e2e.init
    concat = config.load_stage("s21_concat_case3")
    assert (concat.network, concat.cases, concat.alpha) == ("s21_concat", [3], config.load_stage("s21_case3").alpha)
    clean = config.load_stage("baseline_clean")
    assert (clean.network, clean.cases) == ("baseline", [0])
    s3, s3_lr = config.load_stage("s3"), config.load_stage("s3_lr")
    assert s3_lr.lr == 1e-3 and s3.lr == 1e-4
    assert dataclasses.replace(s3_lr, lr=s3.lr) == s3  # the rate is all that differs
    s3_bn = config.load_stage("s3_bn")
    assert s3_bn.frozen_bn == ["cam_experts"] and dataclasses.replace(s3_bn, frozen_bn=[]) == s3
    fp32 = config.load_stage("baseline_fp32")
    assert (fp32.precision, fp32.channels_last, fp32.cases) == ("32-true", False, config.load_stage("baseline").cases)


def test_stage_groups_are_disjoint_and_per_case_files_expand() -> None:
    groups = {w: config.list_stages(w) for w in config.STAGE_DIRS}
    assert [f"s21_case{c}" for c in range(1, 6)] == [s for s in groups["matrix"] if s.startswith("s21")]
    assert {f"s21_{v}_case{c}" for c in range(1, 6) for v in ("noreg", "concat")} | {
        "mmen_e2e", "s11_noreg", "s11_nosparsity", "s11_noentropy", "s11_concat"} == set(groups["ablations"])
    assert set(groups["checks"]) >= {"baseline_fp32", "baseline_clean"}
    assert {"windows", "mmen_routes", "teacher_crop", "s3_lr", "s3_bn"} <= set(groups["diagnosis"])
    with pytest.raises(ConfigError, match="unknown stage 's21_noreg'"):
        config.load_stage("s21_noreg")  # a per-case file names no stage by itself


def _stage_dirs(tmp_path, monkeypatch, files: dict[str, str]) -> None:
    for name, text in files.items():
        (tmp_path / name).write_text(text)
    monkeypatch.setattr(config, "STAGE_DIRS", {"matrix": tmp_path})


def test_extends_must_name_another_stage_file(tmp_path, monkeypatch) -> None:
    _stage_dirs(tmp_path, monkeypatch, {"a.yaml": "extends: nope\nnetwork: s11\n", "b.yaml": "extends: b\n"})
    with pytest.raises(ConfigError, match=r"a.yaml.extends: 'nope' is not another stage file"):
        config.load_stage("a")
    with pytest.raises(ConfigError, match=r"b.yaml.extends: 'b'"):
        config.load_stage("b")


def test_a_soft_gate_relaxation_is_only_for_mmen(tmp_path, monkeypatch) -> None:
    _stage_dirs(tmp_path, monkeypatch, {"x.yaml": "network: baseline\ngate_relaxation: soft\n"})
    with pytest.raises(ConfigError, match=r"x.yaml.gate_relaxation: 'soft' \(expected 'none', or 'soft' for network"):
        config.load_stage("x")


def test_an_lr_schedule_is_constant_or_cosine(tmp_path, monkeypatch) -> None:
    _stage_dirs(tmp_path, monkeypatch, {"x.yaml": "network: baseline\nlr_schedule: step\n",
                                        "y.yaml": "network: baseline\nlr_schedule: cosine\n"})
    with pytest.raises(ConfigError, match=r"x.yaml.lr_schedule: 'step' is not one of constant, cosine"):
        config.load_stage("x")
    assert config.load_stage("y").lr_schedule == "cosine" and config.StageConfig().lr_schedule == "constant"


@pytest.mark.parametrize(("text", "message"), [
    ("train: {epochs: -1}", r"p.yaml.train.epochs: -1 \(expected a finite number >= 1\)"),
    ("train: {epochs: 0}", r"p.yaml.train.epochs: 0 \(expected a finite number >= 1\)"),
    ("train: {samples_per_bin: 0}", r"train.samples_per_bin: 0"),
    ("train: {batch_size: 0}", r"train.batch_size: 0"),
    ("data: {maps_test: 0}", r"data.maps_test: 0"),
    ("data: {sim: {lag_s: 0.0}}", r"data.sim.lag_s: 0.0 \(expected a finite number > 0\)"),
    ("data: {sim: {leg_lo: 8.0}}", r"data.sim: leg_lo 8 > leg_hi 7"),
    ("drive: {duration_s: .nan}", r"drive.duration_s: nan \(expected a finite number > 0\)"),
    ("drive: {mixed_lo_s: 9.0}", r"drive: mixed_lo_s 9 > mixed_hi_s 8"),
    ("drive: {heading_limit_deg: 270.0}", r"heading_limit_deg: 270.0 \(expected a finite number > 0 and <= 180\)"),
])
def test_every_numeric_profile_setting_is_range_checked(tmp_path, monkeypatch, text: str, message: str) -> None:
    monkeypatch.setattr(config, "PROFILES_DIR", tmp_path)
    (tmp_path / "p.yaml").write_text(text + "\n")
    with pytest.raises(ConfigError, match=message):
        config.load_profile("p")


@pytest.mark.parametrize(("text", "message"), [
    ("lr: -0.001", r"x.yaml.lr: -0.001 \(expected a finite number > 0\)"),
    ("lr: .nan", r"x.yaml.lr: nan"),
    ("kd_weight: 1.5", r"x.yaml.kd_weight: 1.5 \(expected a finite number >= 0 and <= 1\)"),
    ("epochs: 0", r"x.yaml.epochs: 0"),
    ("schedule_factor: 0", r"x.yaml.schedule_factor: 0 \(expected a finite number >= 1\)"),
])
def test_every_numeric_stage_setting_is_range_checked(tmp_path, monkeypatch, text: str, message: str) -> None:
    _stage_dirs(tmp_path, monkeypatch, {"x.yaml": f"network: baseline\n{text}\n"})
    with pytest.raises(ConfigError, match=message):
        config.load_stage("x")


def test_a_malformed_stage_file_breaks_only_the_stages_that_read_it(tmp_path, monkeypatch) -> None:
    _stage_dirs(tmp_path, monkeypatch, {"good.yaml": "network: baseline\n", "bad.yaml": "network: [\n"})
    assert config.load_stage("good").network == "baseline"
    assert config.list_stages("matrix", strict=False) == ["bad", "good"]
    with pytest.raises(ConfigError, match=r"bad.yaml: malformed YAML"):
        config.list_stages("matrix")
    with pytest.raises(ConfigError, match=r"bad.yaml: malformed YAML"):
        config.load_stage("bad")


def test_the_lr_warms_up_over_the_first_epoch_then_follows_its_schedule() -> None:
    from mmx_bench.train.modules import lr_factor

    steps, epochs = 100, 10  # 10 steps an epoch
    warm = lr_factor(config.StageConfig(), steps, epochs)
    assert [warm(s) for s in (0, 4, 9, 10, 99)] == pytest.approx([0.1, 0.5, 1.0, 1.0, 1.0])
    cosine = lr_factor(config.StageConfig(lr_schedule="cosine"), steps, epochs)
    assert cosine(0) == pytest.approx(0.1) and cosine(50) == pytest.approx(0.5) and cosine(99) < 0.01
    assert lr_factor(config.StageConfig(lr_warmup_epochs=0), steps, epochs)(0) == 1.0
    assert lr_factor(config.StageConfig(lr_warmup_epochs=2.5), steps, epochs)(12) == pytest.approx(13 / 25)
