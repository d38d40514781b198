"""make claims: each of the paper's claims judged from per-seed runs by the one verdict rule."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from mmx_bench.report import claims
from mmx_bench.report.tables import RunIndex


def _run(**metrics: float) -> SimpleNamespace:
    return SimpleNamespace(data=SimpleNamespace(metrics=metrics, tags={}, params={}))


def _index(mmen: list[float], bl: list[float], ng: list[float], sd: list[float], lidar_share: list[float]) -> RunIndex:
    runs = {}
    for s in range(len(mmen)):
        runs[("mmen", s)] = _run(test_mse_avg=mmen[s], test_mse_case2=mmen[s], flops_paper=40e6,
                                 flops_paper_lidar=35.6e6, flops_paper_camera=58.2e6)
        runs[("baseline", s)] = _run(test_mse_avg=bl[s], test_mse_case2=bl[s], flops_paper=205e6)
        runs[("netgated", s)] = _run(test_mse_avg=ng[s], test_mse_case2=ng[s])
        runs[("sensor_dropout", s)] = _run(test_mse_avg=sd[s], test_mse_case2=sd[s] * 2)
        runs[("main_gate", s)] = _run(select_case1_lidar=lidar_share[s])
        runs[("mmen_e2e", s)] = _run(test_mse_avg=mmen[s] * 2)
    return RunIndex(runs)


def test_claims_as_the_paper_reports_them_hold() -> None:
    idx = _index([0.026, 0.027, 0.025], [0.026, 0.026, 0.026], [0.020, 0.021, 0.019], [0.031, 0.032, 0.030],
                 [1.0, 1.0, 0.99])
    got = {c.id: c for c in claims.build_claims(idx)}
    for cid in ("main_gate_picks_lidar_case1", "mmen_equals_baseline_avg", "netgated_best_avg",
                "sensor_dropout_worst_case2", "mmen_flops_fewer", "mmen_e2e_worse"):
        assert got[cid].verdict == "holds", (cid, got[cid])
    assert got["mmen_flops_fewer"].low == pytest.approx(205 / 58.2) and got["mmen_flops_fewer"].high == pytest.approx(
        205 / 35.6)
    # no ablation runs: nothing to judge there
    assert got["sparsity_confident_s11"].verdict == "not resolved"


def test_a_worse_mmen_contradicts_equivalence_and_a_wandering_gate_contradicts_always() -> None:
    idx = _index([0.040, 0.042, 0.041], [0.026, 0.027, 0.025], [0.030, 0.031, 0.029], [0.031, 0.032, 0.030],
                 [0.6, 0.7, 0.65])
    got = {c.id: c for c in claims.build_claims(idx)}
    assert got["mmen_equals_baseline_avg"].verdict == "contradicted" and "MMEN worse" in got[
        "mmen_equals_baseline_avg"].detail
    assert got["main_gate_picks_lidar_case1"].verdict == "contradicted"
    assert got["netgated_best_avg"].verdict == "contradicted"  # BL beats NG


def test_one_seed_resolves_nothing() -> None:
    idx = _index([0.026], [0.026], [0.020], [0.031], [1.0])
    got = {c.id: c for c in claims.build_claims(idx)}
    assert all(c.verdict == "not resolved" for cid, c in got.items() if cid != "mmen_flops_fewer")


def test_a_combined_claim_shows_its_weakest_part() -> None:
    # SD clearly worse than NG and BL in case 2, but only barely (not resolved) against MMEN
    idx = _index([0.030, 0.040, 0.036], [0.026, 0.027, 0.025], [0.020, 0.021, 0.019], [0.017, 0.021, 0.019],
                 [1.0, 1.0, 1.0])
    sd = {c.id: c for c in claims.build_claims(idx)}["sensor_dropout_worst_case2"]
    assert sd.verdict == "not resolved"
    mm = [0.030, 0.040, 0.036]
    assert sd.measured == pytest.approx(sum(2 * a - b for a, b in zip([0.017, 0.021, 0.019], mm, strict=True)) / 3)
