"""The evaluate stage's tables and claims on hand-made metrics, and the curves' CSV round trip."""

from __future__ import annotations

import dataclasses

import numpy as np

from intphys.config import SCENES
from intphys.dynamics.evaluate import write_curves_csv
from intphys.report import (
    ablation_table,
    claims,
    claims_text,
    higher,
    lower,
    read_curves,
    rollout_table,
    table1,
    upper_bound_report,
    upper_bound_table,
    wide_table,
)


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
    text = claims_text(t1, roll, abl, wide, ok, None)
    assert "- *Reasonable predictions with a wider pusher*: the model beats both trivial predictors at 1 of 2 " \
           "widths (2x); not at 5x." in text  # fmt: skip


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


def test_the_ablation_section_names_the_form_of_the_spacing_loss_it_trained():
    import dataclasses

    from intphys.config import load_params
    from intphys.report import render_report

    from .conftest import REPO

    p = load_params(REPO / "params.yaml")
    perception, baselines, dynamics = _hand_made()
    t1, roll = table1(perception, baselines), rollout_table(dynamics, baselines)
    abl = ablation_table({"ind": dyn_of(0.1), "ood": dyn_of(0.2)}, {"ind": dyn_of(0.15), "ood": dyn_of(0.1)})
    train = {s: {m: {"train": {"steps": 1, "seconds": 1.0}} for m in ("nerfdy", "ae")} for s in SCENES}
    table = p.dynamics.spacing_reduction
    for form, words in (("sum", "summed over each object's points (the paper's L_s)"),
                        ("mean", "divided by each object's point count")):  # fmt: skip
        q = dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, spacing_reduction={
            **table, "GranularPush": {**table["GranularPush"], p.scale: form}}))  # fmt: skip
        md = render_report(q, t1, roll, abl, None, claims(t1, roll, abl, None), train, [])
        d_min = p.dynamics.spacing_d_min["GranularPush"][p.scale]
        assert f"The loss as trained: sigma {p.dynamics.spacing_weight:g} x L_s, d_min {d_min:g}, {words}" in md


def test_paired_ratio_against_the_naive_reference_and_by_hand():
    from intphys.metrics.paired import paired_ratio, paired_ratio_naive

    rng = np.random.default_rng(3)
    b = rng.uniform(0.5, 1.5, 9)
    a = b * rng.uniform(0.8, 1.1, 9)
    fast, naive = paired_ratio(a, b, resamples=500, seed=7), paired_ratio_naive(a, b, resamples=500, seed=7)
    assert fast["wins"] == naive["wins"] and fast["trajectories"] == naive["trajectories"] == 9
    for k in ("ratio", "low", "high"):
        assert abs(fast[k] - naive[k]) < 1e-12
    assert fast["low"] <= fast["ratio"] <= fast["high"]
    assert paired_ratio(a, b, resamples=500, seed=7) == fast  # seeded: the same interval every run
    # by hand: a is half of b on every trajectory, so every draw's ratio is 0.5 and a wins all
    assert paired_ratio(b / 2, b) == {"ratio": 0.5, "low": 0.5, "high": 0.5, "wins": 9, "trajectories": 9}
    # equal predictors: ratio 1 inside its own interval, no wins; nothing to compare: no ratio
    same = paired_ratio(b, b)
    assert same["ratio"] == 1.0 and same["wins"] == 0 and abs(same["low"] - 1) < 1e-12
    assert paired_ratio(np.zeros(0), np.zeros(0)) == {"ratio": None, "low": None, "high": None, "wins": None,
                                                      "trajectories": 0}  # fmt: skip
    # one trajectory far behind, the rest slightly ahead: a lower mean, but an interval over 1
    a2, b2 = np.array([1.0, 1.0, 1.0, 1.0, 3.0]), np.array([1.1, 1.1, 1.1, 1.1, 1.1])
    r = paired_ratio(a2, b2)
    assert r["wins"] == 4 and r["ratio"] > 1 and r["low"] < 1 < r["high"]


def test_paired_values_join_on_trajectory_ids_and_skip_missing_values():
    from intphys.metrics.paired import compare, paired_values

    a, b = paired_values(["t1", "t2", "t3"], [0.1, None, 0.3], ["t3", "t1", "t2"], [0.6, 0.2, 0.4])
    np.testing.assert_array_equal(a, [0.1, 0.3])
    np.testing.assert_array_equal(b, [0.2, 0.6])
    s = {"trajectory_ids": ["t1", "t2"], "model": {"truth": {"per_trajectory": [1.0, 2.0]}},
         "static": {"truth": {"per_trajectory": [2.0, 4.0]}}}  # fmt: skip
    assert compare(s, "model", s, "static")["ratio"] == 0.5
    assert compare({"model": {"truth": {}}}, "model", s, "static") is None  # metrics from before the lists


def test_summarise_curves_keeps_each_trajectorys_horizon_mean_beside_its_id():
    from intphys.dynamics.evaluate import summarise_curves

    per = {"model/truth": [np.array([1.0, 3.0, np.nan]), np.array([np.nan, np.nan, np.nan]), np.array([2.0, 2, 2])]}
    summary, _ = summarise_curves(per, ("model",), 3, ["a", "b", "c"])
    assert summary["trajectory_ids"] == ["a", "b", "c"]
    assert summary["model"]["truth"]["per_trajectory"] == [2.0, None, 2.0]
    assert summary["model"]["extracted"]["per_trajectory"] == [None, None, None]  # no curves: none for each
    assert summarise_curves({}, ("model",), 3, [])[0]["model"]["truth"]["per_trajectory"] == []
    assert "per_trajectory" not in summarise_curves(per, ("model",), 3)[0]["model"]["truth"]  # without ids


def test_the_report_says_how_sure_each_rollout_comparison_is():
    from intphys.config import load_params
    from intphys.report import paired_table, render_report

    from .conftest import REPO

    p = load_params(REPO / "params.yaml")
    perception, baselines, dynamics = _hand_made()
    ids = ["t1", "t2", "t3", "t4"]

    def split(model: list[float], static: list[float], follow: list[float]) -> dict:
        mk = lambda v: {"truth": {"chamfer_mean": float(np.mean(v)), "steps_with_value": 40,  # noqa: E731
                                  "per_trajectory": v}}  # fmt: skip
        return {"trajectory_ids": ids, "model": mk(model), "static": mk(static), "follow_shape": mk(follow)}

    for s in SCENES:
        dynamics[s] = {x: split([0.1, 0.1, 0.1, 0.1], [0.3] * 4, [0.4] * 4) for x in ("ind", "ood")}
        for x in ("ind", "ood"):
            baselines[s]["nerfdy"][x]["rollout"] = {"trajectory_ids": ids[::-1], "nerfdy": {
                "truth": {"chamfer_mean": 0.5, "steps_with_value": 40, "per_trajectory": [0.5] * 4}}}
    # FluidCubeShake InD: ahead of follow_shape on average, but only by one trajectory's luck
    dynamics["FluidCubeShake"]["ind"] = split([0.30, 0.30, 0.30, 0.05], [0.9] * 4, [0.25, 0.25, 0.25, 0.25])
    t1, roll = table1(perception, baselines), rollout_table(dynamics, baselines)
    ok = claims(t1, roll, None, None)
    paired = paired_table(dynamics, baselines, None, None)
    st = paired["rollout"]["FluidPour/ind"]["static"]
    assert st["wins"] == st["trajectories"] == 4
    np.testing.assert_allclose([st["ratio"], st["low"], st["high"]], 1 / 3)
    fcs = paired["rollout"]["FluidCubeShake/ind"]["follow_shape"]
    assert fcs["wins"] == 1 and fcs["ratio"] < 1 < fcs["high"]
    assert ok["rollout"]["FluidCubeShake/ind"]["beats_trivial"]  # the mean says it holds ...
    train = {s: {m: {"train": {"steps": 1, "seconds": 1.0}} for m in ("nerfdy", "ae")} for s in SCENES}
    md = render_report(p, t1, roll, None, None, ok, train, [], paired)
    assert "| FluidPour | InD | 0.333 [0.333, 0.333], 4/4 | 0.250 [0.250, 0.250], 4/4 | 0.200 [0.200, 0.200], 4/4 |" \
        in md  # fmt: skip
    # ... and the claim says the interval does not
    assert "its 95% interval lies below 1 in 5 of 6 cells (not in FluidCubeShake/ind)" in md


def test_the_report_names_the_shape_walls_only_when_they_are_on():
    import dataclasses

    from intphys.config import load_params
    from intphys.report import render_report

    from .conftest import REPO

    p = load_params(REPO / "params.yaml")
    perception, baselines, dynamics = _hand_made()
    t1, roll = table1(perception, baselines), rollout_table(dynamics, baselines)
    walls = ({s: False for s in SCENES}, {"FluidPour": True, "FluidCubeShake": True, "GranularPush": False})
    off, on = (dataclasses.replace(p, dynamics=dataclasses.replace(p.dynamics, shape_walls=w)) for w in walls)
    md_off, md_on = (render_report(q, t1, roll, None, None, claims(t1, roll, None, None), {}, []) for q in (off, on))
    assert "simulation box (`dynamics.domain_clamp`)." in md_off and "shape_walls" not in md_off
    assert ("(`dynamics.domain_clamp`); kept off the walls of the shapes on FluidPour, FluidCubeShake "
            "(`dynamics.shape_walls`).") in md_on


def test_the_report_names_a_precision_this_machine_resolved_from_auto():
    import dataclasses

    from intphys.config import Params as P
    from intphys.config import _build, read_yaml, resolve_auto_dtypes
    from intphys.report import render_report

    from .conftest import REPO

    raw = dataclasses.replace(_build(P, read_yaml(REPO / "params.yaml"), ""), scale="default")
    perception, baselines, dynamics = _hand_made()
    t1, roll = table1(perception, baselines), rollout_table(dynamics, baselines)
    for native, dtype in ((True, "bfloat16"), (False, "float32")):
        p = resolve_auto_dtypes(raw, native=lambda d, n=native: n)
        md = render_report(p, t1, roll, None, None, claims(t1, roll, None, None), {}, [])
        assert f"in {dtype} (`perception.sizes.default.compute_dtype`: `auto`, resolved on this machine" in md
        assert "(`dynamics.rollout_dtype`: `auto`, resolved on this machine" in md
    # explicit values: no note
    explicit = resolve_auto_dtypes(raw, native=lambda d: False)
    explicit = dataclasses.replace(explicit, resolved=())
    md = render_report(explicit, t1, roll, None, None, claims(t1, roll, None, None), {}, [])
    assert "resolved on this machine" not in md and "in float32 (`perception.sizes.default.compute_dtype`)." in md


def test_the_upper_bound_table_pairs_ours_with_the_upper_bound_by_trajectory():
    from intphys.config import load_params

    from .conftest import REPO

    def summary(model: list[float], static: float, ids: list[str]) -> dict:
        return {"trajectory_ids": ids,
                "model": {"truth": {"chamfer_mean": float(np.mean(model)), "per_trajectory": model}},
                "static": {"truth": {"chamfer_mean": static, "per_trajectory": [static] * len(model)}}}  # fmt: skip

    ids = ["000001", "000004", "000007"]
    ours = {"ind": summary([0.2, 0.4, 0.6], 0.9, ids), "ood": summary([0.3, 0.3, 0.3], 0.8, ids)}
    # the upper bound lists its trajectories in another order: the pairs follow the ids
    upper = {"ind": summary([0.3, 0.1, 0.2], 0.7, [ids[2], ids[0], ids[1]]), "ood": summary([0.1, 0.1, 0.1], 0.6, ids)}
    t = upper_bound_table(ours, upper)
    expected = {"ours": 0.4, "upper": 0.2, "static_points": 0.9, "static_particles": 0.7}
    assert all(abs(t["ind"][k] - v) < 1e-12 for k, v in expected.items())
    assert abs(t["ind"]["ours_over_upper"]["ratio"] - 2.0) < 1e-12  # 1.2 / 0.6, paired or not
    c = t["ood"]["ours_over_upper"]
    assert abs(c["ratio"] - 3.0) < 1e-12 and c["low"] == c["high"] and c["wins"] == 0 and c["trajectories"] == 3
    md = upper_bound_report("FluidPour", load_params(REPO / "params.yaml"), t, "FluidPour.png")
    assert "| InD | 0.4000 | 0.2000 | 0.9000 | 0.7000 | 2.000 [" in md
    assert "| OoD | 0.3000 | 0.1000 | 0.8000 | 0.6000 | 3.000 [3.000, 3.000], 0/3 |" in md
    assert "![chamfer](FluidPour.png)" in md
    assert "no history, as ours (`dynamics.particle_history: none`)" in md  # the default
    p = load_params(REPO / "params.yaml")
    d = p.dynamics
    tracked = dataclasses.replace(p, dynamics=dataclasses.replace(
        d, particle_history={**d.particle_history, p.scale: "tracked"}))  # fmt: skip
    md = upper_bound_report("FluidPour", tracked, t, "FluidPour.png")
    assert f"as history (`dynamics.particle_history: tracked`, DPI-Net's), trained with GNS's noise of std " \
           f"{d.particle_noise[p.scale]:g}" in md  # fmt: skip

