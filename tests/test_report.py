"""The evaluate stage's tables and claims on hand-made metrics, and the curves' CSV round trip."""

from __future__ import annotations

import numpy as np

from intphys.config import SCENES
from intphys.dynamics.evaluate import write_curves_csv
from intphys.report import ablation_table, claims, higher, lower, read_curves, rollout_table, table1, wide_table


def test_curves_csv_round_trip_keeps_missing_values(tmp_path):
    curves = {"model/truth": np.array([0.5, np.nan, 0.25]), "static/truth": np.array([1.0, 2.0, 3.0])}
    write_curves_csv(tmp_path / "c.csv", curves)
    back = read_curves(tmp_path / "c.csv")
    np.testing.assert_array_equal(back["step"], [1, 2, 3])
    np.testing.assert_array_equal(back["model_truth"], curves["model/truth"])
    np.testing.assert_array_equal(back["static_truth"], curves["static/truth"])


def test_a_missing_value_never_wins():
    assert lower(1.0, 2.0) and not lower(2.0, 1.0)
    assert lower(1.0, None) and lower(1.0, float("nan"))
    assert not lower(None, 1.0) and not lower(float("nan"), 1.0) and not lower(None, None)
    assert higher(0.9, 0.8) and not higher(None, 0.1) and higher(0.1, None)


def _hand_made():
    perception = {s: {x: {"mse": 100.0, "ssim": 0.9, "mean_image_mse": 400.0, "mean_image_ssim": 0.7}
                      for x in ("ind", "ood")} for s in SCENES}  # fmt: skip
    baselines = {s: {"nerfdy": {x: {"mse": 200.0, "ssim": 0.8, "rollout": {
        "nerfdy": {"truth": {"chamfer_mean": 0.5, "steps_with_value": 10}, "extracted": {"chamfer_mean": 0.6}}}}
        for x in ("ind", "ood")}, "ae": {x: {"mse": 300.0, "ssim": 0.7} for x in ("ind", "ood")}} for s in SCENES}
    dyn = {"model": {"truth": {"chamfer_mean": 0.1, "steps_with_value": 10}, "extracted": {"chamfer_mean": 0.2}},
           "static": {"truth": {"chamfer_mean": 0.3}}, "follow_shape": {"truth": {"chamfer_mean": 0.4}}}
    dynamics = {s: {"ind": dyn, "ood": dyn} for s in SCENES}
    return perception, baselines, dynamics


def test_tables_and_claims_on_hand_made_metrics():
    perception, baselines, dynamics = _hand_made()
    # AE wins SSIM in one cell; NeRF-dy decodes nothing on GranularPush OoD (no steps: not a win for it)
    baselines["FluidPour"]["ae"]["ood"]["ssim"] = 0.95
    baselines["GranularPush"]["nerfdy"]["ood"]["rollout"]["nerfdy"]["truth"] = {"chamfer_mean": None,
                                                                                "steps_with_value": 0}
    dynamics["FluidCubeShake"] = {**dynamics["FluidCubeShake"], "ood": {**dynamics["FluidCubeShake"]["ood"],
                                  "model": {"truth": {"chamfer_mean": 0.9, "steps_with_value": 10}}}}  # fmt: skip
    t1 = table1(perception, baselines)
    assert t1["FluidPour"]["ind"]["nerfdy"] == {"mse": 200.0, "ssim": 0.8}
    assert t1["FluidPour"]["ind"]["mean_image"] == {"mse": 400.0, "ssim": 0.7}
    roll = rollout_table(dynamics, baselines)
    assert roll["GranularPush"]["ood"]["nerfdy"] == {"truth": None, "extracted": 0.6, "steps": 0}
    abl = ablation_table({"ind": dyn_of(0.1), "ood": dyn_of(0.2)}, {"ind": dyn_of(0.15), "ood": dyn_of(0.1)})
    assert abl == {"with": {"ind": 0.1, "ood": 0.2}, "without": {"ind": 0.15, "ood": 0.1}}
    wide = wide_table({"w5": {"pusher_width": 3.0, **dyn_of(0.5), "static": {"truth": {"chamfer_mean": 0.4}},
                              "follow_shape": {"truth": {"chamfer_mean": 0.6}}},
                       "w2": {"pusher_width": 1.2, **dyn_of(0.1), "static": {"truth": {"chamfer_mean": 0.4}},
                              "follow_shape": {"truth": {"chamfer_mean": 0.6}}}})  # fmt: skip
    assert list(wide) == ["w2", "w5"]
    ok = claims(t1, roll, abl, wide)
    assert not ok["table1"]["FluidPour/ood"]["ssim_beats_both"] and ok["table1"]["FluidPour/ood"]["mse_beats_both"]
    assert not ok["table1_all"]
    assert ok["rollout"]["GranularPush/ood"]["beats_nerfdy"]  # NeRF-dy had no points to compare
    assert not ok["rollout"]["FluidCubeShake/ood"]["beats_nerfdy"] and not ok["rollout_all"]
    assert not ok["rollout"]["FluidCubeShake/ood"]["beats_trivial"] and ok["rollout"]["FluidPour/ind"]["beats_trivial"]
    assert ok["spacing_loss_helps"] == {"ind": True, "ood": False}
    assert ok["wide_pusher_beats_trivial"] == {"w2": True, "w5": False}


def dyn_of(v: float) -> dict:
    return {"model": {"truth": {"chamfer_mean": v}}}


def test_the_gap_claim_compares_nerfdys_mse_ratio_out_of_and_in_distribution():
    perception, baselines, dynamics = _hand_made()
    baselines["FluidPour"]["nerfdy"]["ood"]["mse"] = 500.0  # 5x ours OoD against 2x InD
    t1 = table1(perception, baselines)
    ok = claims(t1, rollout_table(dynamics, baselines), None, None)
    assert ok["mse_ratio_nerfdy_over_ours"]["FluidPour"] == [2.0, 5.0]
    assert ok["gap_grows_ood"] == {"FluidPour": True, "FluidCubeShake": False, "GranularPush": False}


def test_the_baselines_training_table_shows_the_summed_seconds_or_a_dash_when_unknown():
    from intphys.config import load_params
    from intphys.report import render_report

    from .conftest import REPO

    p = load_params(REPO / "params.yaml")
    perception, baselines, dynamics = _hand_made()
    t1, roll = table1(perception, baselines), rollout_table(dynamics, baselines)
    train = {s: {m: {"train": {"steps": 4800, "seconds": 321.5}} for m in ("nerfdy", "ae")} for s in SCENES}
    train["GranularPush"]["ae"]["train"]["seconds"] = None  # resumed from a checkpoint older than the count
    md = render_report(p, t1, roll, None, None, claims(t1, roll, None, None), train, [])
    assert "| FluidPour | NeRF-dy | 4800 | 321.5 |" in md
    assert "| GranularPush | AE | 4800 | — |" in md and "None" not in md
